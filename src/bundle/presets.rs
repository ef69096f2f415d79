//! Presets (`tiny`, `small`, `sgwam-2b`; SPEC §9) and the parameter lists of every component.
//!
//! * `preset_configs(preset)`: the upstream-format configs of all four components.
//! * `component_params(component, config)`: every tensor (name, shape) a component's checkpoint
//!   holds, derived from its config by the upstream naming schemes (Qwen3.5 `transformers`,
//!   T5 `transformers`, diffusers `AutoencoderKLLTXVideo`, docs/sgwam_heads.md §2). The
//!   conformance tests check them against the committed golden checkpoints. The model code's
//!   recording builders must produce the same lists; `param_specs` is the one place that
//!   decides which source `weights_tool init` uses.
//! * `param_specs(preset)`: the hook `weights_tool init` calls.

use serde_json::{json, Value};

use super::manifest::Component;
use super::ParamList;
use crate::bail;
use crate::error::{Error, Result};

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

/// THE hook of `weights_tool init --preset P`: configs + parameter lists of every component.
/// Today the lists come from `component_params` (upstream naming, checked against the goldens);
/// the model code's `GraphBuilder::recording` lists can replace them here without touching init.
pub fn param_specs(preset: &str) -> Result<Vec<ComponentSpec>> {
    let cfg = preset_configs(preset)?;
    let mut out = vec![];
    for c in Component::ALL {
        let config = cfg.config(c).clone();
        let params = component_params(c, &config).map_err(|e| Error::Weights(format!("preset {preset}, {c}: {e}")))?;
        out.push(ComponentSpec {
            component: c,
            tokenizer: match c {
                Component::Planner => Some(cfg.planner_tokenizer.clone()),
                Component::TextEncoder => Some(cfg.t5_tokenizer.clone()),
                _ => None,
            },
            preprocessor: (c == Component::Planner).then(|| cfg.preprocessor.clone()),
            scheduler: (c == Component::Wam).then(|| cfg.scheduler.clone()),
            config,
            params,
        });
    }
    Ok(out)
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

/// GPT-2 byte → printable char map (`bytes_to_unicode`), as byte-level BPE vocabularies spell bytes.
fn byte_chars() -> Vec<char> {
    let mut bs: Vec<u32> = (b'!' as u32..=b'~' as u32).chain(0xA1..=0xAC).chain(0xAE..=0xFF).collect();
    let mut cs = bs.clone();
    let mut n = 0;
    for b in 0..256u32 {
        if !bs.contains(&b) {
            bs.push(b);
            cs.push(256 + n);
            n += 1;
        }
    }
    let mut out = vec!['\0'; 256];
    for (b, c) in bs.iter().zip(cs) {
        out[*b as usize] = char::from_u32(c).unwrap();
    }
    out
}

/// A byte-level BPE `tokenizer.json` without merges (every byte one token) plus special tokens
/// at fixed ids: what random-init bundles ship. `byte_offset` is the id of byte 0.
/// `split_regex`: the Qwen3.5 pre-tokenizer pattern (or none). `eos`: appended by the
/// post-processor (T5 style).
pub fn byte_level_tokenizer(specials: &[(&str, u32)], byte_offset: u32, split_regex: Option<&str>, eos: Option<(&str, u32)>) -> Value {
    let chars = byte_chars();
    let mut vocab = serde_json::Map::new();
    for (b, c) in chars.iter().enumerate() {
        vocab.insert(c.to_string(), json!(byte_offset + b as u32));
    }
    for (s, id) in specials {
        vocab.insert(s.to_string(), json!(id));
    }
    let added: Vec<Value> = specials
        .iter()
        .map(|(s, id)| json!({"id": id, "content": s, "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true}))
        .collect();
    let byte_level = json!({"type": "ByteLevel", "add_prefix_space": false, "trim_offsets": false, "use_regex": split_regex.is_none()});
    let pre = match split_regex {
        Some(re) => json!({"type": "Sequence", "pretokenizers": [
            {"type": "Split", "pattern": {"Regex": re}, "behavior": "Isolated", "invert": false},
            byte_level
        ]}),
        None => byte_level.clone(),
    };
    let post = match eos {
        Some((tok, id)) => json!({
            "type": "TemplateProcessing",
            "single": [{"Sequence": {"id": "A", "type_id": 0}}, {"SpecialToken": {"id": tok, "type_id": 0}}],
            "pair": [{"Sequence": {"id": "A", "type_id": 0}}, {"SpecialToken": {"id": tok, "type_id": 0}},
                     {"Sequence": {"id": "B", "type_id": 0}}, {"SpecialToken": {"id": tok, "type_id": 0}}],
            "special_tokens": {tok: {"id": tok, "ids": [id], "tokens": [tok]}}
        }),
        None => json!({"type": "ByteLevel", "add_prefix_space": false, "trim_offsets": false, "use_regex": false}),
    };
    json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": added,
        "normalizer": {"type": "NFC"},
        "pre_tokenizer": pre,
        "post_processor": post,
        "decoder": {"type": "ByteLevel", "add_prefix_space": false, "trim_offsets": false, "use_regex": false},
        "model": {
            "type": "BPE", "dropout": null, "unk_token": null, "continuing_subword_prefix": null, "end_of_word_suffix": null,
            "fuse_unk": false, "byte_fallback": false, "ignore_merges": false, "vocab": vocab, "merges": []
        }
    })
}

/// The Qwen3.5 pre-tokenizer split pattern (SPEC §2).
pub const QWEN3_5_SPLIT: &str =
    r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?[\p{L}\p{M}]+|\p{N}| ?[^\s\p{L}\p{M}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+";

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

// ---- parameter lists -------------------------------------------------------------

/// Reads config fields with errors naming the dotted path.
struct Cfg<'a> {
    v: &'a Value,
    what: String,
}

impl<'a> Cfg<'a> {
    fn new(v: &'a Value, what: &str) -> Self {
        Cfg { v, what: what.to_string() }
    }
    fn get(&self, path: &str) -> Result<&'a Value> {
        let mut cur = self.v;
        for k in path.split('.') {
            cur = cur.get(k).ok_or_else(|| Error::Weights(format!("{}: config field {path} is missing", self.what)))?;
        }
        Ok(cur)
    }
    fn usize(&self, path: &str) -> Result<usize> {
        let v = self.get(path)?;
        v.as_u64()
            .map(|x| x as usize)
            .ok_or_else(|| Error::Weights(format!("{}: config field {path} must be a non-negative integer, got {v}", self.what)))
    }
    fn usize_or(&self, path: &str, default: usize) -> Result<usize> {
        if self.get(path).map(|v| v.is_null()).unwrap_or(true) {
            Ok(default)
        } else {
            self.usize(path)
        }
    }
    fn bool_or(&self, path: &str, default: bool) -> Result<bool> {
        match self.get(path) {
            Err(_) => Ok(default),
            Ok(Value::Null) => Ok(default),
            Ok(v) => {
                v.as_bool().ok_or_else(|| Error::Weights(format!("{}: config field {path} must be true or false, got {v}", self.what)))
            }
        }
    }
    fn str_or(&self, path: &str, default: &'a str) -> Result<&'a str> {
        match self.get(path) {
            Err(_) => Ok(default),
            Ok(v) => v.as_str().ok_or_else(|| Error::Weights(format!("{}: config field {path} must be a string, got {v}", self.what))),
        }
    }
    fn list<T>(&self, path: &str, f: impl Fn(&Value) -> Option<T>) -> Result<Vec<T>> {
        let v = self.get(path)?;
        v.as_array()
            .and_then(|a| a.iter().map(&f).collect::<Option<Vec<T>>>())
            .ok_or_else(|| Error::Weights(format!("{}: config field {path} must be a list of the right type, got {v}", self.what)))
    }
    fn usizes(&self, path: &str) -> Result<Vec<usize>> {
        self.list(path, |x| x.as_u64().map(|x| x as usize))
    }
    fn bools(&self, path: &str) -> Result<Vec<bool>> {
        self.list(path, |x| x.as_bool())
    }
}

struct P(ParamList);

impl P {
    fn add(&mut self, name: impl Into<String>, shape: &[usize]) {
        self.0.push((name.into(), shape.to_vec()));
    }
    fn linear(&mut self, prefix: &str, out: usize, inp: usize, bias: bool) {
        self.add(format!("{prefix}.weight"), &[out, inp]);
        if bias {
            self.add(format!("{prefix}.bias"), &[out]);
        }
    }
    fn ln(&mut self, prefix: &str, d: usize) {
        self.add(format!("{prefix}.weight"), &[d]);
        self.add(format!("{prefix}.bias"), &[d]);
    }
}

/// Every tensor of a component's checkpoint, derived from its config.
pub fn component_params(c: Component, config: &Value) -> Result<ParamList> {
    match c {
        Component::Planner => qwen_params(config),
        Component::TextEncoder => t5_params(config),
        Component::Vae => vae_params(config),
        Component::Wam => wam_params(config),
    }
}

fn qwen_params(config: &Value) -> Result<ParamList> {
    let c = Cfg::new(config, "planner");
    let mut p = P(vec![]);
    let t = "text_config";
    let h = c.usize(&format!("{t}.hidden_size"))?;
    let n_layers = c.usize(&format!("{t}.num_hidden_layers"))?;
    let inter = c.usize(&format!("{t}.intermediate_size"))?;
    let vocab = c.usize(&format!("{t}.vocab_size"))?;
    let heads = c.usize(&format!("{t}.num_attention_heads"))?;
    let kv = c.usize(&format!("{t}.num_key_value_heads"))?;
    let hd = c.usize_or(&format!("{t}.head_dim"), h / heads.max(1))?;
    let nk = c.usize(&format!("{t}.linear_num_key_heads"))?;
    let nv = c.usize(&format!("{t}.linear_num_value_heads"))?;
    let dk = c.usize(&format!("{t}.linear_key_head_dim"))?;
    let dv = c.usize(&format!("{t}.linear_value_head_dim"))?;
    let conv = c.usize(&format!("{t}.linear_conv_kernel_dim"))?;
    let bias = c.bool_or(&format!("{t}.attention_bias"), false)?;
    let types = c.list(&format!("{t}.layer_types"), |v| v.as_str().map(String::from))?;
    if types.len() != n_layers {
        bail!(Weights, "planner: text_config.layer_types has {} entries, num_hidden_layers is {n_layers}", types.len());
    }
    let lm = "model.language_model";
    p.add(format!("{lm}.embed_tokens.weight"), &[vocab, h]);
    for (i, ty) in types.iter().enumerate() {
        let l = format!("{lm}.layers.{i}");
        p.add(format!("{l}.input_layernorm.weight"), &[h]);
        p.add(format!("{l}.post_attention_layernorm.weight"), &[h]);
        p.linear(&format!("{l}.mlp.gate_proj"), inter, h, false);
        p.linear(&format!("{l}.mlp.up_proj"), inter, h, false);
        p.linear(&format!("{l}.mlp.down_proj"), h, inter, false);
        match ty.as_str() {
            "linear_attention" => {
                let a = format!("{l}.linear_attn");
                let qkv = 2 * nk * dk + nv * dv;
                p.linear(&format!("{a}.in_proj_qkv"), qkv, h, false);
                p.linear(&format!("{a}.in_proj_z"), nv * dv, h, false);
                p.linear(&format!("{a}.in_proj_b"), nv, h, false);
                p.linear(&format!("{a}.in_proj_a"), nv, h, false);
                p.add(format!("{a}.conv1d.weight"), &[qkv, 1, conv]);
                p.add(format!("{a}.dt_bias"), &[nv]);
                p.add(format!("{a}.A_log"), &[nv]);
                p.add(format!("{a}.norm.weight"), &[dv]);
                p.linear(&format!("{a}.out_proj"), h, nv * dv, false);
            }
            "full_attention" => {
                let a = format!("{l}.self_attn");
                p.linear(&format!("{a}.q_proj"), heads * hd * 2, h, bias);
                p.linear(&format!("{a}.k_proj"), kv * hd, h, bias);
                p.linear(&format!("{a}.v_proj"), kv * hd, h, bias);
                p.linear(&format!("{a}.o_proj"), h, heads * hd, bias);
                p.add(format!("{a}.q_norm.weight"), &[hd]);
                p.add(format!("{a}.k_norm.weight"), &[hd]);
            }
            other => bail!(Weights, "planner: text_config.layer_types[{i}] = {other:?} (want linear_attention or full_attention)"),
        }
    }
    p.add(format!("{lm}.norm.weight"), &[h]);
    let v = "vision_config";
    let vh = c.usize(&format!("{v}.hidden_size"))?;
    let depth = c.usize(&format!("{v}.depth"))?;
    let vi = c.usize(&format!("{v}.intermediate_size"))?;
    let ps = c.usize(&format!("{v}.patch_size"))?;
    let tps = c.usize(&format!("{v}.temporal_patch_size"))?;
    let inc = c.usize_or(&format!("{v}.in_channels"), 3)?;
    let merge = c.usize(&format!("{v}.spatial_merge_size"))?;
    let out = c.usize(&format!("{v}.out_hidden_size"))?;
    let npos = c.usize(&format!("{v}.num_position_embeddings"))?;
    let vm = "model.visual";
    p.add(format!("{vm}.patch_embed.proj.weight"), &[vh, inc, tps, ps, ps]);
    p.add(format!("{vm}.patch_embed.proj.bias"), &[vh]);
    p.add(format!("{vm}.pos_embed.weight"), &[npos, vh]);
    for j in 0..depth {
        let b = format!("{vm}.blocks.{j}");
        p.ln(&format!("{b}.norm1"), vh);
        p.ln(&format!("{b}.norm2"), vh);
        p.linear(&format!("{b}.attn.qkv"), 3 * vh, vh, true);
        p.linear(&format!("{b}.attn.proj"), vh, vh, true);
        p.linear(&format!("{b}.mlp.linear_fc1"), vi, vh, true);
        p.linear(&format!("{b}.mlp.linear_fc2"), vh, vi, true);
    }
    let mh = vh * merge * merge;
    p.ln(&format!("{vm}.merger.norm"), vh);
    p.linear(&format!("{vm}.merger.linear_fc1"), mh, mh, true);
    p.linear(&format!("{vm}.merger.linear_fc2"), out, mh, true);
    Ok(p.0)
}

fn t5_params(config: &Value) -> Result<ParamList> {
    let c = Cfg::new(config, "text_encoder");
    let d = c.usize("d_model")?;
    let dkv = c.usize("d_kv")?;
    let heads = c.usize("num_heads")?;
    let dff = c.usize("d_ff")?;
    let layers = c.usize("num_layers")?;
    let vocab = c.usize("vocab_size")?;
    let buckets = c.usize_or("relative_attention_num_buckets", 32)?;
    let gated = c.str_or("feed_forward_proj", "relu")?.starts_with("gated-");
    let inner = heads * dkv;
    let mut p = P(vec![]);
    p.add("shared.weight", &[vocab, d]);
    for i in 0..layers {
        let b = format!("encoder.block.{i}.layer");
        for n in ["q", "k", "v"] {
            p.linear(&format!("{b}.0.SelfAttention.{n}"), inner, d, false);
        }
        p.linear(&format!("{b}.0.SelfAttention.o"), d, inner, false);
        if i == 0 {
            p.add(format!("{b}.0.SelfAttention.relative_attention_bias.weight"), &[buckets, heads]);
        }
        p.add(format!("{b}.0.layer_norm.weight"), &[d]);
        if gated {
            p.linear(&format!("{b}.1.DenseReluDense.wi_0"), dff, d, false);
            p.linear(&format!("{b}.1.DenseReluDense.wi_1"), dff, d, false);
        } else {
            p.linear(&format!("{b}.1.DenseReluDense.wi"), dff, d, false);
        }
        p.linear(&format!("{b}.1.DenseReluDense.wo"), d, dff, false);
        p.add(format!("{b}.1.layer_norm.weight"), &[d]);
    }
    p.add("encoder.final_layer_norm.weight", &[d]);
    Ok(p.0)
}

fn conv3d(p: &mut P, prefix: &str, out: usize, inp: usize, k: usize) {
    p.add(format!("{prefix}.weight"), &[out, inp, k, k, k]);
    p.add(format!("{prefix}.bias"), &[out]);
}

fn time_embedder(p: &mut P, prefix: &str, dim: usize) {
    p.linear(&format!("{prefix}.timestep_embedder.linear_1"), dim, 256, true);
    p.linear(&format!("{prefix}.timestep_embedder.linear_2"), dim, dim, true);
}

/// diffusers `LTXVideoResnetBlock3d`.
fn vae_resnet(p: &mut P, prefix: &str, inp: usize, out: usize, noise: bool, temb: bool) {
    conv3d(p, &format!("{prefix}.conv1.conv"), out, inp, 3);
    conv3d(p, &format!("{prefix}.conv2.conv"), out, out, 3);
    if inp != out {
        p.ln(&format!("{prefix}.norm3"), inp);
        conv3d(p, &format!("{prefix}.conv_shortcut.conv"), out, inp, 1);
    }
    if noise {
        p.add(format!("{prefix}.per_channel_scale1"), &[inp, 1, 1]);
        p.add(format!("{prefix}.per_channel_scale2"), &[inp, 1, 1]);
    }
    if temb {
        p.add(format!("{prefix}.scale_shift_table"), &[4, inp]);
    }
}

fn vae_params(config: &Value) -> Result<ParamList> {
    let c = Cfg::new(config, "vae");
    let mut p = P(vec![]);
    let inc = c.usize_or("in_channels", 3)?;
    let outc = c.usize_or("out_channels", 3)?;
    let latent = c.usize("latent_channels")?;
    let bo = c.usizes("block_out_channels")?;
    let types = c.list("down_block_types", |v| v.as_str().map(String::from))?;
    let sts = c.bools("spatio_temporal_scaling")?;
    let layers = c.usizes("layers_per_block")?;
    let ds_type = match c.get("downsample_type") {
        Ok(_) => c.list("downsample_type", |v| v.as_str().map(String::from))?,
        Err(_) => vec!["conv".to_string(); types.len()],
    };
    let patch = c.usize_or("patch_size", 4)?;
    let dbo = c.usizes("decoder_block_out_channels")?;
    let dlayers = c.usizes("decoder_layers_per_block")?;
    let dsts = c.bools("decoder_spatio_temporal_scaling")?;
    let inject = c.bools("decoder_inject_noise")?;
    let up_res = c.bools("upsample_residual")?;
    let up_fac = c.usizes("upsample_factor")?;
    let tc = c.bool_or("timestep_conditioning", false)?;
    let short = |what: &str, have: usize, need: usize| -> Result<()> {
        if have < need {
            bail!(Weights, "vae: config field {what} has {have} entries, the block layout needs {need}");
        }
        Ok(())
    };
    if bo.is_empty() || types.is_empty() || dbo.is_empty() {
        bail!(Weights, "vae: block_out_channels, down_block_types and decoder_block_out_channels must be non-empty");
    }

    // encoder
    let is_095 = types.last().map(|s| s == "LTXVideo095DownBlock3D").unwrap_or(false);
    let nblk = bo.len() - usize::from(is_095);
    short("down_block_types", types.len(), nblk)?;
    short("spatio_temporal_scaling", sts.len(), nblk)?;
    short("layers_per_block", layers.len(), nblk + 1)?;
    short("downsample_type", ds_type.len(), nblk)?;
    if is_095 {
        short("block_out_channels", bo.len(), nblk + 1)?;
    }
    let mut oc = bo[0];
    conv3d(&mut p, "encoder.conv_in.conv", oc, inc * patch * patch, 3);
    for i in 0..nblk {
        let ic = oc;
        oc = if !is_095 {
            if i + 1 < nblk {
                bo[i + 1]
            } else {
                bo[i]
            }
        } else {
            bo[i + 1]
        };
        let b = format!("encoder.down_blocks.{i}");
        for j in 0..layers[i] {
            vae_resnet(&mut p, &format!("{b}.resnets.{j}"), ic, ic, false, false);
        }
        match types[i].as_str() {
            "LTXVideoDownBlock3D" => {
                if sts[i] {
                    conv3d(&mut p, &format!("{b}.downsamplers.0.conv"), ic, ic, 3);
                }
                if ic != oc {
                    vae_resnet(&mut p, &format!("{b}.conv_out"), ic, oc, false, false);
                }
            }
            "LTXVideo095DownBlock3D" => {
                if sts[i] {
                    let stride = match ds_type[i].as_str() {
                        "conv" => None,
                        "spatial" => Some(4),
                        "temporal" => Some(2),
                        "spatiotemporal" => Some(8),
                        other => bail!(Weights, "vae: downsample_type[{i}] = {other:?} is unknown"),
                    };
                    match stride {
                        None => conv3d(&mut p, &format!("{b}.downsamplers.0.conv"), ic, ic, 3),
                        Some(s) => conv3d(&mut p, &format!("{b}.downsamplers.0.conv.conv"), oc / s, ic, 3),
                    }
                }
            }
            other => bail!(Weights, "vae: down_block_types[{i}] = {other:?} is unknown"),
        }
    }
    for j in 0..*layers.last().unwrap() {
        vae_resnet(&mut p, &format!("encoder.mid_block.resnets.{j}"), oc, oc, false, false);
    }
    conv3d(&mut p, "encoder.conv_out.conv", latent + 1, oc, 3);

    // decoder (lists reversed as diffusers does)
    let n = dbo.len();
    short("decoder_layers_per_block", dlayers.len(), n + 1)?;
    short("decoder_spatio_temporal_scaling", dsts.len(), n)?;
    short("decoder_inject_noise", inject.len(), n + 1)?;
    short("upsample_residual", up_res.len(), n)?;
    short("upsample_factor", up_fac.len(), n)?;
    let rev = |v: &[usize], len: usize| -> Vec<usize> { v[..len].iter().rev().copied().collect() };
    let revb = |v: &[bool], len: usize| -> Vec<bool> { v[..len].iter().rev().copied().collect() };
    let dbo_r = rev(&dbo, n);
    let dl_r: Vec<usize> = dlayers.iter().rev().copied().collect();
    let inj_r: Vec<bool> = inject.iter().rev().copied().collect();
    let dsts_r = revb(&dsts, n);
    let uf_r = rev(&up_fac, n);
    let mut oc = dbo_r[0];
    conv3d(&mut p, "decoder.conv_in.conv", oc, latent, 3);
    if tc {
        time_embedder(&mut p, "decoder.mid_block.time_embedder", oc * 4);
    }
    for j in 0..dl_r[0] {
        vae_resnet(&mut p, &format!("decoder.mid_block.resnets.{j}"), oc, oc, inj_r[0], tc);
    }
    for i in 0..n {
        if uf_r[i] == 0 {
            bail!(Weights, "vae: upsample_factor entries must be >= 1");
        }
        let ic = oc / uf_r[i];
        oc = dbo_r[i] / uf_r[i];
        let b = format!("decoder.up_blocks.{i}");
        if tc {
            time_embedder(&mut p, &format!("{b}.time_embedder"), ic * 4);
        }
        if ic != oc {
            vae_resnet(&mut p, &format!("{b}.conv_in"), ic, oc, inj_r[i + 1], tc);
        }
        if dsts_r[i] {
            let up_in = oc * uf_r[i];
            conv3d(&mut p, &format!("{b}.upsamplers.0.conv.conv"), up_in * 8 / uf_r[i], up_in, 3);
        }
        for j in 0..dl_r[i + 1] {
            vae_resnet(&mut p, &format!("{b}.resnets.{j}"), oc, oc, inj_r[i + 1], tc);
        }
    }
    conv3d(&mut p, "decoder.conv_out.conv", outc * patch * patch, oc, 3);
    if tc {
        p.add("decoder.timestep_scale_multiplier", &[]);
        time_embedder(&mut p, "decoder.time_embedder", oc * 2);
        p.add("decoder.scale_shift_table", &[2, oc]);
    }
    p.add("latents_mean", &[latent]);
    p.add("latents_std", &[latent]);
    Ok(p.0)
}

fn wam_params(config: &Value) -> Result<ParamList> {
    let c = Cfg::new(config, "wam");
    let mut p = P(vec![]);
    let hidden = c.usize("planner.hidden_size")?;
    let q = c.usize("planner.num_query_tokens")?;
    let grid = c.usizes("resampler.grid_size")?;
    if grid.len() != 2 {
        bail!(Weights, "wam: config field resampler.grid_size must be [gh, gw]");
    }
    let pp = grid[0] * grid[1];
    let dr = c.usize("resampler.hidden_size")?;
    let lr = c.usize("resampler.num_layers")?;
    let ratio = c.usize("resampler.mlp_ratio")?;
    let dtg = c.usize("resampler.out_dim_tg")?;
    let dspa = c.usize("resampler.out_dim_spa")?;
    let heads = c.usize("transformer.num_attention_heads")?;
    let hd = c.usize("transformer.attention_head_dim")?;
    let d = heads * hd;
    let cin = c.usize("transformer.in_channels")?;
    let cout = c.usize_or("transformer.out_channels", cin)?;
    let layers = c.usize("transformer.num_layers")?;
    let cap = c.usize("transformer.caption_channels")?;
    let guid = c.bool_or("guidance_branch", true)?;
    let da = c.usize("action_expert.hidden_size")?;
    let a_layers = c.usize("action_expert.num_layers")?;
    let s = c.usize("action_expert.state_dim")?;
    let a = c.usize("action_expert.action_dim")?;
    let mult = c.usize("action_expert.ffn_mult")?;
    if a_layers != layers {
        bail!(Weights, "wam: action_expert.num_layers ({a_layers}) must equal transformer.num_layers ({layers})");
    }

    for m in ["base", "tg", "spa"] {
        p.add(format!("sgwam.queries.{m}"), &[q, hidden]);
    }
    for (m, dm) in [("tg", dtg), ("spa", dspa)] {
        let r = format!("sgwam.resampler_{m}");
        p.add(format!("{r}.queries"), &[pp, dr]);
        p.linear(&format!("{r}.mem_proj"), dr, hidden, true);
        for j in 0..lr {
            let l = format!("{r}.layers.{j}");
            p.ln(&format!("{l}.norm_q"), dr);
            p.ln(&format!("{l}.norm_kv"), dr);
            for pr in ["q_proj", "k_proj", "v_proj", "o_proj"] {
                p.linear(&format!("{l}.attn.{pr}"), dr, dr, true);
            }
            p.ln(&format!("{l}.norm_mlp"), dr);
            p.linear(&format!("{l}.mlp.fc1"), ratio * dr, dr, true);
            p.linear(&format!("{l}.mlp.fc2"), dr, ratio * dr, true);
        }
        p.ln(&format!("{r}.norm_out"), dr);
        p.linear(&format!("{r}.proj_out"), dm, dr, true);
    }
    p.linear("sgwam.fusion.proj_tg", d, dtg, true);
    p.linear("sgwam.fusion.proj_spa", d, dspa, true);
    p.add("sgwam.fusion.gate", &[1]);

    p.linear("proj_in", d, cin, true);
    p.linear("time_embed.emb.timestep_embedder.linear_1", d, 256, true);
    p.linear("time_embed.emb.timestep_embedder.linear_2", d, d, true);
    p.linear("time_embed.linear", 6 * d, d, true);
    p.linear("caption_projection.linear_1", d, cap, true);
    p.linear("caption_projection.linear_2", d, d, true);
    let attn = |p: &mut P, pre: &str, dq: usize| {
        for n in ["to_q", "to_k", "to_v"] {
            p.linear(&format!("{pre}.{n}"), d, dq, true);
        }
        p.add(format!("{pre}.norm_q.weight"), &[d]);
        p.add(format!("{pre}.norm_k.weight"), &[d]);
        p.linear(&format!("{pre}.to_out.0"), dq, d, true);
    };
    for i in 0..layers {
        let b = format!("transformer_blocks.{i}");
        p.add(format!("{b}.scale_shift_table"), &[6, d]);
        attn(&mut p, &format!("{b}.attn1"), d);
        attn(&mut p, &format!("{b}.attn2"), d);
        if guid {
            attn(&mut p, &format!("{b}.attn_guid"), d);
        }
        p.linear(&format!("{b}.ff.net.0.proj"), 4 * d, d, true);
        p.linear(&format!("{b}.ff.net.2"), d, 4 * d, true);
    }
    p.add("scale_shift_table", &[2, d]);
    p.linear("proj_out", cout, d, true);

    let ae = "action_expert";
    p.linear(&format!("{ae}.state_in"), da, s, true);
    p.linear(&format!("{ae}.action_in"), da, a, true);
    p.linear(&format!("{ae}.time_embed.emb.timestep_embedder.linear_1"), da, 256, true);
    p.linear(&format!("{ae}.time_embed.emb.timestep_embedder.linear_2"), da, da, true);
    p.linear(&format!("{ae}.time_embed.linear"), 6 * da, da, true);
    for i in 0..layers {
        let b = format!("{ae}.transformer_blocks.{i}");
        p.add(format!("{b}.scale_shift_table"), &[6, da]);
        attn(&mut p, &format!("{b}.attn1"), da);
        p.linear(&format!("{b}.ff.net.0.proj"), mult * da, da, true);
        p.linear(&format!("{b}.ff.net.2"), da, mult * da, true);
    }
    p.add(format!("{ae}.scale_shift_table"), &[2, da]);
    p.linear(&format!("{ae}.action_out"), a, da, true);
    Ok(p.0)
}
