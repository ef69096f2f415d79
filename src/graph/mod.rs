//! Model graphs: the IR (`ir`) and its checked builder (`builder`).
pub mod builder;
pub mod ir;

pub use builder::{GraphBuilder, Var};
pub use ir::*;
