//! Model graphs. Each component reads its upstream config, checks its
//! weights' names and shapes, and builds graphs; nothing here touches a device.

pub mod config;
pub mod heads;
pub mod ltx;
pub mod ltx_vae;
pub mod qwen3_5;
pub mod t5;
pub mod wam;
