//! sgwam: an inference engine for SG-WAM, a world-action model for robot
//! manipulation. Model code builds graphs (`graph`), backends run them
//! (`backend::cpu` is the reference, `backend::wgpu` the product).

pub mod backend;
pub mod bundle;
pub mod error;
pub mod golden;
pub mod graph;
pub mod io_limits;
pub mod limits;
pub mod model;
pub mod npy;
pub mod pil_resize;
pub mod policy;
pub mod progress;
pub mod rgb_image;
pub mod sampler;
pub mod serve;
pub mod tensor;
pub mod verify;
pub mod weights;

pub use error::{Error, Result};
