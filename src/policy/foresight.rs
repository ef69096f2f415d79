//! The planner's foresight made visible: F_tg / F_spa `[V, K, P, d]` (P = g_h × g_w grid cells per
//! keyframe) projected onto their first three principal components and shown as RGB, one image
//! per (view, keyframe). One PCA is fitted over all V·K·P cells of a tensor so colours are
//! comparable across views and keyframes.

use crate::bail;
use crate::error::Result;
use crate::rgb_image::RgbImage;
use crate::tensor::Tensor;

/// The heads' feature maps of one control step.
#[derive(Clone, Debug)]
pub struct Foresight {
    /// F_tg `[V, K, P, d_tg]` (text-grounded).
    pub f_tg: Tensor,
    /// F_spa `[V, K, P, d_spa]` (spatial-aware).
    pub f_spa: Tensor,
    /// The (g_h, g_w) grid of the P cells.
    pub grid: [usize; 2],
}

/// `[V, K, P, d]` → one RGB image per (view, keyframe), row-major over (v, k); each grid cell
/// becomes a `cell` × `cell` block of pixels.
pub fn pca_rgb(t: &Tensor, grid: [usize; 2], cell: usize) -> Result<Vec<RgbImage>> {
    let s = &t.shape;
    if s.len() != 4 || s[2] != grid[0] * grid[1] || cell == 0 {
        bail!(Shape, "foresight: feature map {s:?} does not have {} = {}×{} cells per keyframe", grid[0] * grid[1], grid[0], grid[1]);
    }
    let (rows, d) = (s[0] * s[1] * s[2], s[3]);
    let x = t.f32()?;
    // Centre (f64).
    let mut mean = vec![0f64; d];
    for r in 0..rows {
        for j in 0..d {
            mean[j] += x[r * d + j] as f64;
        }
    }
    mean.iter_mut().for_each(|m| *m /= rows as f64);
    let xc: Vec<f64> = (0..rows * d).map(|i| x[i] as f64 - mean[i % d]).collect();
    let comps = principal_components(&xc, rows, d, 3);
    // Project and scale each component to [0, 255] over all cells.
    let mut proj = vec![[0f64; 3]; rows];
    for (r, p) in proj.iter_mut().enumerate() {
        for (c, comp) in comps.iter().enumerate() {
            p[c] = (0..d).map(|j| xc[r * d + j] * comp[j]).sum();
        }
    }
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in &proj {
        for c in 0..3 {
            lo[c] = lo[c].min(p[c]);
            hi[c] = hi[c].max(p[c]);
        }
    }
    let (gh, gw) = (grid[0], grid[1]);
    let (h, w) = (gh * cell, gw * cell);
    let mut out = vec![];
    for img in 0..s[0] * s[1] {
        let mut data = vec![0u8; h * w * 3];
        for y in 0..h {
            for xx in 0..w {
                let p = proj[img * s[2] + (y / cell) * gw + xx / cell];
                for c in 0..3 {
                    let span = hi[c] - lo[c];
                    let u = if span > 0.0 { (p[c] - lo[c]) / span } else { 0.5 };
                    data[(y * w + xx) * 3 + c] = (u * 255.0).round() as u8;
                }
            }
        }
        out.push(RgbImage::new(h, w, data)?);
    }
    Ok(out)
}

/// The top `k` unit eigenvectors of `XᵀX` (X: rows × d, centred) by power iteration with
/// deflation; sign fixed so each vector's largest-magnitude entry is positive. Fewer real
/// directions than `k` (e.g. rank-1 data) give zero vectors, shown as mid-grey.
fn principal_components(x: &[f64], rows: usize, d: usize, k: usize) -> Vec<Vec<f64>> {
    let mut cov = vec![0f64; d * d];
    for r in 0..rows {
        let xr = &x[r * d..(r + 1) * d];
        for i in 0..d {
            for j in 0..d {
                cov[i * d + j] += xr[i] * xr[j];
            }
        }
    }
    let scale = cov.iter().fold(0f64, |m, v| m.max(v.abs()));
    let mut comps: Vec<Vec<f64>> = vec![];
    for c in 0..k {
        // A deterministic start that is not orthogonal to typical data.
        let mut v: Vec<f64> = (0..d).map(|j| 1.0 + ((j * 7 + c * 13) % 11) as f64 * 0.1).collect();
        let mut lambda = 0.0;
        for _ in 0..200 {
            let mut nv = vec![0f64; d];
            for i in 0..d {
                nv[i] = (0..d).map(|j| cov[i * d + j] * v[j]).sum();
            }
            for p in &comps {
                let dot: f64 = nv.iter().zip(p).map(|(a, b)| a * b).sum();
                nv.iter_mut().zip(p).for_each(|(a, b)| *a -= dot * b);
            }
            let norm = nv.iter().map(|a| a * a).sum::<f64>().sqrt();
            if norm <= 1e-12 * scale.max(1e-300) {
                lambda = 0.0;
                break;
            }
            nv.iter_mut().for_each(|a| *a /= norm);
            v = nv;
            lambda = norm;
        }
        if lambda == 0.0 {
            comps.push(vec![0.0; d]);
            continue;
        }
        let big = v.iter().cloned().fold(0f64, |m, a| if a.abs() > m.abs() { a } else { m });
        if big < 0.0 {
            v.iter_mut().for_each(|a| *a = -*a);
        }
        comps.push(v);
    }
    comps
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pca_separates_two_clusters() {
        // Two clusters along one axis: the first component must split them into dark/bright red.
        let (d, p) = (5, 4);
        let mut data = vec![];
        for cell in 0..p {
            let side = if cell < 2 { -1.0 } else { 1.0 };
            for j in 0..d {
                data.push(side * (j as f32 + 1.0) + 0.01 * (cell * d + j) as f32);
            }
        }
        let t = Tensor::new(&[1, 1, p, d], data).unwrap();
        let imgs = pca_rgb(&t, [2, 2], 1).unwrap();
        let r: Vec<u8> = imgs[0].data.chunks(3).map(|px| px[0]).collect();
        assert!((r[0] as i32 - r[2] as i32).abs() > 200, "{r:?}");
        assert!((r[0] as i32 - r[1] as i32).abs() < 20 && (r[2] as i32 - r[3] as i32).abs() < 20, "{r:?}");
        assert!(pca_rgb(&t, [3, 2], 1).is_err());
    }
}
