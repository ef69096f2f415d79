//! The T5 v1.1 encoder (`transformers` `T5EncoderModel`), the text encoder
//! LTX-Video uses (SPEC §4; exact walkthrough in docs/golden/t5.md):
//!
//! ```text
//! x = shared.weight[ids]                                   (no √d scaling, no positions)
//! bias[h, i, j] = relative_attention_bias[bucket(j − i), h]   (layer 0's table, every layer)
//! per layer:  x += o(attn(q, k, v; scale 1, + bias (+ key mask)))     on rms(x)·w
//!             x += wo(gelu_new(wi_0 h) ⊙ wi_1 h)                      on rms(x)·w
//! out = rms(x)·final_layer_norm.weight
//! ```
//!
//! The bucket ids depend only on L, so the host computes them once
//! (`relative_position_buckets`) and feeds them as the i32 input `BUCKETS`;
//! the graph gathers the bias rows, permutes them to [1, H, L, L] once, and
//! every layer's attention adds them (`MaskKind::HeadBias`, or
//! `HeadBiasKeys` when the padding mask is used inside T5).
//!
//! Masking inside T5 follows the config field `mask_in_encoder` (default
//! false: diffusers' `LTXPipeline`; true: Lightricks / `LTXConditionPipeline`).
//! Either way the policy's text encoder (`policy::text_encoder`) passes the tokenizer mask to
//! the DiT's cross-attention.

pub mod tokenizer;

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::bail;
use crate::error::{Error, Result};
use crate::graph::{AttnCfg, GraphBuilder, MaskKind, Unary, Var};
use crate::model::config;
use crate::tensor::Tensors;
use crate::tensor::{DType, Rng, Tensor};
use crate::weights::WeightStore;

pub use tokenizer::T5Tokenizer;

/// Graph input: token ids, i32 [B, L].
pub const INPUT_IDS: &str = "input_ids";
/// Graph input (only when the mask is used inside T5): 1 = real token, 0 = pad, f32 [B, L].
pub const ATTENTION_MASK: &str = "attention_mask";
/// Graph input: relative position bucket of (query i, key j), i32 [L, L] (see `relative_position_buckets`).
pub const BUCKETS: &str = "t5.relative_position_bucket";
/// Graph output: the encoder's last hidden state [B, L, d_model].
pub const OUTPUT: &str = "last_hidden_state";

fn d_buckets() -> usize {
    32
}
fn d_max_distance() -> usize {
    128
}
fn d_eps() -> f64 {
    1e-6
}
fn d_ffp() -> String {
    "gated-gelu".into()
}
fn d_max_length() -> usize {
    128
}

/// The encoder's config: upstream `config.json` fields (names as transformers writes
/// them) plus the two pipeline fields of SPEC §4 (`mask_in_encoder`, `max_length`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct T5Config {
    pub vocab_size: usize,
    pub d_model: usize,
    pub d_kv: usize,
    pub num_heads: usize,
    pub d_ff: usize,
    pub num_layers: usize,
    #[serde(default = "d_buckets")]
    pub relative_attention_num_buckets: usize,
    #[serde(default = "d_max_distance")]
    pub relative_attention_max_distance: usize,
    #[serde(default = "d_eps")]
    pub layer_norm_epsilon: f64,
    /// `"gated-gelu"` (v1.1: gelu_new, gated), `"relu"` (v1.0), or `[gated-]act`.
    #[serde(default = "d_ffp")]
    pub feed_forward_proj: String,
    #[serde(default)]
    pub pad_token_id: Option<i64>,
    #[serde(default)]
    pub eos_token_id: Option<i64>,
    /// Pass the padding mask into T5's attention (Lightricks) or not (diffusers LTXPipeline, the default).
    #[serde(default)]
    pub mask_in_encoder: bool,
    /// Instruction length after EOS + padding / truncation (diffusers: 128).
    #[serde(default = "d_max_length")]
    pub max_length: usize,
}

/// The FFN's activation and whether it is gated, from `feed_forward_proj` as transformers
/// derives them (`"gated-gelu"` means gelu_new, the tanh approximation).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FeedForward {
    pub act: Unary,
    pub gated: bool,
}

impl T5Config {
    /// google/t5-v1_1-xxl (the LTX-Video text encoder; `sgwam-2b`).
    pub fn xxl() -> T5Config {
        T5Config {
            vocab_size: 32128,
            d_model: 4096,
            d_kv: 64,
            num_heads: 64,
            d_ff: 10240,
            num_layers: 24,
            relative_attention_num_buckets: 32,
            relative_attention_max_distance: 128,
            layer_norm_epsilon: 1e-6,
            feed_forward_proj: "gated-gelu".into(),
            pad_token_id: Some(0),
            eos_token_id: Some(1),
            mask_in_encoder: false,
            max_length: 128,
        }
    }

    /// The built-in `tiny` preset (tests): the committed goldens' sizes with the vocab of
    /// the tiny tokenizer (`assets/tiny/t5_tokenizer.json`, 128 pieces).
    pub fn tiny() -> T5Config {
        T5Config {
            vocab_size: tokenizer::TINY_VOCAB,
            d_model: 32,
            d_kv: 8,
            num_heads: 4,
            d_ff: 48,
            num_layers: 2,
            max_length: 32,
            ..T5Config::xxl()
        }
    }

    /// Reads an upstream `config.json` and checks it.
    pub fn from_file(path: &Path) -> Result<T5Config> {
        let v = config::read_json(path)?;
        let cfg: T5Config = config::parse(&v, &path.display().to_string())?;
        cfg.validate().map_err(|e| Error::Weights(format!("{}: {e}", path.display())))?;
        Ok(cfg)
    }

    pub fn inner_dim(&self) -> usize {
        self.num_heads * self.d_kv
    }
    pub fn pad_id(&self) -> i32 {
        self.pad_token_id.unwrap_or(0) as i32
    }
    pub fn eos_id(&self) -> i32 {
        self.eos_token_id.unwrap_or(1) as i32
    }

    pub fn feed_forward(&self) -> Result<FeedForward> {
        let f = self.feed_forward_proj.as_str();
        let (gated, act) = match f.split_once('-') {
            Some(("gated", a)) => (true, a),
            None => (false, f),
            _ => bail!(Weights, "feed_forward_proj {f:?}: expected `act` or `gated-act`"),
        };
        let act = match act {
            // transformers maps "gated-gelu" to gelu_new; plain "gelu" is the erf GELU.
            "gelu" if gated => Unary::GeluTanh,
            "gelu" => Unary::GeluErf,
            "gelu_new" | "gelu_pytorch_tanh" => Unary::GeluTanh,
            "relu" => Unary::Relu,
            "silu" | "swish" => Unary::Silu,
            _ => bail!(Unsupported, "feed_forward_proj {f:?}: activation {act:?} (supported: gelu, gelu_new, relu, silu)"),
        };
        Ok(FeedForward { act, gated })
    }

    pub fn validate(&self) -> Result<()> {
        for (name, v) in [
            ("vocab_size", self.vocab_size),
            ("d_model", self.d_model),
            ("d_kv", self.d_kv),
            ("num_heads", self.num_heads),
            ("d_ff", self.d_ff),
            ("num_layers", self.num_layers),
            ("max_length", self.max_length),
        ] {
            if v == 0 {
                bail!(Weights, "T5 config field {name} must be positive");
            }
        }
        let me = self.relative_attention_num_buckets / 4;
        if me == 0 {
            bail!(Weights, "T5 config: relative_attention_num_buckets {} < 4", self.relative_attention_num_buckets);
        }
        if self.relative_attention_max_distance <= me {
            bail!(
                Weights,
                "T5 config: relative_attention_max_distance {} must exceed the exact range {me} (num_buckets / 4)",
                self.relative_attention_max_distance
            );
        }
        if !(self.layer_norm_epsilon > 0.0 && self.layer_norm_epsilon.is_finite()) {
            bail!(Weights, "T5 config: layer_norm_epsilon {} must be positive", self.layer_norm_epsilon);
        }
        for (name, id) in [("pad_token_id", self.pad_id()), ("eos_token_id", self.eos_id())] {
            if id < 0 || id as usize >= self.vocab_size {
                bail!(Weights, "T5 config: {name} {id} is outside the vocab of {}", self.vocab_size);
            }
        }
        self.feed_forward()?;
        Ok(())
    }

    /// Parameter count of the encoder (embedding included).
    pub fn parameters(&self) -> usize {
        let (d, i, f) = (self.d_model, self.inner_dim(), self.d_ff);
        let ffn = if self.feed_forward().map(|x| x.gated).unwrap_or(true) { 3 * d * f } else { 2 * d * f };
        self.vocab_size * d + self.relative_attention_num_buckets * self.num_heads + self.num_layers * (4 * d * i + ffn + 2 * d) + d
    }
}

/// T5's bidirectional relative position bucket of `rel` = key − query
/// (`T5Attention._relative_position_bucket`, evaluated in f32 as torch does).
pub fn relative_position_bucket(rel: i64, num_buckets: usize, max_distance: usize) -> usize {
    let nb = num_buckets / 2;
    let base = if rel > 0 { nb } else { 0 };
    let a = rel.unsigned_abs() as usize;
    let me = nb / 2;
    if a < me {
        return base + a;
    }
    // torch: log(f32(a) / me) / f32(math.log(max_distance / me)) * (nb − me), truncated.
    let den = (max_distance as f64 / me as f64).ln() as f32;
    let large = me as f32 + ((a as f32 / me as f32).ln() / den * (nb - me) as f32);
    base + (large as i64 as usize).min(nb - 1)
}

/// Buckets of every (query i, key j) for length `l`, row-major [L, L], as the graph input `BUCKETS`.
pub fn relative_position_buckets(cfg: &T5Config, l: usize) -> Tensor {
    let mut v = Vec::with_capacity(l * l);
    for i in 0..l {
        for j in 0..l {
            let b = relative_position_bucket(j as i64 - i as i64, cfg.relative_attention_num_buckets, cfg.relative_attention_max_distance);
            v.push(b as i32);
        }
    }
    Tensor::new_i32(&[l, l], v).expect("l·l values")
}

/// Name of the embedding table: `shared.weight`, or `encoder.embed_tokens.weight` where a
/// checkpoint carries only that one (same values; transformers ties them).
pub fn embedding_name(weights: &WeightStore) -> &'static str {
    if !weights.contains("shared.weight") && weights.contains("encoder.embed_tokens.weight") {
        "encoder.embed_tokens.weight"
    } else {
        "shared.weight"
    }
}

fn rms(b: &mut GraphBuilder, x: Var, name: &str, cfg: &T5Config) -> Result<Var> {
    let w = b.weight(name, &[cfg.d_model])?;
    b.rms_norm(x, Some(w), cfg.d_model, cfg.layer_norm_epsilon as f32, false)
}

/// The encoder on `ids` (i32 [B, L]). `mask` (f32 [B, L], 1 = token, 0 = pad): the padding
/// mask applied over keys inside T5, or `None` for no mask (diffusers `LTXPipeline`).
/// Adds the input `BUCKETS` (i32 [L, L]); returns the last hidden state [B, L, d_model].
pub fn encoder(b: &mut GraphBuilder, cfg: &T5Config, ids: Var, mask: Option<Var>) -> Result<Var> {
    cfg.validate()?;
    let ff = cfg.feed_forward()?;
    let s = b.shape(ids).to_vec();
    if s.len() != 2 || b.dtype(ids) != DType::I32 {
        bail!(Shape, "t5 encoder: ids must be i32 [B, L], got {:?} {s:?}", b.dtype(ids));
    }
    let (bn, l) = (s[0], s[1]);
    if let Some(m) = mask {
        if b.shape(m) != [bn, l] || b.dtype(m) != DType::F32 {
            bail!(Shape, "t5 encoder: mask must be f32 [{bn}, {l}], got {:?} {:?}", b.dtype(m), b.shape(m));
        }
    }
    let (d, h, inner) = (cfg.d_model, cfg.num_heads, cfg.inner_dim());
    let emb = embedding_name(b.weights());
    let table = b
        .weight_packed(emb, &[cfg.vocab_size, d])
        .map_err(|e| Error::Weights(format!("{e} (the T5 embedding is shared.weight or encoder.embed_tokens.weight)")))?;
    let mut x = b.scoped("encoder.embed_tokens", |b| b.gather(table, ids))?;
    // Relative position bias, once: [L·L] bucket ids → [L, L, H] rows → [1, H, L, L].
    let bias = b.scoped("encoder.relative_attention_bias", |b| {
        let buckets = b.input(BUCKETS, &[l, l], DType::I32);
        let t = b.weight_packed(
            "encoder.block.0.layer.0.SelfAttention.relative_attention_bias.weight",
            &[cfg.relative_attention_num_buckets, h],
        )?;
        let g = b.gather(t, buckets)?;
        let p = b.permute(g, &[2, 0, 1])?;
        b.reshape(p, &[1, h, l, l])
    })?;
    // Key padding as an additive mask: 1 → 0, 0 → f32::MIN (torch's finfo(f32).min).
    let key_mask = match mask {
        Some(m) => Some(b.scoped("encoder.key_mask", |b| Ok(b.affine(m, f32::MAX, f32::MIN)))?),
        None => None,
    };
    let attn =
        AttnCfg { n_heads: h, n_kv_heads: h, head_dim: cfg.d_kv, scale: 1.0, causal: false, mask: MaskKind::HeadBias, two_segments: false };
    for i in 0..cfg.num_layers {
        let p = format!("encoder.block.{i}.layer");
        x = b.scoped(&format!("encoder.block.{i}"), |b| {
            let hn = rms(b, x, &format!("{p}.0.layer_norm.weight"), cfg)?;
            let sa = format!("{p}.0.SelfAttention");
            let q = b.linear(hn, &format!("{sa}.q"), inner, false)?;
            let k = b.linear(hn, &format!("{sa}.k"), inner, false)?;
            let v = b.linear(hn, &format!("{sa}.v"), inner, false)?;
            let a = b.attention_biased(q, k, v, None, bias, key_mask, attn)?;
            let x1 = b.linear_res(a, &format!("{sa}.o"), d, false, Some(x))?;
            let hn = rms(b, x1, &format!("{p}.1.layer_norm.weight"), cfg)?;
            let ffp = format!("{p}.1.DenseReluDense");
            let g = if ff.gated {
                let a = b.linear(hn, &format!("{ffp}.wi_0"), cfg.d_ff, false)?;
                let c = b.linear(hn, &format!("{ffp}.wi_1"), cfg.d_ff, false)?;
                b.glu(a, c, ff.act)?
            } else {
                let a = b.linear(hn, &format!("{ffp}.wi"), cfg.d_ff, false)?;
                b.unary(a, ff.act)
            };
            b.linear_res(g, &format!("{ffp}.wo"), d, false, Some(x1))
        })?;
    }
    b.scoped("encoder.final_layer_norm", |b| rms(b, x, "encoder.final_layer_norm.weight", cfg))
}

/// A whole encoder graph for batch `batch` and length `len`: inputs `INPUT_IDS`, `BUCKETS`
/// and, if `cfg.mask_in_encoder`, `ATTENTION_MASK`; output `OUTPUT`.
pub fn build_graph(b: &mut GraphBuilder, cfg: &T5Config, batch: usize, len: usize) -> Result<()> {
    let ids = b.input(INPUT_IDS, &[batch, len], DType::I32);
    let mask = if cfg.mask_in_encoder { Some(b.input(ATTENTION_MASK, &[batch, len], DType::F32)) } else { None };
    let y = encoder(b, cfg, ids, mask)?;
    b.output(OUTPUT, y);
    Ok(())
}

/// The graph inputs for `ids` (i32, [B, L] row-major) and the 0/1 `mask` (same shape).
pub fn graph_inputs(cfg: &T5Config, batch: usize, ids: &[i32], mask: &[f32]) -> Result<Tensors> {
    if batch == 0 || !ids.len().is_multiple_of(batch) || mask.len() != ids.len() {
        bail!(Input, "t5 inputs: {} ids and {} mask values for batch {batch}", ids.len(), mask.len());
    }
    let l = ids.len() / batch;
    let mut t = Tensors::new();
    t.insert(INPUT_IDS.into(), Tensor::new_i32(&[batch, l], ids.to_vec())?);
    t.insert(BUCKETS.into(), relative_position_buckets(cfg, l));
    if cfg.mask_in_encoder {
        t.insert(ATTENTION_MASK.into(), Tensor::new(&[batch, l], mask.to_vec())?);
    }
    Ok(t)
}

/// Every parameter the encoder reads (name, shape), in graph order, from the model code
/// itself (a recording build over an empty store).
pub fn parameter_shapes(cfg: &T5Config) -> Result<Vec<(String, Vec<usize>)>> {
    let empty = WeightStore::new();
    let mut b = GraphBuilder::recording(&empty);
    build_graph(&mut b, cfg, 1, 1)?;
    Ok(b.recorded().to_vec())
}

/// Random weights for `cfg` in `dtype`, initialized like `weights_tool/python/gen_t5.py`
/// (embeddings and bias N(0, 1), norm scales U(0.5, 1.5), q N(0, (d·d_kv)^-½), others
/// N(0, fan_in^-½)): the `tiny` preset's checkpoint and the benches' models.
pub fn random_weights(cfg: &T5Config, seed: u64, dtype: DType) -> Result<WeightStore> {
    let mut rng = Rng::new(seed);
    let mut ws = WeightStore::new();
    for (name, shape) in parameter_shapes(cfg)? {
        let n: usize = shape.iter().product();
        let data: Vec<f32> = if name.contains("layer_norm") {
            (0..n).map(|_| 0.5 + rng.uniform()).collect()
        } else if name.ends_with("relative_attention_bias.weight") || shape == [cfg.vocab_size, cfg.d_model] {
            rng.normal_vec(n, 1.0)
        } else if name.ends_with(".q.weight") {
            rng.normal_vec(n, ((cfg.d_model * cfg.d_kv) as f32).powf(-0.5))
        } else {
            rng.normal_vec(n, (shape[1] as f32).powf(-0.5))
        };
        let dt = if name.contains("layer_norm") { DType::F32 } else { dtype };
        ws.insert_as(&name, dt, &shape, &data);
    }
    Ok(ws)
}
