//! Qwen3.5 `config.json` (as `save_pretrained` writes `Qwen3_5Config`): the text
//! decoder, the vision tower and the special token ids, every dimension read from
//! the file. A missing or mistyped field is an error naming it
//! (`config.json: text_config.hidden_size: missing`).

use std::path::Path;

use serde_json::Value;

use crate::error::{Error, Result};
use crate::model::config::read_json;

/// Mixer of one decoder layer (`text_config.layer_types[i]`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LayerType {
    /// Gated DeltaNet (`linear_attention`).
    Linear,
    /// Gated softmax attention (`full_attention`).
    Full,
}

#[derive(Clone, Debug, PartialEq)]
pub struct TextConfig {
    /// Weight-name prefix of the decoder (`model.language_model`).
    pub prefix: String,
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub layer_types: Vec<LayerType>,
    pub rms_norm_eps: f32,
    pub tie_word_embeddings: bool,
    // Full attention.
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub head_dim: usize,
    pub attention_bias: bool,
    pub rope_theta: f64,
    pub partial_rotary_factor: f64,
    /// M-RoPE sections (T, H, W) over the rotary frequencies.
    pub mrope_section: Vec<usize>,
    // Gated DeltaNet.
    pub linear_conv_kernel_dim: usize,
    pub linear_key_head_dim: usize,
    pub linear_value_head_dim: usize,
    pub linear_num_key_heads: usize,
    pub linear_num_value_heads: usize,
    pub pad_token_id: Option<i64>,
    pub eos_token_id: Vec<i64>,
}

impl TextConfig {
    /// Rotated dims per head: `int(head_dim · partial_rotary_factor)`.
    pub fn rotary_dim(&self) -> usize {
        (self.head_dim as f64 * self.partial_rotary_factor) as usize
    }
    /// Channels of `in_proj_qkv` / the conv: 2·nk·dk + nv·dv.
    pub fn conv_dim(&self) -> usize {
        2 * self.linear_num_key_heads * self.linear_key_head_dim + self.linear_num_value_heads * self.linear_value_head_dim
    }
}

/// Activation of the vision MLP (`vision_config.hidden_act`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum VisionAct {
    GeluTanh,
    GeluErf,
}

#[derive(Clone, Debug, PartialEq)]
pub struct VisionConfig {
    /// Weight-name prefix of the vision tower (`model.visual`).
    pub prefix: String,
    pub depth: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_heads: usize,
    pub in_channels: usize,
    pub patch_size: usize,
    pub temporal_patch_size: usize,
    pub spatial_merge_size: usize,
    pub out_hidden_size: usize,
    pub num_position_embeddings: usize,
    pub rope_theta: f64,
    pub hidden_act: VisionAct,
}

impl VisionConfig {
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_heads
    }
    /// Side of the learned square position grid: isqrt(num_position_embeddings).
    pub fn pos_side(&self) -> usize {
        (self.num_position_embeddings as f64).sqrt().round() as usize
    }
    /// Values per patch row of `pixel_values`: C·tp·p·p.
    pub fn patch_dim(&self) -> usize {
        self.in_channels * self.temporal_patch_size * self.patch_size * self.patch_size
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Qwen35Config {
    pub text: TextConfig,
    pub vision: VisionConfig,
    pub image_token_id: i32,
    pub video_token_id: i32,
    pub vision_start_token_id: i32,
    pub vision_end_token_id: i32,
    pub tie_word_embeddings: bool,
}

/// Field access with errors that name the file and the dotted field path.
struct Fields<'a> {
    file: &'a str,
}

impl Fields<'_> {
    fn err(&self, path: &str, what: &str) -> Error {
        Error::Weights(format!("{}: {path}: {what}", self.file))
    }
    fn get<'v>(&self, v: &'v Value, path: &str) -> Result<&'v Value> {
        let mut cur = v;
        for part in path.split('.') {
            cur = match cur.get(part) {
                Some(x) if !x.is_null() => x,
                _ => return Err(self.err(path, "missing")),
            };
        }
        Ok(cur)
    }
    fn opt<'v>(&self, v: &'v Value, path: &str) -> Option<&'v Value> {
        self.get(v, path).ok()
    }
    fn usize(&self, v: &Value, path: &str) -> Result<usize> {
        let x = self.get(v, path)?;
        x.as_u64().map(|u| u as usize).ok_or_else(|| self.err(path, &format!("expected a non-negative integer, got {x}")))
    }
    fn pos(&self, v: &Value, path: &str) -> Result<usize> {
        let n = self.usize(v, path)?;
        if n == 0 {
            return Err(self.err(path, "must be positive"));
        }
        Ok(n)
    }
    fn f64(&self, v: &Value, path: &str) -> Result<f64> {
        let x = self.get(v, path)?;
        x.as_f64().ok_or_else(|| self.err(path, &format!("expected a number, got {x}")))
    }
    fn bool(&self, v: &Value, path: &str) -> Result<bool> {
        let x = self.get(v, path)?;
        x.as_bool().ok_or_else(|| self.err(path, &format!("expected a boolean, got {x}")))
    }
    fn str<'v>(&self, v: &'v Value, path: &str) -> Result<&'v str> {
        let x = self.get(v, path)?;
        x.as_str().ok_or_else(|| self.err(path, &format!("expected a string, got {x}")))
    }
    fn id(&self, v: &Value, path: &str) -> Result<i32> {
        let x = self.get(v, path)?;
        x.as_i64().and_then(|i| i32::try_from(i).ok()).ok_or_else(|| self.err(path, &format!("expected a token id, got {x}")))
    }
    /// The first of several paths that is present.
    fn first<'v>(&self, v: &'v Value, paths: &[&str]) -> Result<(&'v Value, String)> {
        for p in paths {
            if let Some(x) = self.opt(v, p) {
                return Ok((x, p.to_string()));
            }
        }
        Err(self.err(&paths.join(" or "), "missing"))
    }
}

impl Qwen35Config {
    /// Reads `config.json` from a checkpoint directory (or the file itself).
    pub fn load(path: &Path) -> Result<Self> {
        let file = if path.is_dir() { path.join("config.json") } else { path.to_path_buf() };
        let v = read_json(&file)?;
        Self::from_json(&v, &file.display().to_string())
    }

    /// Parses a `Qwen3_5Config` JSON value; `file` names it in errors.
    pub fn from_json(v: &Value, file: &str) -> Result<Self> {
        let f = Fields { file };
        if let Some(mt) = f.opt(v, "model_type").and_then(|m| m.as_str()) {
            if mt != "qwen3_5" {
                return Err(f.err("model_type", &format!("{mt:?} is not \"qwen3_5\"")));
            }
        }
        let text = parse_text(&f, v)?;
        let vision = parse_vision(&f, v)?;
        let cfg = Qwen35Config {
            image_token_id: f.id(v, "image_token_id")?,
            video_token_id: f.id(v, "video_token_id")?,
            vision_start_token_id: f.id(v, "vision_start_token_id")?,
            vision_end_token_id: f.id(v, "vision_end_token_id")?,
            tie_word_embeddings: f.opt(v, "tie_word_embeddings").and_then(|x| x.as_bool()).unwrap_or(text.tie_word_embeddings),
            text,
            vision,
        };
        if cfg.vision.out_hidden_size != cfg.text.hidden_size {
            return Err(f.err(
                "vision_config.out_hidden_size",
                &format!("{} differs from text_config.hidden_size {}", cfg.vision.out_hidden_size, cfg.text.hidden_size),
            ));
        }
        for (name, id) in [
            ("image_token_id", cfg.image_token_id),
            ("video_token_id", cfg.video_token_id),
            ("vision_start_token_id", cfg.vision_start_token_id),
            ("vision_end_token_id", cfg.vision_end_token_id),
        ] {
            if id < 0 || id as usize >= cfg.text.vocab_size {
                return Err(f.err(name, &format!("{id} is outside the vocabulary of {}", cfg.text.vocab_size)));
            }
        }
        Ok(cfg)
    }
}

fn parse_text(f: &Fields, root: &Value) -> Result<TextConfig> {
    let t = f.get(root, "text_config")?;
    let p = |k: &str| format!("text_config.{k}");
    // Field access relative to text_config, errors still naming the full path.
    let us = |k: &str| f.pos(root, &p(k));
    let n_layers = us("num_hidden_layers")?;
    let layer_types = match f.opt(t, "layer_types") {
        Some(lt) => {
            let arr = lt.as_array().ok_or_else(|| f.err(&p("layer_types"), "expected a list"))?;
            let mut out = vec![];
            for (i, x) in arr.iter().enumerate() {
                out.push(match x.as_str() {
                    Some("linear_attention") => LayerType::Linear,
                    Some("full_attention") => LayerType::Full,
                    _ => return Err(f.err(&format!("text_config.layer_types[{i}]"), &format!("unknown layer type {x}"))),
                });
            }
            out
        }
        None => {
            // Upstream's fallback: every `full_attention_interval`-th layer is full attention.
            let every = f
                .pos(root, &p("full_attention_interval"))
                .map_err(|_| f.err(&p("layer_types"), "missing (and no full_attention_interval)"))?;
            (0..n_layers).map(|i| if (i + 1) % every == 0 { LayerType::Full } else { LayerType::Linear }).collect()
        }
    };
    if layer_types.len() != n_layers {
        return Err(f.err(&p("layer_types"), &format!("{} entries for num_hidden_layers = {n_layers}", layer_types.len())));
    }
    let act = f.str(root, &p("hidden_act"))?;
    if act != "silu" {
        return Err(f.err(&p("hidden_act"), &format!("{act:?} is not supported (the trunk implements \"silu\")")));
    }
    // RoPE: `rope_parameters` (transformers ≥ 5) or the older flat `rope_theta` / `rope_scaling`.
    let (theta_v, _) = f.first(root, &[&p("rope_parameters.rope_theta"), &p("rope_theta")])?;
    let rope_theta = theta_v.as_f64().ok_or_else(|| f.err(&p("rope_parameters.rope_theta"), "expected a number"))?;
    let (prf_v, prf_path) = f.first(root, &[&p("rope_parameters.partial_rotary_factor"), &p("partial_rotary_factor")])?;
    let partial_rotary_factor = prf_v.as_f64().ok_or_else(|| f.err(&prf_path, "expected a number"))?;
    let (sec_v, sec_path) = f.first(root, &[&p("rope_parameters.mrope_section"), &p("rope_scaling.mrope_section")])?;
    let mrope_section: Vec<usize> = sec_v
        .as_array()
        .and_then(|a| a.iter().map(|x| x.as_u64().map(|u| u as usize)).collect::<Option<Vec<_>>>())
        .ok_or_else(|| f.err(&sec_path, &format!("expected a list of integers, got {sec_v}")))?;
    if let Some(rt) = f.opt(root, &p("rope_parameters.rope_type")).and_then(|x| x.as_str()) {
        if rt != "default" {
            return Err(f.err(&p("rope_parameters.rope_type"), &format!("{rt:?} is not supported (\"default\")")));
        }
    }
    let ids = |k: &str| -> Vec<i64> {
        match f.opt(t, k) {
            Some(Value::Array(a)) => a.iter().filter_map(|x| x.as_i64()).collect(),
            Some(x) => x.as_i64().into_iter().collect(),
            None => vec![],
        }
    };
    let cfg = TextConfig {
        prefix: "model.language_model".into(),
        vocab_size: us("vocab_size")?,
        hidden_size: us("hidden_size")?,
        intermediate_size: us("intermediate_size")?,
        num_hidden_layers: n_layers,
        layer_types,
        rms_norm_eps: f.f64(root, &p("rms_norm_eps"))? as f32,
        tie_word_embeddings: f.opt(t, "tie_word_embeddings").and_then(|x| x.as_bool()).unwrap_or(false),
        num_attention_heads: us("num_attention_heads")?,
        num_key_value_heads: us("num_key_value_heads")?,
        head_dim: us("head_dim")?,
        attention_bias: match f.opt(t, "attention_bias") {
            Some(_) => f.bool(root, &p("attention_bias"))?,
            None => false,
        },
        rope_theta,
        partial_rotary_factor,
        mrope_section,
        linear_conv_kernel_dim: us("linear_conv_kernel_dim")?,
        linear_key_head_dim: us("linear_key_head_dim")?,
        linear_value_head_dim: us("linear_value_head_dim")?,
        linear_num_key_heads: us("linear_num_key_heads")?,
        linear_num_value_heads: us("linear_num_value_heads")?,
        pad_token_id: f.opt(t, "pad_token_id").and_then(|x| x.as_i64()),
        eos_token_id: ids("eos_token_id"),
    };
    if !cfg.num_attention_heads.is_multiple_of(cfg.num_key_value_heads) {
        return Err(f.err(
            &p("num_key_value_heads"),
            &format!("{} does not divide num_attention_heads {}", cfg.num_key_value_heads, cfg.num_attention_heads),
        ));
    }
    if !cfg.linear_num_value_heads.is_multiple_of(cfg.linear_num_key_heads) {
        return Err(f.err(
            &p("linear_num_key_heads"),
            &format!("{} does not divide linear_num_value_heads {}", cfg.linear_num_key_heads, cfg.linear_num_value_heads),
        ));
    }
    let rd = cfg.rotary_dim();
    if !rd.is_multiple_of(2) || rd == 0 || rd > cfg.head_dim {
        return Err(f.err(&prf_path, &format!("gives {rd} rotary dims of head_dim {}: must be even, in (0, head_dim]", cfg.head_dim)));
    }
    if cfg.mrope_section.len() != 3 {
        return Err(f.err(&sec_path, &format!("{:?} must have 3 entries (T, H, W)", cfg.mrope_section)));
    }
    // Each section counts rotary frequencies (rd / 2 of them); larger is a corrupt config.
    if let Some(s) = cfg.mrope_section.iter().find(|&&s| s > rd / 2) {
        return Err(f.err(&sec_path, &format!("entry {s} exceeds the {} rotary frequencies (rotary dims {rd} / 2)", rd / 2)));
    }
    Ok(cfg)
}

fn parse_vision(f: &Fields, root: &Value) -> Result<VisionConfig> {
    f.get(root, "vision_config")?;
    let p = |k: &str| format!("vision_config.{k}");
    let us = |k: &str| f.pos(root, &p(k));
    let act = f.str(root, &p("hidden_act"))?;
    let hidden_act = match act {
        "gelu_pytorch_tanh" | "gelu_new" | "gelu_fast" => VisionAct::GeluTanh,
        "gelu" => VisionAct::GeluErf,
        _ => return Err(f.err(&p("hidden_act"), &format!("{act:?} is not supported (gelu_pytorch_tanh | gelu)"))),
    };
    let (theta_v, theta_path) = f.first(root, &[&p("rope_parameters.rope_theta"), &p("rope_theta")])?;
    let cfg = VisionConfig {
        prefix: "model.visual".into(),
        depth: us("depth")?,
        hidden_size: us("hidden_size")?,
        intermediate_size: us("intermediate_size")?,
        num_heads: us("num_heads")?,
        in_channels: us("in_channels")?,
        patch_size: us("patch_size")?,
        temporal_patch_size: us("temporal_patch_size")?,
        spatial_merge_size: us("spatial_merge_size")?,
        out_hidden_size: us("out_hidden_size")?,
        num_position_embeddings: us("num_position_embeddings")?,
        rope_theta: theta_v.as_f64().ok_or_else(|| f.err(&theta_path, "expected a number"))?,
        hidden_act,
    };
    if !cfg.hidden_size.is_multiple_of(cfg.num_heads) || !cfg.head_dim().is_multiple_of(4) {
        return Err(f.err(
            &p("num_heads"),
            &format!("hidden_size {} / num_heads {} must give a head dim divisible by 4", cfg.hidden_size, cfg.num_heads),
        ));
    }
    let side = cfg.pos_side();
    if side * side != cfg.num_position_embeddings {
        return Err(f.err(&p("num_position_embeddings"), &format!("{} is not a square", cfg.num_position_embeddings)));
    }
    Ok(cfg)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn golden_cfg(case: &str) -> Value {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("kernels_tests/golden/qwen3_5").join(case).join("config.json");
        read_json(&p).unwrap()
    }

    #[test]
    fn parses_every_committed_case() {
        let c = Qwen35Config::from_json(&golden_cfg("tiny_vheads"), "config.json").unwrap();
        assert_eq!(c.text.linear_num_value_heads, 4);
        assert_eq!(c.text.linear_value_head_dim, 8);
        assert_eq!(c.text.layer_types, vec![LayerType::Linear, LayerType::Linear, LayerType::Linear, LayerType::Full]);
        assert_eq!(c.text.rotary_dim(), 8);
        assert_eq!(c.vision.patch_size, 8);
        assert_eq!(c.vision.pos_side(), 4);
        assert_eq!(c.image_token_id, 117);
        let c2 = Qwen35Config::from_json(&golden_cfg("tiny_bf16_two_images"), "config.json").unwrap();
        assert_eq!(c2.text.mrope_section, vec![2, 1, 1]);
    }

    #[test]
    fn errors_name_the_field() {
        let mut v = golden_cfg("tiny_f32");
        v["text_config"].as_object_mut().unwrap().remove("linear_key_head_dim");
        let e = Qwen35Config::from_json(&v, "x/config.json").unwrap_err().to_string();
        assert!(e.contains("x/config.json") && e.contains("text_config.linear_key_head_dim") && e.contains("missing"), "{e}");
        let mut v = golden_cfg("tiny_f32");
        v["vision_config"]["depth"] = Value::String("two".into());
        let e = Qwen35Config::from_json(&v, "config.json").unwrap_err().to_string();
        assert!(e.contains("vision_config.depth"), "{e}");
        let mut v = golden_cfg("tiny_f32");
        v["text_config"]["layer_types"] = serde_json::json!(["linear_attention", "full_attention"]);
        let e = Qwen35Config::from_json(&v, "config.json").unwrap_err().to_string();
        assert!(e.contains("text_config.layer_types") && e.contains("num_hidden_layers"), "{e}");
        let mut v = golden_cfg("tiny_f32");
        v["text_config"]["num_key_value_heads"] = serde_json::json!(3);
        let e = Qwen35Config::from_json(&v, "config.json").unwrap_err().to_string();
        assert!(e.contains("num_key_value_heads"), "{e}");
        // Found by the manifest fuzz target: a huge section overflowed the M-RoPE table builder.
        let mut v = golden_cfg("tiny_f32");
        let sec = v["text_config"]["rope_parameters"]["mrope_section"].as_array().cloned();
        assert!(sec.is_some(), "tiny_f32 keeps mrope_section under rope_parameters");
        v["text_config"]["rope_parameters"]["mrope_section"] = serde_json::json!([3, u64::MAX, 1]);
        let e = Qwen35Config::from_json(&v, "config.json").unwrap_err().to_string();
        assert!(e.contains("mrope_section") && e.contains("rotary frequencies"), "{e}");
    }
}
