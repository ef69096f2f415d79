//! Kernel conformance suite and engine tests: `cargo test` runs it headless
//! on whatever adapter wgpu finds (lavapipe in CI).

mod bundle;
mod engine;
mod golden_e2e;
mod golden_ltx_transformer;
mod golden_ltx_vae;
mod golden_qwen3_5;
mod golden_sgwam_heads;
mod golden_sgwam_wam;
mod golden_t5;
mod hardening;
mod harness;
mod ops;
mod ops_attention_bias;
mod ops_concat_epilogue;
mod ops_conv1d;
mod ops_conv3d;
mod ops_cpu_sg;
mod ops_deltanet;
mod ops_euler_epilogue;
mod ops_glu_pair;
mod ops_joint_attention;
mod ops_precision;
mod ops_prologue;
mod policy;
mod preprocess;
mod sampler;
mod serve;
mod tokenizer_qwen;
mod weights_tool;
