//! Kernel conformance suite and engine tests: `cargo test` runs it headless
//! on whatever adapter wgpu finds (lavapipe in CI).

mod harness;
mod ops;
mod bundle;
mod sampler;
mod weights_tool;
