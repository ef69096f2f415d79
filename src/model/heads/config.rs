//! The `sgwam.*` heads' part of an SG-WAM `config.json` (docs/sgwam_heads.md §1):
//! `planner.*` (query tokens, keyframes), `resampler.*`, `fusion.*`, and the video
//! expert width D = `transformer.num_attention_heads · transformer.attention_head_dim`.
//! Other keys of the file (transformer, action expert, sampler) are read elsewhere.

use std::path::Path;

use serde::Deserialize;

use crate::bail;
use crate::error::{Error, Result};
use crate::model::config::{parse, read_json};

/// A query-token branch. `Base` feeds both resamplers; `Tg` / `Spa` have one resampler each.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Branch {
    Base,
    Tg,
    Spa,
}

impl Branch {
    pub const ALL: [Branch; 3] = [Branch::Base, Branch::Tg, Branch::Spa];

    pub fn name(self) -> &'static str {
        match self {
            Branch::Base => "base",
            Branch::Tg => "tg",
            Branch::Spa => "spa",
        }
    }

    pub fn parse(s: &str) -> Result<Branch> {
        Ok(match s {
            "base" => Branch::Base,
            "tg" => Branch::Tg,
            "spa" => Branch::Spa,
            _ => bail!(Weights, "planner.query_order: unknown branch {s:?} (base | tg | spa)"),
        })
    }
}

/// Where the query tokens go after the prompt: `copies` (= K keyframes) copies of
/// `tokens_per_branch` (= Q) tokens of each branch, branches in `order`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct QueryLayout {
    pub tokens_per_branch: usize,
    pub copies: usize,
    pub order: [Branch; 3],
}

impl QueryLayout {
    /// Tokens in one copy (3Q).
    pub fn copy_len(&self) -> usize {
        3 * self.tokens_per_branch
    }
    /// All query tokens (K·3Q).
    pub fn total(&self) -> usize {
        self.copies * self.copy_len()
    }
    /// Offset of `branch`'s tokens inside one copy.
    pub fn branch_offset(&self, branch: Branch) -> usize {
        self.order.iter().position(|&b| b == branch).expect("order is a permutation") * self.tokens_per_branch
    }
}

/// Everything the planner-side heads need.
#[derive(Clone, Debug, PartialEq)]
pub struct HeadsConfig {
    /// `planner.hidden_size`: width of the image states E and the query states.
    pub planner_hidden: usize,
    /// `planner.num_query_tokens` (Q).
    pub num_query_tokens: usize,
    /// `planner.num_keyframes` (K).
    pub num_keyframes: usize,
    /// `planner.query_order`.
    pub query_order: [Branch; 3],
    /// `resampler.grid_size` [gh, gw]; P = gh·gw.
    pub grid: [usize; 2],
    /// `resampler.hidden_size` (d_r).
    pub resampler_hidden: usize,
    /// `resampler.num_layers` (L_r).
    pub resampler_layers: usize,
    /// `resampler.num_heads` (n_r).
    pub resampler_heads: usize,
    /// `resampler.mlp_ratio`.
    pub mlp_ratio: usize,
    /// `resampler.norm_eps`.
    pub norm_eps: f32,
    /// `resampler.out_dim_tg` (d_tg).
    pub out_dim_tg: usize,
    /// `resampler.out_dim_spa` (d_spa).
    pub out_dim_spa: usize,
    /// `fusion.pe_theta`.
    pub pe_theta: f64,
    /// D, the video expert width (`transformer.num_attention_heads · attention_head_dim`).
    pub video_width: usize,
}

#[derive(Deserialize)]
struct RawPlanner {
    hidden_size: usize,
    #[serde(default = "d_q")]
    num_query_tokens: usize,
    #[serde(default = "d_k")]
    num_keyframes: usize,
    #[serde(default = "d_order")]
    query_order: Vec<String>,
}

#[derive(Deserialize)]
struct RawResampler {
    #[serde(default = "d_grid")]
    grid_size: Vec<usize>,
    #[serde(default = "d_dr")]
    hidden_size: usize,
    #[serde(default = "d_layers")]
    num_layers: usize,
    #[serde(default = "d_heads")]
    num_heads: usize,
    #[serde(default = "d_ratio")]
    mlp_ratio: usize,
    #[serde(default = "d_eps")]
    norm_eps: f64,
    #[serde(default = "d_tg")]
    out_dim_tg: usize,
    #[serde(default = "d_spa")]
    out_dim_spa: usize,
}

#[derive(Deserialize)]
struct RawFusion {
    #[serde(default = "d_pe_type")]
    pe_type: String,
    #[serde(default = "d_theta")]
    pe_theta: f64,
}

#[derive(Deserialize)]
struct RawTransformer {
    num_attention_heads: usize,
    attention_head_dim: usize,
}

// Defaults: SPEC §2–3 (Q 32, K 4, order base/tg/spa, P 16×16, d_r 1024, L_r 2, 16 heads,
// d_tg 1024, d_spa 2048, sinusoidal PE with theta 1e4).
fn d_q() -> usize {
    32
}
fn d_k() -> usize {
    4
}
fn d_order() -> Vec<String> {
    vec!["base".into(), "tg".into(), "spa".into()]
}
fn d_grid() -> Vec<usize> {
    vec![16, 16]
}
fn d_dr() -> usize {
    1024
}
fn d_layers() -> usize {
    2
}
fn d_heads() -> usize {
    16
}
fn d_ratio() -> usize {
    4
}
fn d_eps() -> f64 {
    1e-6
}
fn d_tg() -> usize {
    1024
}
fn d_spa() -> usize {
    2048
}
fn d_pe_type() -> String {
    "sinusoidal".into()
}
fn d_theta() -> f64 {
    10000.0
}

impl HeadsConfig {
    /// Reads the heads' keys of an SG-WAM `config.json` (a file or a checkpoint directory).
    pub fn from_file(path: &Path) -> Result<Self> {
        let p = if path.is_dir() { path.join("config.json") } else { path.to_path_buf() };
        let v = read_json(&p)?;
        Self::from_json(&v, &p.display().to_string())
    }

    /// From a parsed `config.json`; `what` names the file in errors.
    pub fn from_json(v: &serde_json::Value, what: &str) -> Result<Self> {
        let section = |k: &str| v.get(k).cloned().ok_or_else(|| Error::Weights(format!("{what}: missing section {k:?}")));
        let planner: RawPlanner = parse(&section("planner")?, &format!("{what}: planner"))?;
        let resampler: RawResampler = parse(&section("resampler")?, &format!("{what}: resampler"))?;
        let fusion: RawFusion = match v.get("fusion") {
            Some(f) => parse(f, &format!("{what}: fusion"))?,
            None => RawFusion { pe_type: d_pe_type(), pe_theta: d_theta() },
        };
        let tr: RawTransformer = parse(&section("transformer")?, &format!("{what}: transformer"))?;
        if fusion.pe_type != "sinusoidal" {
            bail!(Weights, "{what}: fusion.pe_type {:?} is not supported (only \"sinusoidal\")", fusion.pe_type);
        }
        if resampler.grid_size.len() != 2 {
            bail!(Weights, "{what}: resampler.grid_size must be [gh, gw], got {:?}", resampler.grid_size);
        }
        if planner.query_order.len() != 3 {
            bail!(Weights, "{what}: planner.query_order must list base, tg, spa once each, got {:?}", planner.query_order);
        }
        let mut order = [Branch::Base; 3];
        for (i, s) in planner.query_order.iter().enumerate() {
            order[i] = Branch::parse(s).map_err(|e| Error::Weights(format!("{what}: {e}")))?;
        }
        let cfg = HeadsConfig {
            planner_hidden: planner.hidden_size,
            num_query_tokens: planner.num_query_tokens,
            num_keyframes: planner.num_keyframes,
            query_order: order,
            grid: [resampler.grid_size[0], resampler.grid_size[1]],
            resampler_hidden: resampler.hidden_size,
            resampler_layers: resampler.num_layers,
            resampler_heads: resampler.num_heads,
            mlp_ratio: resampler.mlp_ratio,
            norm_eps: resampler.norm_eps as f32,
            out_dim_tg: resampler.out_dim_tg,
            out_dim_spa: resampler.out_dim_spa,
            pe_theta: fusion.pe_theta,
            video_width: tr.num_attention_heads * tr.attention_head_dim,
        };
        cfg.validate().map_err(|e| Error::Weights(format!("{what}: {e}")))?;
        Ok(cfg)
    }

    /// The sizes of docs/sgwam_heads.md §1 for `sgwam-2b`, `small` and `tiny`.
    pub fn preset(name: &str) -> Result<Self> {
        let (hidden, k, grid, dr, heads, tg, spa, d) = match name {
            "sgwam-2b" => (2048, 4, 16, 1024, 16, 1024, 2048, 2048),
            "small" => (512, 2, 8, 256, 4, 256, 512, 512),
            "tiny" => (64, 2, 4, 32, 4, 32, 48, 64),
            _ => bail!(Input, "unknown heads preset {name:?} (sgwam-2b | small | tiny)"),
        };
        Ok(HeadsConfig {
            planner_hidden: hidden,
            num_query_tokens: 32,
            num_keyframes: k,
            query_order: [Branch::Base, Branch::Tg, Branch::Spa],
            grid: [grid, grid],
            resampler_hidden: dr,
            resampler_layers: 2,
            resampler_heads: heads,
            mlp_ratio: 4,
            norm_eps: 1e-6,
            out_dim_tg: tg,
            out_dim_spa: spa,
            pe_theta: 10000.0,
            video_width: d,
        })
    }

    pub fn validate(&self) -> Result<()> {
        let mut seen = [false; 3];
        for b in self.query_order {
            let i = Branch::ALL.iter().position(|&x| x == b).unwrap();
            if std::mem::replace(&mut seen[i], true) {
                bail!(Weights, "planner.query_order lists {:?} twice", b.name());
            }
        }
        let pos = [
            ("planner.hidden_size", self.planner_hidden),
            ("planner.num_query_tokens", self.num_query_tokens),
            ("planner.num_keyframes", self.num_keyframes),
            ("resampler.grid_size[0]", self.grid[0]),
            ("resampler.grid_size[1]", self.grid[1]),
            ("resampler.hidden_size", self.resampler_hidden),
            ("resampler.num_heads", self.resampler_heads),
            ("resampler.mlp_ratio", self.mlp_ratio),
            ("resampler.out_dim_tg", self.out_dim_tg),
            ("resampler.out_dim_spa", self.out_dim_spa),
        ];
        for (k, v) in pos {
            if v == 0 {
                bail!(Weights, "{k} must be positive");
            }
        }
        if !self.resampler_hidden.is_multiple_of(self.resampler_heads) {
            bail!(
                Weights,
                "resampler.hidden_size {} is not divisible by resampler.num_heads {}",
                self.resampler_hidden,
                self.resampler_heads
            );
        }
        if self.video_width < 6 {
            bail!(Weights, "video width D = {} is below 6: the fusion PE needs D div 6 ≥ 1 frequencies", self.video_width);
        }
        if !(self.norm_eps > 0.0 && self.norm_eps.is_finite()) {
            bail!(Weights, "resampler.norm_eps must be positive, got {}", self.norm_eps);
        }
        if !(self.pe_theta > 0.0 && self.pe_theta.is_finite()) {
            bail!(Weights, "fusion.pe_theta must be positive, got {}", self.pe_theta);
        }
        Ok(())
    }

    /// P, grid cells per keyframe.
    pub fn num_grid(&self) -> usize {
        self.grid[0] * self.grid[1]
    }
    pub fn resampler_head_dim(&self) -> usize {
        self.resampler_hidden / self.resampler_heads
    }
    /// d_m of a resampler branch (`Tg` or `Spa`).
    pub fn out_dim(&self, branch: Branch) -> Result<usize> {
        match branch {
            Branch::Tg => Ok(self.out_dim_tg),
            Branch::Spa => Ok(self.out_dim_spa),
            Branch::Base => bail!(Input, "the base branch has no resampler"),
        }
    }
    pub fn query_layout(&self) -> QueryLayout {
        QueryLayout { tokens_per_branch: self.num_query_tokens, copies: self.num_keyframes, order: self.query_order }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_golden_config_and_rejects_bad_fields() {
        let text = include_str!("../../../kernels_tests/golden/sgwam/resampler_fusion/config.json");
        let v: serde_json::Value = serde_json::from_str(text).unwrap();
        let c = HeadsConfig::from_json(&v, "config.json").unwrap();
        assert_eq!(c, HeadsConfig::preset("tiny").unwrap());
        let mut bad = v.clone();
        bad["planner"]["query_order"] = serde_json::json!(["base", "tg", "tg"]);
        let e = HeadsConfig::from_json(&bad, "x.json").unwrap_err().to_string();
        assert!(e.contains("twice"), "{e}");
        let mut bad = v.clone();
        bad["resampler"]["num_heads"] = serde_json::json!(5);
        assert!(HeadsConfig::from_json(&bad, "x.json").unwrap_err().to_string().contains("divisible"));
        let mut bad = v;
        bad["fusion"]["pe_type"] = serde_json::json!("learned");
        assert!(HeadsConfig::from_json(&bad, "x.json").unwrap_err().to_string().contains("pe_type"));
    }
}
