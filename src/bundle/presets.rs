//! Presets (`tiny`, `small`, `sgwam-2b`; SPEC §9): the tables of sizes, written out as the
//! upstream-format configs of all four components (`preset_configs`), with their synthetic
//! tokenizers and the LTX scheduler config. Which tensors a component holds is not listed here:
//! it comes from the model code (`policy::params`).

use serde_json::{json, Value};

use super::manifest::{Component, VaeFrame};
use super::synthetic_tokenizer::{byte_level_tokenizer, QWEN3_5_SPLIT};
use super::ParamList;
use crate::bail;
use crate::error::Result;

pub const PRESETS: &[&str] = &["tiny", "small", "sgwam-2b"];

/// One component as `weights_tool init` writes it.
#[derive(Clone, Debug, PartialEq)]
pub struct ComponentSpec {
    pub component: Component,
    /// The upstream-format config stored in `sgwam.json`.
    pub config: Value,
    /// Every tensor to create.
    pub params: ParamList,
    /// `tokenizer.json` content (planner, text_encoder).
    pub tokenizer: Option<Value>,
    /// Planner: `preprocessor_config.json` content.
    pub preprocessor: Option<Value>,
    /// Wam: the LTX scheduler config.
    pub scheduler: Option<Value>,
}

/// All configs of a preset.
#[derive(Clone, Debug, PartialEq)]
pub struct PresetConfigs {
    pub planner: Value,
    pub preprocessor: Value,
    pub planner_tokenizer: Value,
    pub text_encoder: Value,
    pub t5_tokenizer: Value,
    pub vae: Value,
    pub wam: Value,
    pub scheduler: Value,
}

impl PresetConfigs {
    pub fn config(&self, c: Component) -> &Value {
        match c {
            Component::Planner => &self.planner,
            Component::TextEncoder => &self.text_encoder,
            Component::Vae => &self.vae,
            Component::Wam => &self.wam,
        }
    }
}

/// Token ids of the planner's special tokens.
struct QwenSpecials {
    endoftext: u32,
    im_start: u32,
    im_end: u32,
    vision_start: u32,
    vision_end: u32,
    image_pad: u32,
    video_pad: u32,
}

impl QwenSpecials {
    fn list(&self) -> Vec<(&'static str, u32)> {
        vec![
            ("<|endoftext|>", self.endoftext),
            ("<|im_start|>", self.im_start),
            ("<|im_end|>", self.im_end),
            ("<|vision_start|>", self.vision_start),
            ("<|vision_end|>", self.vision_end),
            ("<|image_pad|>", self.image_pad),
            ("<|video_pad|>", self.video_pad),
        ]
    }
}

struct QwenDims {
    hidden: usize,
    layers: usize,
    inter: usize,
    vocab: usize,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
    lin_k_heads: usize,
    lin_v_heads: usize,
    lin_dim: usize,
    mrope: [usize; 3],
    v_depth: usize,
    v_hidden: usize,
    v_heads: usize,
    v_inter: usize,
    v_pos: usize,
}

fn qwen_config(d: &QwenDims, sp: &QwenSpecials) -> Value {
    let layer_types: Vec<&str> = (0..d.layers).map(|i| if i % 4 == 3 { "full_attention" } else { "linear_attention" }).collect();
    json!({
        "architectures": ["Qwen3_5ForConditionalGeneration"],
        "dtype": "bfloat16",
        "image_token_id": sp.image_pad,
        "model_type": "qwen3_5",
        "text_config": {
            "attention_bias": false,
            "attention_dropout": 0.0,
            "bos_token_id": null,
            "eos_token_id": sp.im_end,
            "head_dim": d.head_dim,
            "hidden_act": "silu",
            "hidden_size": d.hidden,
            "initializer_range": 0.02,
            "intermediate_size": d.inter,
            "layer_types": layer_types,
            "linear_conv_kernel_dim": 4,
            "linear_key_head_dim": d.lin_dim,
            "linear_num_key_heads": d.lin_k_heads,
            "linear_num_value_heads": d.lin_v_heads,
            "linear_value_head_dim": d.lin_dim,
            "max_position_embeddings": 262144,
            "model_type": "qwen3_5_text",
            "num_attention_heads": d.heads,
            "num_hidden_layers": d.layers,
            "num_key_value_heads": d.kv_heads,
            "pad_token_id": sp.endoftext,
            "rms_norm_eps": 1e-6,
            "rope_parameters": {
                "mrope_interleaved": true,
                "mrope_section": d.mrope,
                "partial_rotary_factor": 0.25,
                "rope_theta": 10000000.0,
                "rope_type": "default"
            },
            "tie_word_embeddings": true,
            "use_cache": true,
            "vocab_size": d.vocab
        },
        "tie_word_embeddings": true,
        "video_token_id": sp.video_pad,
        "vision_config": {
            "depth": d.v_depth,
            "hidden_act": "gelu_pytorch_tanh",
            "hidden_size": d.v_hidden,
            "in_channels": 3,
            "initializer_range": 0.02,
            "intermediate_size": d.v_inter,
            "model_type": "qwen3_5_vision",
            "num_heads": d.v_heads,
            "num_position_embeddings": d.v_pos,
            "out_hidden_size": d.hidden,
            "patch_size": 16,
            "rope_parameters": {"rope_theta": 10000.0, "rope_type": "axial"},
            "spatial_merge_size": 2,
            "temporal_patch_size": 2
        },
        "vision_end_token_id": sp.vision_end,
        "vision_start_token_id": sp.vision_start
    })
}

fn qwen_preprocessor() -> Value {
    json!({
        "do_convert_rgb": true,
        "do_normalize": true,
        "do_rescale": true,
        "do_resize": true,
        "image_mean": [0.5, 0.5, 0.5],
        "image_processor_type": "Qwen2VLImageProcessor",
        "image_std": [0.5, 0.5, 0.5],
        "merge_size": 2,
        "patch_size": 16,
        "resample": 3,
        "rescale_factor": 0.00392156862745098,
        "size": {"longest_edge": 16777216, "shortest_edge": 65536},
        "temporal_patch_size": 2
    })
}

fn t5_config(d_model: usize, d_kv: usize, heads: usize, d_ff: usize, layers: usize, vocab: usize) -> Value {
    json!({
        "architectures": ["T5EncoderModel"],
        "classifier_dropout": 0.0,
        "d_ff": d_ff,
        "d_kv": d_kv,
        "d_model": d_model,
        "decoder_start_token_id": 0,
        "dense_act_fn": "gelu_new",
        "dropout_rate": 0.1,
        "eos_token_id": 1,
        "feed_forward_proj": "gated-gelu",
        "initializer_factor": 1.0,
        "is_encoder_decoder": true,
        "is_gated_act": true,
        "layer_norm_epsilon": 1e-6,
        "model_type": "t5",
        "num_decoder_layers": layers,
        "num_heads": heads,
        "num_layers": layers,
        "pad_token_id": 0,
        "relative_attention_max_distance": 128,
        "relative_attention_num_buckets": 32,
        "tie_word_embeddings": false,
        "use_cache": true,
        "vocab_size": vocab
    })
}

/// LTX-Video 0.9.1-structured VAE (32× spatial, 8× temporal) with the given widths.
fn vae_config(latent: usize, enc: [usize; 4], enc_layers: [usize; 5], dec: [usize; 3], dec_layers: [usize; 4]) -> Value {
    json!({
        "_class_name": "AutoencoderKLLTXVideo",
        "block_out_channels": enc,
        "decoder_block_out_channels": dec,
        "decoder_causal": false,
        "decoder_inject_noise": [true, true, true, false],
        "decoder_layers_per_block": dec_layers,
        "decoder_spatio_temporal_scaling": [true, true, true],
        "down_block_types": ["LTXVideoDownBlock3D", "LTXVideoDownBlock3D", "LTXVideoDownBlock3D", "LTXVideoDownBlock3D"],
        "downsample_type": ["conv", "conv", "conv", "conv"],
        "encoder_causal": true,
        "in_channels": 3,
        "latent_channels": latent,
        "layers_per_block": enc_layers,
        "out_channels": 3,
        "patch_size": 4,
        "patch_size_t": 1,
        "resnet_norm_eps": 1e-6,
        "scaling_factor": 1.0,
        "spatial_compression_ratio": null,
        "spatio_temporal_scaling": [true, true, true, false],
        "temporal_compression_ratio": null,
        "timestep_conditioning": true,
        "upsample_factor": [2, 2, 2],
        "upsample_residual": [true, true, true]
    })
}

/// The SG-WAM config of docs/sgwam_heads.md §1 (same values as `sgwam_ref/config.py`).
#[allow(clippy::too_many_arguments)]
fn wam_config(
    name: &str,
    planner_hidden: usize,
    k: usize,
    grid: usize,
    d_r: usize,
    r_heads: usize,
    d_tg: usize,
    d_spa: usize,
    in_ch: usize,
    heads: usize,
    head_dim: usize,
    layers: usize,
    caption: usize,
    d_a: usize,
    horizon: usize,
) -> Value {
    json!({
        "model_type": "sgwam",
        "preset": name,
        "planner": {"hidden_size": planner_hidden, "num_query_tokens": 32, "num_keyframes": k, "query_order": ["base", "tg", "spa"]},
        "resampler": {
            "grid_size": [grid, grid], "hidden_size": d_r, "num_layers": 2, "num_heads": r_heads, "mlp_ratio": 4,
            "norm_eps": 1e-6, "out_dim_tg": d_tg, "out_dim_spa": d_spa
        },
        "fusion": {"pe_type": "sinusoidal", "pe_theta": 10000.0},
        "transformer": {
            "patch_size": 1, "patch_size_t": 1, "activation_fn": "gelu-approximate", "qk_norm": "rms_norm_across_heads",
            "norm_elementwise_affine": false, "norm_eps": 1e-6, "attention_bias": true, "attention_out_bias": true,
            "in_channels": in_ch, "out_channels": in_ch, "num_attention_heads": heads, "attention_head_dim": head_dim,
            "cross_attention_dim": heads * head_dim, "num_layers": layers, "caption_channels": caption
        },
        "guidance_branch": true,
        "rope_interpolation_scale": [0.32, 32.0, 32.0],
        "action_expert": {
            "hidden_size": d_a, "num_layers": layers, "state_dim": 8, "action_dim": 7, "action_horizon": horizon,
            "rope_theta": 10000.0, "ffn_mult": 4, "norm_eps": 1e-6
        },
        "sampler": {"mode": "fast", "num_steps": 10, "action_shift": 5.0, "guidance_scale": 1.0, "seed": 0}
    })
}

/// LTX-Video 0.9.0 / 0.9.1 `scheduler/scheduler_config.json`.
pub fn ltx_scheduler_config() -> Value {
    json!({
        "_class_name": "FlowMatchEulerDiscreteScheduler",
        "num_train_timesteps": 1000, "shift": 1.0, "use_dynamic_shifting": true, "base_shift": 0.95, "max_shift": 2.05,
        "base_image_seq_len": 1024, "max_image_seq_len": 4096, "shift_terminal": 0.1, "invert_sigmas": false,
        "use_karras_sigmas": false, "use_exponential_sigmas": false, "use_beta_sigmas": false, "time_shift_type": "exponential"
    })
}

/// The `vae_frame` a preset's bundle is written with: 256 × 256 for `sgwam-2b` (and any other
/// name: `VaeFrame::default()`); 64 × 96 for `tiny` and `small`, the frame size their policy
/// tests feed (a 2 × 3 latent grid per view keeps those cheap on a CPU adapter).
pub fn vae_frame(preset: &str) -> VaeFrame {
    match preset {
        "tiny" | "small" => VaeFrame { height: 64, width: 96, ..VaeFrame::default() },
        _ => VaeFrame::default(),
    }
}

/// Configs of a preset (`tiny`, `small`, `sgwam-2b`).
pub fn preset_configs(preset: &str) -> Result<PresetConfigs> {
    // tiny/small: 256 byte tokens at 0..256, specials right after; sgwam-2b: Qwen3.5's real ids.
    let small_sp =
        QwenSpecials { endoftext: 256, im_start: 257, im_end: 258, vision_start: 259, vision_end: 260, image_pad: 261, video_pad: 262 };
    let real_sp = QwenSpecials {
        endoftext: 248044,
        im_start: 248045,
        im_end: 248046,
        vision_start: 248053,
        vision_end: 248054,
        image_pad: 248056,
        video_pad: 248057,
    };
    let (qd, sp, t5, vae, wam) = match preset {
        "tiny" => (
            QwenDims {
                hidden: 64,
                layers: 4,
                inter: 128,
                vocab: 272,
                heads: 2,
                kv_heads: 1,
                head_dim: 64,
                lin_k_heads: 2,
                lin_v_heads: 4,
                lin_dim: 16,
                mrope: [3, 3, 2],
                v_depth: 2,
                v_hidden: 32,
                v_heads: 2,
                v_inter: 64,
                v_pos: 64,
            },
            small_sp,
            t5_config(32, 8, 4, 64, 2, 272),
            vae_config(16, [8, 16, 32, 32], [1, 1, 1, 1, 1], [16, 32, 64], [1, 1, 1, 1]),
            wam_config("tiny", 64, 2, 4, 32, 4, 32, 48, 16, 4, 16, 2, 32, 32, 8),
        ),
        "small" => (
            QwenDims {
                hidden: 512,
                layers: 8,
                inter: 1536,
                vocab: 272,
                heads: 4,
                kv_heads: 2,
                head_dim: 128,
                lin_k_heads: 4,
                lin_v_heads: 8,
                lin_dim: 64,
                mrope: [6, 5, 5],
                v_depth: 4,
                v_hidden: 256,
                v_heads: 4,
                v_inter: 1024,
                v_pos: 256,
            },
            small_sp,
            t5_config(512, 64, 8, 1024, 4, 272),
            vae_config(128, [32, 64, 128, 128], [1, 1, 1, 1, 1], [64, 128, 256], [1, 1, 1, 1]),
            wam_config("small", 512, 2, 8, 256, 4, 256, 512, 128, 8, 64, 4, 512, 256, 36),
        ),
        "sgwam-2b" => (
            QwenDims {
                hidden: 2048,
                layers: 24,
                inter: 6144,
                vocab: 248320,
                heads: 8,
                kv_heads: 2,
                head_dim: 256,
                lin_k_heads: 16,
                lin_v_heads: 16,
                lin_dim: 128,
                mrope: [11, 11, 10],
                v_depth: 24,
                v_hidden: 1024,
                v_heads: 16,
                v_inter: 4096,
                v_pos: 2304,
            },
            real_sp,
            t5_config(4096, 64, 64, 10240, 24, 32128),
            vae_config(128, [128, 256, 512, 512], [4, 3, 3, 3, 4], [256, 512, 1024], [5, 6, 7, 8]),
            wam_config("sgwam-2b", 2048, 4, 16, 1024, 16, 1024, 2048, 128, 32, 64, 28, 4096, 1024, 36),
        ),
        other => bail!(Input, "unknown preset {other:?}; known: {}", PRESETS.join(", ")),
    };
    let t5_specials = [("<pad>", 0u32), ("</s>", 1), ("<unk>", 2)];
    Ok(PresetConfigs {
        planner: qwen_config(&qd, &sp),
        preprocessor: qwen_preprocessor(),
        planner_tokenizer: byte_level_tokenizer(&sp.list(), 0, Some(QWEN3_5_SPLIT), None),
        text_encoder: t5,
        t5_tokenizer: byte_level_tokenizer(&t5_specials, 3, None, Some(("</s>", 1))),
        vae,
        wam,
        scheduler: ltx_scheduler_config(),
    })
}
