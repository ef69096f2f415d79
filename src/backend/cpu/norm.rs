//! Reference norms and softmax, reductions in f64.

use crate::graph::NormKind;

pub fn softmax(x: &[f32], d: usize) -> Vec<f32> {
    let mut y = vec![0f32; x.len()];
    for (xr, yr) in x.chunks(d).zip(y.chunks_mut(d)) {
        let mx = xr.iter().cloned().fold(f32::NEG_INFINITY, f32::max) as f64;
        let sum: f64 = xr.iter().map(|&v| (v as f64 - mx).exp()).sum();
        for (o, &v) in yr.iter_mut().zip(xr) {
            *o = ((v as f64 - mx).exp() / sum) as f32;
        }
    }
    y
}

/// Rows of `group` values; w holds one or more rows of `group`, row r scaled by w's row r mod
/// their count (q's and k's norm weights stacked).
pub fn rms_norm(x: &[f32], w: Option<&[f32]>, group: usize, eps: f32, plus_one: bool) -> Vec<f32> {
    let mut y = vec![0f32; x.len()];
    let w_rows = w.map_or(1, |w| w.len() / group);
    for (r_i, (xr, yr)) in x.chunks(group).zip(y.chunks_mut(group)).enumerate() {
        let ms: f64 = xr.iter().map(|&v| v as f64 * v as f64).sum::<f64>() / group as f64;
        let r = 1.0 / (ms + eps as f64).sqrt();
        let w = w.map(|w| &w[(r_i % w_rows) * group..][..group]);
        for i in 0..group {
            let s = match w {
                Some(w) if plus_one => 1.0 + w[i] as f64,
                Some(w) => w[i] as f64,
                None => 1.0,
            };
            yr[i] = (xr[i] as f64 * r * s) as f32;
        }
    }
    y
}

pub fn layer_norm(x: &[f32], wb: Option<(&[f32], &[f32])>, d: usize, eps: f32) -> Vec<f32> {
    let mut y = vec![0f32; x.len()];
    for (xr, yr) in x.chunks(d).zip(y.chunks_mut(d)) {
        let mean: f64 = xr.iter().map(|&v| v as f64).sum::<f64>() / d as f64;
        let var: f64 = xr.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / d as f64;
        let r = 1.0 / (var + eps as f64).sqrt();
        for i in 0..d {
            let mut o = (xr[i] as f64 - mean) * r;
            if let Some((w, b)) = wb {
                o = o * w[i] as f64 + b[i] as f64;
            }
            yr[i] = o as f32;
        }
    }
    y
}

/// Row r of batch b of the [B|1, R|1, D] operand `m` (broadcast over b and r).
pub fn row_of<'a>(m: &'a [f32], mshape: &[usize], b: usize, r: usize) -> &'a [f32] {
    let (mb, mr, d) = (mshape[0], mshape[1], mshape[2]);
    let bi = if mb == 1 { 0 } else { b };
    let ri = if mr == 1 { 0 } else { r };
    &m[(bi * mr + ri) * d..][..d]
}

/// norm(x)(1 + scale) + shift over rows of x [B, R, D].
// The CPU twin takes the operands and shapes as the kernel binds them, one argument each.
#[allow(clippy::too_many_arguments)]
pub fn modulate(
    x: &[f32],
    xshape: &[usize],
    scale: &[f32],
    sshape: &[usize],
    shift: &[f32],
    hshape: &[usize],
    norm: NormKind,
    eps: f32,
) -> Vec<f32> {
    let (bn, rn, d) = (xshape[0], xshape[1], xshape[2]);
    let normed = match norm {
        NormKind::Rms => rms_norm(x, None, d, eps, false),
        NormKind::Layer => layer_norm(x, None, d, eps),
    };
    let mut y = vec![0f32; x.len()];
    for b in 0..bn {
        for r in 0..rn {
            let (sc, sh) = (row_of(scale, sshape, b, r), row_of(shift, hshape, b, r));
            let o = (b * rn + r) * d;
            for i in 0..d {
                y[o + i] = (normed[o + i] as f64 * (1.0 + sc[i] as f64) + sh[i] as f64) as f32;
            }
        }
    }
    y
}
