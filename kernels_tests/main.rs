//! Kernel conformance suite and engine tests: `cargo test` runs it headless
//! on whatever adapter wgpu finds (lavapipe in CI).

mod engine;
mod harness;
mod ops;
mod ops_cpu_sg;
