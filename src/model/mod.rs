//! Model graphs. Each component reads its upstream config, checks its
//! weights' names and shapes, and builds graphs; nothing here touches a device.

pub mod config;
pub mod qwen3_5;
pub mod ltx;
pub mod wam;
pub mod t5;
pub mod sgwam;
pub mod ltx_vae;
