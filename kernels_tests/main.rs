//! Kernel conformance suite and engine tests: `cargo test` runs it headless
//! on whatever adapter wgpu finds (lavapipe in CI).

mod harness;
mod ops;
mod golden_ltx_transformer;
mod golden_sgwam_wam;
mod ops_joint_attention;
