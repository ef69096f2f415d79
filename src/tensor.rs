//! Host tensors: what goes into and comes out of a graph run.
//!
//! Activations are f32 (ids are i32); weights keep their storage dtype
//! (see `weights.rs`) and are only unpacked inside kernels.

use std::collections::BTreeMap;

use crate::bail;
use crate::error::Result;

/// Storage dtype of a weight, or of a graph value.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DType {
    F32,
    F16,
    BF16,
    I32,
}

impl DType {
    pub fn size(self) -> usize {
        match self {
            DType::F32 | DType::I32 => 4,
            DType::F16 | DType::BF16 => 2,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            DType::F32 => "f32",
            DType::F16 => "f16",
            DType::BF16 => "bf16",
            DType::I32 => "i32",
        }
    }
}

pub fn numel(shape: &[usize]) -> usize {
    shape.iter().product()
}

/// Host data of a graph value.
#[derive(Clone, Debug, PartialEq)]
pub enum Data {
    F32(Vec<f32>),
    I32(Vec<i32>),
}

#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    pub shape: Vec<usize>,
    pub data: Data,
}

impl Tensor {
    pub fn new(shape: &[usize], data: Vec<f32>) -> Result<Self> {
        if numel(shape) != data.len() {
            bail!(Shape, "tensor of shape {shape:?} needs {} values, got {}", numel(shape), data.len());
        }
        Ok(Tensor { shape: shape.to_vec(), data: Data::F32(data) })
    }
    pub fn new_i32(shape: &[usize], data: Vec<i32>) -> Result<Self> {
        if numel(shape) != data.len() {
            bail!(Shape, "tensor of shape {shape:?} needs {} values, got {}", numel(shape), data.len());
        }
        Ok(Tensor { shape: shape.to_vec(), data: Data::I32(data) })
    }
    pub fn zeros(shape: &[usize]) -> Self {
        Tensor { shape: shape.to_vec(), data: Data::F32(vec![0.0; numel(shape)]) }
    }
    pub fn dtype(&self) -> DType {
        match self.data {
            Data::F32(_) => DType::F32,
            Data::I32(_) => DType::I32,
        }
    }
    pub fn numel(&self) -> usize {
        numel(&self.shape)
    }
    /// The f32 values; an error for id tensors.
    pub fn f32(&self) -> Result<&[f32]> {
        match &self.data {
            Data::F32(v) => Ok(v),
            Data::I32(_) => bail!(Shape, "expected an f32 tensor, got i32 of shape {:?}", self.shape),
        }
    }
    pub fn i32(&self) -> Result<&[i32]> {
        match &self.data {
            Data::I32(v) => Ok(v),
            Data::F32(_) => bail!(Shape, "expected an i32 tensor, got f32 of shape {:?}", self.shape),
        }
    }
    pub fn into_f32(self) -> Result<Vec<f32>> {
        match self.data {
            Data::F32(v) => Ok(v),
            Data::I32(_) => bail!(Shape, "expected an f32 tensor, got i32 of shape {:?}", self.shape),
        }
    }
    pub fn reshape(mut self, shape: &[usize]) -> Result<Self> {
        if numel(shape) != self.numel() {
            bail!(Shape, "cannot reshape {:?} to {shape:?}", self.shape);
        }
        self.shape = shape.to_vec();
        Ok(self)
    }
    /// Index of the first NaN/Inf, if any.
    pub fn first_non_finite(&self) -> Option<usize> {
        match &self.data {
            Data::F32(v) => first_non_finite(v),
            Data::I32(_) => None,
        }
    }
    /// Raw little-endian bytes, as uploaded to a device.
    pub fn bytes(&self) -> &[u8] {
        match &self.data {
            Data::F32(v) => bytemuck::cast_slice(v),
            Data::I32(v) => bytemuck::cast_slice(v),
        }
    }
}

/// Named tensors: a graph run's inputs or outputs.
pub type Tensors = BTreeMap<String, Tensor>;

/// Error metrics between a result and a reference, as the conformance suite reports them.
#[derive(Clone, Copy, Debug, Default)]
pub struct ErrorStats {
    /// max |a − b| / max |b| (max-norm relative error).
    pub max_rel: f64,
    /// Σ(a − b)² / Σ b² (normalized mean squared error, ggml's test-backend-ops metric).
    pub nmse: f64,
    /// A NaN/Inf in the result or in the reference: a failure whatever the other numbers say.
    pub non_finite: bool,
}

/// Compares `got` with the reference `want` (same length). Any non-finite value on either side
/// makes `non_finite` true and `max_rel` infinite: a NaN in a golden is a broken golden, never
/// zero error (`f64::max` would silently drop it).
pub fn compare(got: &[f32], want: &[f32]) -> ErrorStats {
    assert_eq!(got.len(), want.len(), "compare: length mismatch");
    compare_iter(got.iter().zip(want).map(|(&g, &w)| (g as f64, w as f64)))
}

/// As `compare`, against a float64 reference (a golden's `*_f64` output), without rounding
/// the reference to f32 first.
pub fn compare_f64(got: &[f32], want: &[f64]) -> ErrorStats {
    assert_eq!(got.len(), want.len(), "compare_f64: length mismatch");
    compare_iter(got.iter().zip(want).map(|(&g, &w)| (g as f64, w)))
}

fn compare_iter(pairs: impl Iterator<Item = (f64, f64)>) -> ErrorStats {
    let (mut max_diff, mut max_ref, mut se, mut sr) = (0f64, 0f64, 0f64, 0f64);
    let mut non_finite = false;
    for (g, w) in pairs {
        if !g.is_finite() || !w.is_finite() {
            non_finite = true;
            continue;
        }
        let d = (g - w).abs();
        max_diff = max_diff.max(d);
        max_ref = max_ref.max(w.abs());
        se += d * d;
        sr += w * w;
    }
    let max_rel = if max_ref > 0.0 { max_diff / max_ref } else { max_diff };
    let nmse = if sr > 0.0 { se / sr } else { se };
    if non_finite {
        return ErrorStats { max_rel: f64::INFINITY, nmse: f64::INFINITY, non_finite };
    }
    ErrorStats { max_rel, nmse, non_finite }
}

/// Index of the first NaN/Inf of `v`, if any. Every graph run checks its inputs with this, so it
/// tests blocks of values without an early exit (an OR of exponent-all-ones that the compiler
/// vectorizes: 3.3x faster than `position` on 2 MiB, 0.07 against 0.23 ms) and looks for the
/// index only inside the block that has one.
pub fn first_non_finite(v: &[f32]) -> Option<usize> {
    const BLOCK: usize = 256;
    const EXP: u32 = 0x7f80_0000;
    for (b, block) in v.chunks(BLOCK).enumerate() {
        if block.iter().fold(false, |bad, x| bad | (x.to_bits() & EXP == EXP)) {
            return block.iter().position(|x| !x.is_finite()).map(|i| b * BLOCK + i);
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::{compare, first_non_finite};

    #[test]
    fn first_non_finite_finds_the_first_at_any_place() {
        let n = 3 * 256 + 17;
        let good: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37).sin() * 1e30).collect();
        assert_eq!(first_non_finite(&good), None);
        // The largest and the subnormal values are finite.
        assert_eq!(first_non_finite(&[f32::MAX, -f32::MAX, f32::MIN_POSITIVE / 2.0, 0.0, -0.0]), None);
        assert_eq!(first_non_finite(&[]), None);
        for bad in [f32::NAN, -f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            // Block starts and ends, the short last block, and a later second one.
            for at in [0, 1, 255, 256, 257, 511, 512, 2 * 256 + 100, n - 1] {
                let mut v = good.clone();
                v[at] = bad;
                assert_eq!(first_non_finite(&v), Some(at), "{bad} at {at}");
                if at + 300 < n {
                    v[at + 300] = f32::NAN;
                    assert_eq!(first_non_finite(&v), Some(at), "{bad} at {at}, another after");
                }
            }
        }
    }

    #[test]
    fn compare_fails_on_non_finite_either_side() {
        let good = [1.0f32, -2.0, 3.0];
        assert!(compare(&good, &good).max_rel == 0.0);
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let mut b = good;
            b[1] = bad;
            let s = compare(&good, &b);
            assert!(s.non_finite && s.max_rel.is_infinite(), "reference {bad}: {s:?}");
            let s = compare(&b, &good);
            assert!(s.non_finite && s.max_rel.is_infinite(), "result {bad}: {s:?}");
        }
        let s = compare(&[1.1, -2.0, 3.0], &good);
        assert!((s.max_rel - 0.1 / 3.0).abs() < 1e-6, "{s:?}");
    }
}

/// A small deterministic RNG (SplitMix64) so tests and random-init bundles need no extra crate.
#[derive(Clone, Debug)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed ^ 0x9E37_79B9_7F4A_7C15)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }
    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f32 {
        let u1 = ((self.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64;
        let u2 = (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
    }
    pub fn normal_vec(&mut self, n: usize, std: f32) -> Vec<f32> {
        (0..n).map(|_| self.normal() * std).collect()
    }
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
}
