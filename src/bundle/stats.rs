//! Action / state normalization statistics and the (un)normalization the policy
//! applies outside the model (docs/bundle.md §"Normalization").
//!
//! The model works in a normalized space. Per dimension d:
//!
//! * `quantile` (q01/q99, openpi's quantile norm): normalized x ∈ [−1, 1] maps to
//!   `a = (x + 1)/2 · (q99 − q01 + eps) + q01`; the inverse `x = 2(a − q01)/(q99 − q01 + eps) − 1`.
//! * `mean_std`: `a = x · (std + eps) + mean`; inverse `x = (a − mean)/(std + eps)`.
//!
//! `eps` defaults to 0 (openpi uses 1e-6). Actions are *un*-normalized (model → robot),
//! the state is normalized (robot → model). Arithmetic in f64, results rounded to f32.

use serde::{Deserialize, Serialize};

use crate::bail;
use crate::error::Result;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NormMode {
    Quantile,
    MeanStd,
}

/// Statistics of one vector (the action or the state), one value per dimension.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NormStats {
    pub mode: NormMode,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q01: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q99: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mean: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub std: Option<Vec<f64>>,
    /// Added to the range (quantile) or to std (mean_std); 0 unless given.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub eps: f64,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

/// `normalization` in `sgwam.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalization {
    pub action: NormStats,
    pub state: NormStats,
}

impl NormStats {
    pub fn quantile(q01: Vec<f64>, q99: Vec<f64>) -> Self {
        NormStats { mode: NormMode::Quantile, q01: Some(q01), q99: Some(q99), mean: None, std: None, eps: 0.0 }
    }
    pub fn mean_std(mean: Vec<f64>, std: Vec<f64>) -> Self {
        NormStats { mode: NormMode::MeanStd, q01: None, q99: None, mean: Some(mean), std: Some(std), eps: 0.0 }
    }
    /// Identity statistics (mean 0, std 1) of `dim` dimensions: what random-init bundles carry.
    pub fn identity(dim: usize) -> Self {
        Self::mean_std(vec![0.0; dim], vec![1.0; dim])
    }

    /// The number of dimensions (length of the active mode's arrays; 0 if they are absent).
    pub fn dim(&self) -> usize {
        match self.mode {
            NormMode::Quantile => self.q01.as_ref().map_or(0, |v| v.len()),
            NormMode::MeanStd => self.mean.as_ref().map_or(0, |v| v.len()),
        }
    }

    /// Problems of these statistics for a vector of `dim` dimensions, each naming
    /// `what` (e.g. `normalization.action`) and the field/index. `invertible`: the
    /// normalize direction is needed (state), so a zero range/std is an error.
    pub fn problems(&self, what: &str, dim: usize, invertible: bool) -> Vec<String> {
        let mut p = vec![];
        let check = |name: &str, v: &Option<Vec<f64>>, required: bool, p: &mut Vec<String>| match v {
            None if required => p.push(format!("{what}.{name} is missing (mode {:?} needs it)", self.mode)),
            None => {}
            Some(v) => {
                if v.len() != dim {
                    p.push(format!("{what}.{name} has {} values, the model's dimension is {dim}", v.len()));
                }
                if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                    p.push(format!("{what}.{name}[{i}] is not finite"));
                }
            }
        };
        let q = self.mode == NormMode::Quantile;
        check("q01", &self.q01, q, &mut p);
        check("q99", &self.q99, q, &mut p);
        check("mean", &self.mean, !q, &mut p);
        check("std", &self.std, !q, &mut p);
        if !self.eps.is_finite() || self.eps < 0.0 {
            p.push(format!("{what}.eps must be a finite number >= 0, got {}", self.eps));
        }
        if !p.is_empty() {
            return p;
        }
        if q {
            let (lo, hi) = (self.q01.as_ref().unwrap(), self.q99.as_ref().unwrap());
            for i in 0..dim {
                if hi[i] < lo[i] {
                    p.push(format!("{what}: q99[{i}] = {} is below q01[{i}] = {}", hi[i], lo[i]));
                } else if invertible && hi[i] - lo[i] + self.eps <= 0.0 {
                    p.push(format!(
                        "{what}: q99[{i}] == q01[{i}] = {} with eps {}: normalizing divides by zero (set eps, e.g. 1e-6)",
                        lo[i], self.eps
                    ));
                }
            }
        } else {
            let s = self.std.as_ref().unwrap();
            for (i, &si) in s.iter().enumerate() {
                if si < 0.0 {
                    p.push(format!("{what}: std[{i}] = {si} is negative"));
                } else if invertible && si + self.eps <= 0.0 {
                    p.push(format!("{what}: std[{i}] = 0 with eps {}: normalizing divides by zero (set eps, e.g. 1e-6)", self.eps));
                }
            }
        }
        p
    }

    /// (lo, range) for quantile, (mean, std + eps) for mean_std, checked against `len` values.
    fn arrays(&self, what: &str, len: usize) -> Result<(&[f64], Vec<f64>)> {
        let (base, spread): (&Option<Vec<f64>>, Vec<f64>) = match self.mode {
            NormMode::Quantile => match (&self.q01, &self.q99) {
                (Some(lo), Some(hi)) if lo.len() == hi.len() => (&self.q01, hi.iter().zip(lo).map(|(h, l)| h - l + self.eps).collect()),
                _ => bail!(Input, "{what}: quantile statistics need q01 and q99 of equal length"),
            },
            NormMode::MeanStd => match (&self.mean, &self.std) {
                (Some(m), Some(s)) if m.len() == s.len() => (&self.mean, s.iter().map(|s| s + self.eps).collect()),
                _ => bail!(Input, "{what}: mean_std statistics need mean and std of equal length"),
            },
        };
        let base = base.as_deref().unwrap_or(&[]);
        let dim = base.len();
        if dim == 0 || !len.is_multiple_of(dim) {
            bail!(Shape, "{what}: {len} values are not a whole number of {dim}-dimensional vectors");
        }
        Ok((base, spread))
    }

    /// Model space → robot space, for `[..., dim]` data (row-major, last axis = dim):
    /// quantile `a = (x + 1)/2·(q99 − q01 + eps) + q01`, mean_std `a = x·(std + eps) + mean`.
    pub fn unnormalize(&self, x: &[f32]) -> Result<Vec<f32>> {
        let (base, spread) = self.arrays("unnormalize", x.len())?;
        let d = base.len();
        let q = self.mode == NormMode::Quantile;
        Ok(x.iter()
            .enumerate()
            .map(|(i, &v)| {
                let v = v as f64;
                let (b, r) = (base[i % d], spread[i % d]);
                (if q { (v + 1.0) / 2.0 * r + b } else { v * r + b }) as f32
            })
            .collect())
    }

    /// Robot space → model space (the inverse of `unnormalize`):
    /// quantile `x = 2(a − q01)/(q99 − q01 + eps) − 1`, mean_std `x = (a − mean)/(std + eps)`.
    pub fn normalize(&self, a: &[f32]) -> Result<Vec<f32>> {
        let (base, spread) = self.arrays("normalize", a.len())?;
        let d = base.len();
        if let Some(i) = spread.iter().position(|&s| s == 0.0) {
            bail!(Input, "normalize: dimension {i} has zero range/std (set eps in the statistics)");
        }
        let q = self.mode == NormMode::Quantile;
        Ok(a.iter()
            .enumerate()
            .map(|(i, &v)| {
                let v = v as f64;
                let (b, r) = (base[i % d], spread[i % d]);
                (if q { 2.0 * (v - b) / r - 1.0 } else { (v - b) / r }) as f32
            })
            .collect())
    }
}

impl Normalization {
    /// All problems for action dimension `a` and state dimension `s`.
    pub fn problems(&self, a: usize, s: usize) -> Vec<String> {
        let mut p = self.action.problems("normalization.action", a, false);
        p.extend(self.state.problems("normalization.state", s, true));
        p
    }

    /// Reads openpi's `norm_stats.json` (`{"norm_stats": {"actions": {mean, std, q01, q99}, "state": {…}}}`)
    /// with the given mode; openpi adds 1e-6 to the range / std, so `eps` is 1e-6.
    pub fn from_openpi(v: &serde_json::Value, mode: NormMode, what: &str) -> Result<Self> {
        let root = v.get("norm_stats").unwrap_or(v);
        let one = |key: &str| -> Result<NormStats> {
            let o = root.get(key).ok_or_else(|| crate::error::Error::Input(format!("{what}: no \"{key}\" statistics")))?;
            let arr = |k: &str| -> Result<Option<Vec<f64>>> {
                match o.get(k) {
                    None | Some(serde_json::Value::Null) => Ok(None),
                    Some(a) => a
                        .as_array()
                        .and_then(|a| a.iter().map(|x| x.as_f64()).collect::<Option<Vec<_>>>())
                        .map(Some)
                        .ok_or_else(|| crate::error::Error::Input(format!("{what}: {key}.{k} must be an array of numbers"))),
                }
            };
            let mut s = NormStats { mode, q01: arr("q01")?, q99: arr("q99")?, mean: arr("mean")?, std: arr("std")?, eps: 1e-6 };
            // keep only the arrays of the chosen mode
            match mode {
                NormMode::Quantile => (s.mean, s.std) = (None, None),
                NormMode::MeanStd => (s.q01, s.q99) = (None, None),
            }
            Ok(s)
        };
        Ok(Normalization { action: one("actions")?, state: one("state")? })
    }
}
