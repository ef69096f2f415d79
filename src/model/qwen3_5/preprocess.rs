//! Image preprocessing of the Qwen3.5 vision tower (upstream `Qwen2VLImageProcessor`,
//! docs/golden/qwen3_5.md §2.1): `smart_resize` → bicubic resize → rescale and
//! normalize → patchify with temporal duplication, merge-block-major rows.
//!
//! Resize: `pil_resize::resize(…, Filter::Bicubic)` reproduces Pillow's
//! `Image.resize(size, BICUBIC)` on 8-bit RGB bit for bit (Pillow 13.0.0's `Resample.c`:
//! Keys cubic a = −0.5 with the support scaled by the downscale factor — i.e. antialiased —,
//! 22-bit fixed-point coefficients, two separable passes with a uint8 intermediate; see
//! `crate::pil_resize`). That is what transformers' PIL backend calls. Other resizers differ when a resize happens:
//! Pillow ≤ 12 always ran the horizontal pass first (±1 in some pixels), and the
//! torchvision backend (`tvF.resize(BICUBIC, antialias=True)`) computes in float without
//! the uint8 intermediate (about ±1 in uint8). With no resize (sides already multiples of
//! patch·merge, as in every Qwen golden) all of them agree.

use std::path::Path;

use super::prompt::ImageGrid;
use crate::bail;
use crate::error::{Error, Result};
use crate::model::config::read_json;
use crate::pil_resize::{resize, Filter};
use crate::rgb_image::RgbImage;

/// The checkpoint's `preprocessor_config.json` settings that matter.
#[derive(Clone, Debug, PartialEq)]
pub struct PreprocessConfig {
    pub patch_size: usize,
    pub merge_size: usize,
    pub temporal_patch_size: usize,
    /// `size.shortest_edge` (or legacy `min_pixels`): minimum pixel count.
    pub min_pixels: usize,
    /// `size.longest_edge` (or legacy `max_pixels`): maximum pixel count.
    pub max_pixels: usize,
    pub image_mean: [f32; 3],
    pub image_std: [f32; 3],
    pub rescale_factor: f64,
    pub do_resize: bool,
    pub do_rescale: bool,
    pub do_normalize: bool,
}

impl PreprocessConfig {
    /// Reads `preprocessor_config.json` (a file, or a checkpoint directory holding it).
    pub fn from_file(path: &Path) -> Result<Self> {
        let p = if path.is_dir() { path.join("preprocessor_config.json") } else { path.to_path_buf() };
        let v = read_json(&p)?;
        Self::from_json(&v, &p.display().to_string())
    }

    /// Every value comes from the file (the processor class defaults — CLIP mean/std,
    /// patch 14 — are not Qwen3.5's, so a missing key is an error, not a default),
    /// except rescale_factor (1/255) and the do_* flags (true).
    pub fn from_json(v: &serde_json::Value, what: &str) -> Result<Self> {
        let uint = |k: &str| -> Result<usize> {
            v.get(k)
                .and_then(|x| x.as_u64())
                .map(|x| x as usize)
                .ok_or_else(|| Error::Weights(format!("{what}: missing or non-integer field {k:?}")))
        };
        let triple = |k: &str| -> Result<[f32; 3]> {
            let a = v.get(k).and_then(|x| x.as_array()).ok_or_else(|| Error::Weights(format!("{what}: missing field {k:?}")))?;
            if a.len() != 3 || a.iter().any(|x| x.as_f64().is_none()) {
                bail!(Weights, "{what}: {k:?} must be 3 numbers, got {a:?}");
            }
            Ok([a[0].as_f64().unwrap() as f32, a[1].as_f64().unwrap() as f32, a[2].as_f64().unwrap() as f32])
        };
        let flag = |k: &str| v.get(k).and_then(|x| x.as_bool()).unwrap_or(true);
        let size = v.get("size");
        let pick = |size_key: &str, legacy: &str| -> Result<usize> {
            if let Some(x) = size.and_then(|s| s.get(size_key)).and_then(|x| x.as_u64()) {
                return Ok(x as usize);
            }
            if let Some(x) = v.get(legacy).and_then(|x| x.as_u64()) {
                return Ok(x as usize);
            }
            bail!(Weights, "{what}: missing size.{size_key} (or {legacy})")
        };
        let cfg = PreprocessConfig {
            patch_size: uint("patch_size")?,
            merge_size: uint("merge_size")?,
            temporal_patch_size: uint("temporal_patch_size")?,
            min_pixels: pick("shortest_edge", "min_pixels")?,
            max_pixels: pick("longest_edge", "max_pixels")?,
            image_mean: triple("image_mean")?,
            image_std: triple("image_std")?,
            rescale_factor: v.get("rescale_factor").and_then(|x| x.as_f64()).unwrap_or(1.0 / 255.0),
            do_resize: flag("do_resize"),
            do_rescale: flag("do_rescale"),
            do_normalize: flag("do_normalize"),
        };
        cfg.validate().map_err(|e| Error::Weights(format!("{what}: {e}")))?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<()> {
        if self.patch_size == 0 || self.merge_size == 0 || self.temporal_patch_size == 0 {
            bail!(Weights, "patch_size, merge_size and temporal_patch_size must be positive");
        }
        if self.min_pixels > self.max_pixels {
            bail!(Weights, "min pixels {} exceed max pixels {}", self.min_pixels, self.max_pixels);
        }
        if self.image_std.iter().any(|&s| s == 0.0 || !s.is_finite()) || self.image_mean.iter().any(|m| !m.is_finite()) {
            bail!(Weights, "image_mean {:?} / image_std {:?} must be finite with std ≠ 0", self.image_mean, self.image_std);
        }
        Ok(())
    }

    /// patch·merge: both resized sides are multiples of it.
    pub fn factor(&self) -> usize {
        self.patch_size * self.merge_size
    }

    /// Columns of `pixel_values`: 3·tp·p·p.
    pub fn patch_dim(&self) -> usize {
        3 * self.temporal_patch_size * self.patch_size * self.patch_size
    }
}

/// Upstream `smart_resize(h, w, factor, min_pixels, max_pixels)`: the target (h', w').
/// Sides are rounded to the nearest multiple of `factor` with round-half-to-even (Python's
/// `round`), then both are rescaled when the area leaves [min_pixels, max_pixels].
pub fn smart_resize(h: usize, w: usize, factor: usize, min_pixels: usize, max_pixels: usize) -> Result<(usize, usize)> {
    if h == 0 || w == 0 || factor == 0 {
        bail!(Input, "smart_resize: image {h}×{w} (factor {factor}) is empty");
    }
    let (hf, wf, f) = (h as f64, w as f64, factor as f64);
    if hf.max(wf) / hf.min(wf) > 200.0 {
        bail!(Input, "image {h}×{w}: absolute aspect ratio must be at most 200, got {}", hf.max(wf) / hf.min(wf));
    }
    let mut hb = (hf / f).round_ties_even() * f;
    let mut wb = (wf / f).round_ties_even() * f;
    if hb * wb > max_pixels as f64 {
        let beta = ((hf * wf) / max_pixels as f64).sqrt();
        hb = f.max((hf / beta / f).floor() * f);
        wb = f.max((wf / beta / f).floor() * f);
    } else if hb * wb < min_pixels as f64 {
        let beta = (min_pixels as f64 / (hf * wf)).sqrt();
        hb = (hf * beta / f).ceil() * f;
        wb = (wf * beta / f).ceil() * f;
    }
    if hb < f || wb < f {
        bail!(Input, "image {h}×{w} resizes to {hb}×{wb}, below one {factor}-pixel merge block");
    }
    Ok((hb as usize, wb as usize))
}

// ---- normalize + patchify ------------------------------------------------------------------

/// `pixel_values` of one or more images, rows concatenated in image order.
#[derive(Clone, Debug, PartialEq)]
pub struct PixelValues {
    /// [rows, cols] row-major.
    pub data: Vec<f32>,
    pub rows: usize,
    /// 3·tp·p·p.
    pub cols: usize,
    /// (1, gh, gw) per image.
    pub grids: Vec<ImageGrid>,
}

/// Normalized CHW floats of an image already at a multiple of patch·merge.
fn normalize_chw(img: &RgbImage, cfg: &PreprocessConfig) -> Vec<f32> {
    let (h, w) = (img.h, img.w);
    let mut out = vec![0f32; 3 * h * w];
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let u = img.data[(y * w + x) * 3 + c];
                // numpy: uint8 → float64 · factor → float32, then (x − mean) / std in float32.
                let mut v = if cfg.do_rescale { (u as f64 * cfg.rescale_factor) as f32 } else { u as f32 };
                if cfg.do_normalize {
                    v = (v - cfg.image_mean[c]) / cfg.image_std[c];
                }
                out[(c * h + y) * w + x] = v;
            }
        }
    }
    out
}

/// Preprocesses one image: smart_resize (when `do_resize`), Pillow bicubic, rescale,
/// normalize, patchify. Returns rows `[gh·gw, 3·tp·p·p]` and the grid.
pub fn preprocess_image(img: &RgbImage, cfg: &PreprocessConfig) -> Result<PixelValues> {
    let f = cfg.factor();
    let (th, tw) = if cfg.do_resize { smart_resize(img.h, img.w, f, cfg.min_pixels, cfg.max_pixels)? } else { (img.h, img.w) };
    if th % f != 0 || tw % f != 0 {
        bail!(Input, "image {}×{}: sides must be multiples of patch·merge = {f} when do_resize is false", img.h, img.w);
    }
    let resized = resize(img, th, tw, Filter::Bicubic)?;
    let chw = normalize_chw(&resized, cfg);
    let (p, m, tp) = (cfg.patch_size, cfg.merge_size, cfg.temporal_patch_size);
    let (gh, gw) = (th / p, tw / p);
    let cols = cfg.patch_dim();
    let mut data = vec![0f32; gh * gw * cols];
    // Row order: (block row, block col, r in block, c in block) = merge-block-major;
    // column order: (channel, t, y, x) with every t a copy (a still image in time).
    let mut row = 0;
    for br in 0..gh / m {
        for bc in 0..gw / m {
            for ir in 0..m {
                for ic in 0..m {
                    let (r, c) = (br * m + ir, bc * m + ic);
                    let dst = &mut data[row * cols..(row + 1) * cols];
                    for ch in 0..3 {
                        for t in 0..tp {
                            for y in 0..p {
                                let src = (ch * th + r * p + y) * tw + c * p;
                                let o = ((ch * tp + t) * p + y) * p;
                                dst[o..o + p].copy_from_slice(&chw[src..src + p]);
                            }
                        }
                    }
                    row += 1;
                }
            }
        }
    }
    Ok(PixelValues { data, rows: gh * gw, cols, grids: vec![ImageGrid { t: 1, h: gh, w: gw }] })
}

/// Preprocesses several images into one `pixel_values` (rows concatenated) with their grids.
pub fn preprocess_images(images: &[RgbImage], cfg: &PreprocessConfig) -> Result<PixelValues> {
    if images.is_empty() {
        bail!(Input, "no images to preprocess");
    }
    let mut all = PixelValues { data: vec![], rows: 0, cols: cfg.patch_dim(), grids: vec![] };
    for (j, img) in images.iter().enumerate() {
        let pv = preprocess_image(img, cfg).map_err(|e| Error::Input(format!("image {j}: {e}")))?;
        all.data.extend(pv.data);
        all.rows += pv.rows;
        all.grids.extend(pv.grids);
    }
    Ok(all)
}

/// Row of patch (r, c) in merge-block-major order for a grid of width `gw` (merge `m`).
pub fn patch_row(r: usize, c: usize, gw: usize, m: usize) -> usize {
    ((r / m) * (gw / m) + c / m) * m * m + (r % m) * m + c % m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smart_resize_rounds_half_to_even_and_clamps() {
        // docs/golden/qwen3_5.md §2.1 examples.
        assert_eq!(smart_resize(48, 80, 32, 1024, 16777216).unwrap(), (64, 64));
        assert_eq!(smart_resize(720, 1280, 32, 1024, 16777216).unwrap(), (704, 1280));
        // 16/32 = 0.5 rounds to 0 → below min pixels → scaled up.
        assert_eq!(smart_resize(16, 16, 32, 1024, 16777216).unwrap(), (32, 32));
        // Above max pixels: floor after scaling.
        assert_eq!(smart_resize(1000, 1000, 32, 1024, 256 * 256).unwrap(), (256, 256));
        assert!(smart_resize(1, 300, 32, 1024, 16777216).is_err());
        assert!(smart_resize(0, 3, 32, 1024, 16777216).is_err());
    }

    #[test]
    fn patch_row_is_block_major() {
        // gw = 4, m = 2: first block holds (0,0),(0,1),(1,0),(1,1).
        assert_eq!(patch_row(0, 0, 4, 2), 0);
        assert_eq!(patch_row(0, 1, 4, 2), 1);
        assert_eq!(patch_row(1, 0, 4, 2), 2);
        assert_eq!(patch_row(0, 2, 4, 2), 4);
        assert_eq!(patch_row(2, 0, 4, 2), 8);
    }
}
