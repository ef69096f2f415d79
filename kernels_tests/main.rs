//! Kernel conformance suite and engine tests: `cargo test` runs it headless
//! on whatever adapter wgpu finds (lavapipe in CI).

mod engine;
mod harness;
mod ops;
mod golden_qwen3_5;
mod ops_conv1d;
mod ops_deltanet;
