//! Kernel conformance suite and engine tests: `cargo test` runs it headless
//! on whatever adapter wgpu finds (lavapipe in CI).

mod engine;
mod harness;
mod ops;
mod golden_qwen3_5;
mod ops_conv1d;
mod ops_deltanet;
mod golden_ltx_transformer;
mod golden_sgwam_wam;
mod ops_joint_attention;
mod ops_attention_bias;
mod golden_t5;
mod golden_sgwam_heads;
mod preprocess;
mod tokenizer_qwen;
mod ops_conv3d;
mod golden_ltx_vae;
mod ops_cpu_sg;
