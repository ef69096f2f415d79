//! The diffusers `LTXVideoTransformer3DModel` config (`transformer/config.json`).
//!
//! Every dimension is read from the file; the fixed LTX choices (patch size 1,
//! GELU-tanh, qk RMSNorm across heads, no norm affine, biases everywhere) are
//! checked, so a checkpoint this engine cannot run fails at load, naming the field.

use std::path::Path;

use serde::Deserialize;

use crate::bail;
use crate::error::Result;
use crate::model::config::{parse, read_json};

fn d_patch() -> usize {
    1
}
fn d_act() -> String {
    "gelu-approximate".into()
}
fn d_qk() -> String {
    "rms_norm_across_heads".into()
}
fn d_true() -> bool {
    true
}
fn d_eps() -> f64 {
    1e-6
}

/// The fields of diffusers' config that shape the graph (extra keys such as
/// `_class_name` are ignored).
#[derive(Clone, Debug, Deserialize, PartialEq)]
pub struct LtxConfig {
    pub in_channels: usize,
    pub out_channels: usize,
    pub num_attention_heads: usize,
    pub attention_head_dim: usize,
    pub cross_attention_dim: usize,
    pub num_layers: usize,
    pub caption_channels: usize,
    #[serde(default = "d_eps")]
    pub norm_eps: f64,
    #[serde(default = "d_patch")]
    pub patch_size: usize,
    #[serde(default = "d_patch")]
    pub patch_size_t: usize,
    #[serde(default = "d_act")]
    pub activation_fn: String,
    #[serde(default = "d_qk")]
    pub qk_norm: String,
    #[serde(default)]
    pub norm_elementwise_affine: bool,
    #[serde(default = "d_true")]
    pub attention_bias: bool,
    #[serde(default = "d_true")]
    pub attention_out_bias: bool,
}

impl LtxConfig {
    /// Reads and validates `config.json` (a file, or a directory holding one).
    pub fn load(path: &Path) -> Result<Self> {
        let p = if path.is_dir() { path.join("config.json") } else { path.to_path_buf() };
        let v = read_json(&p)?;
        Self::from_json(&v, &p.display().to_string())
    }

    /// From a parsed JSON object; `what` names it in errors.
    pub fn from_json(v: &serde_json::Value, what: &str) -> Result<Self> {
        let c: LtxConfig = parse(v, what)?;
        c.validate(what)?;
        Ok(c)
    }

    pub fn validate(&self, what: &str) -> Result<()> {
        let d = self.dim();
        if self.num_attention_heads == 0 || self.attention_head_dim == 0 || self.num_layers == 0 {
            bail!(Weights, "{what}: num_attention_heads, attention_head_dim and num_layers must be positive");
        }
        if self.in_channels == 0 || self.out_channels == 0 || self.caption_channels == 0 {
            bail!(Weights, "{what}: in_channels, out_channels and caption_channels must be positive");
        }
        if !d.is_multiple_of(2) {
            bail!(Weights, "{what}: inner dim {d} (heads × head_dim) must be even for the interleaved rope");
        }
        if d / 6 < 2 {
            bail!(Weights, "{what}: inner dim {d} gives {} rope frequencies per axis; LTX needs at least 2", d / 6);
        }
        if self.cross_attention_dim != d {
            bail!(
                Weights,
                "{what}: cross_attention_dim {} must equal heads × head_dim = {d} (caption_projection emits D)",
                self.cross_attention_dim
            );
        }
        if self.patch_size != 1 || self.patch_size_t != 1 {
            bail!(
                Unsupported,
                "{what}: patch_size {} / patch_size_t {} (only 1 is supported, as in every LTX-Video release)",
                self.patch_size,
                self.patch_size_t
            );
        }
        if self.activation_fn != "gelu-approximate" {
            bail!(Unsupported, "{what}: activation_fn {:?} (only \"gelu-approximate\")", self.activation_fn);
        }
        if self.qk_norm != "rms_norm_across_heads" {
            bail!(Unsupported, "{what}: qk_norm {:?} (only \"rms_norm_across_heads\")", self.qk_norm);
        }
        if self.norm_elementwise_affine {
            bail!(Unsupported, "{what}: norm_elementwise_affine = true (LTX block norms have no affine)");
        }
        if !self.attention_bias || !self.attention_out_bias {
            bail!(Unsupported, "{what}: attention_bias and attention_out_bias must be true");
        }
        if self.norm_eps.is_nan() || self.norm_eps <= 0.0 {
            bail!(Weights, "{what}: norm_eps {} must be positive", self.norm_eps);
        }
        Ok(())
    }

    /// D = heads × head_dim.
    pub fn dim(&self) -> usize {
        self.num_attention_heads * self.attention_head_dim
    }

    /// The 2B model (LTX-Video 0.9.x): 28 × 2048, 32 heads × 64, 128 channels, T5-XXL captions.
    pub fn ltx_2b() -> Self {
        LtxConfig {
            in_channels: 128,
            out_channels: 128,
            num_attention_heads: 32,
            attention_head_dim: 64,
            cross_attention_dim: 2048,
            num_layers: 28,
            caption_channels: 4096,
            norm_eps: 1e-6,
            patch_size: 1,
            patch_size_t: 1,
            activation_fn: d_act(),
            qk_norm: d_qk(),
            norm_elementwise_affine: false,
            attention_bias: true,
            attention_out_bias: true,
        }
    }
}
