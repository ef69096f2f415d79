//! Camera frames → VAE input, as diffusers' LTX-Video pipelines prepare a conditioning image:
//! `VideoProcessor(vae_scale_factor=32).preprocess(image, height, width)` (diffusers 0.43.0,
//! `VaeImageProcessor`), for an 8-bit RGB PIL image:
//!
//! 1. `get_default_height_width` rounds height and width down to multiples of 32; the bundle's
//!    `vae_frame` sides already are (`bundle::bounds::vae_frame_problems`), so it is the identity.
//! 2. `resize(image, height, width, resize_mode)` with Pillow and `config.resample`
//!    (`"lanczos"` unless the processor is built otherwise): `default` stretches to exactly
//!    height × width, `crop` and `fill` keep the aspect ratio (`ResizeMode`; `fill` resamples its
//!    margin bands bicubic, Pillow's default, as diffusers passes no filter there). Pillow-exact here
//!    (`crate::pil_resize`), so the uint8 frame equals PIL's byte for byte.
//! 3. `pil_to_numpy`: `np.array(image).astype(float32) / 255`; `normalize`: `2·x − 1` (float32).
//!
//! The bundle sets the resolution and the rule (`sgwam.json` `vae_frame`, docs/bundle.md §2).

use crate::bail;
use crate::bundle::{ResizeMode, VaeFrame};
use crate::error::{Error, Result};
use crate::model::ltx_vae::LtxVae;
use crate::pil_resize::{resize, resize_box, Filter};
use crate::rgb_image::RgbImage;

/// The bundle's `vae_frame` against the VAE's own spatial compression (`Bundle::load` checked
/// LTX-Video's 32; a VAE config that compresses more is caught here, at load).
pub fn check_fits(f: &VaeFrame, vae: &LtxVae) -> Result<()> {
    vae.latent_dims([1, f.height, f.width])
        .map(|_| ())
        .map_err(|e| Error::Weights(format!("sgwam.json vae_frame {}×{} does not fit the VAE: {e}", f.height, f.width)))
}

/// The uint8 frame the VAE sees: `img` resized to `f.height × f.width` by `f`'s rule.
pub fn resize_frame(img: &RgbImage, f: &VaeFrame) -> Result<RgbImage> {
    if img.h == 0 || img.w == 0 || img.data.len() != img.h * img.w * 3 {
        bail!(Input, "camera frame of {}×{} with {} bytes (needs h·w·3)", img.h, img.w, img.data.len());
    }
    let (h, w) = (f.height, f.width);
    if h == 0 || w == 0 {
        bail!(Input, "vae_frame {h}×{w} is empty");
    }
    match f.resize_mode {
        ResizeMode::Default => resize(img, h, w, f.resample),
        ResizeMode::Crop => {
            let (ratio, src_ratio) = (w as f64 / h as f64, img.w as f64 / img.h as f64);
            let sw = if ratio > src_ratio { w } else { img.w * h / img.h };
            let sh = if ratio <= src_ratio { h } else { img.h * w / img.w };
            // One side is the target's, the other at least as long: bounded like a decoded image.
            let max = crate::limits::IMAGE_PIXELS.get_usize()?;
            if sw.saturating_mul(sh) > max {
                let what = format!("resize_mode crop of a {}×{} frame to {h}×{w} (through {sh}×{sw})", img.h, img.w);
                return Err(crate::limits::IMAGE_PIXELS.exceeded(&what, sw * sh, max));
            }
            let resized = resize(img, sh, sw, f.resample)?;
            Ok(paste(&blank(h, w), &resized, (w / 2) as i64 - (sw / 2) as i64, (h / 2) as i64 - (sh / 2) as i64))
        }
        ResizeMode::Fill => {
            let (ratio, src_ratio) = (w as f64 / h as f64, img.w as f64 / img.h as f64);
            let sw = if ratio < src_ratio { w } else { img.w * h / img.h };
            let sh = if ratio >= src_ratio { h } else { img.h * w / img.w };
            if sw == 0 || sh == 0 {
                bail!(Input, "resize_mode fill of a {}×{} frame to {h}×{w} leaves a {sh}×{sw} picture", img.h, img.w);
            }
            let resized = resize(img, sh, sw, f.resample)?;
            // Python's `//` on non-negative ints; the offsets as diffusers computes them.
            let half = |a: usize, b: usize| (a / 2) as i64 - (b / 2) as i64;
            let mut out = paste(&blank(h, w), &resized, half(w, sw), half(h, sh));
            let (rw, rh) = (resized.w as f32, resized.h as f32);
            // diffusers resizes the margin bands without a `resample` argument: Pillow's default
            // for RGB, bicubic, whatever `f.resample` is.
            let bf = Filter::Bicubic;
            if ratio < src_ratio {
                let fh = half(h, sh);
                if fh > 0 {
                    let band = |y: f32| resize_box(&resized, fh as usize, w, [0.0, y, w as f32, y], bf);
                    out = paste(&out, &band(0.0)?, 0, 0);
                    out = paste(&out, &band(rh)?, 0, fh + sh as i64);
                }
            } else if ratio > src_ratio {
                let fw = half(w, sw);
                if fw > 0 {
                    let band = |x: f32| resize_box(&resized, h, fw as usize, [x, 0.0, x, h as f32], bf);
                    out = paste(&out, &band(0.0)?, 0, 0);
                    out = paste(&out, &band(rw)?, fw + sw as i64, 0);
                }
            }
            Ok(out)
        }
    }
}

/// `Image.new("RGB", (w, h))`: black.
fn blank(h: usize, w: usize) -> RgbImage {
    RgbImage { h, w, data: vec![0; h * w * 3] }
}

/// `canvas.paste(top, box=(x, y))`: `top` over `canvas` with its corner at (x, y), clipped.
fn paste(canvas: &RgbImage, top: &RgbImage, x: i64, y: i64) -> RgbImage {
    let mut out = canvas.clone();
    for ty in 0..top.h {
        let cy = y + ty as i64;
        if cy < 0 || cy >= canvas.h as i64 {
            continue;
        }
        let (c0, c1) = (x.max(0), (x + top.w as i64).min(canvas.w as i64));
        if c0 >= c1 {
            continue;
        }
        let (t0, n) = ((c0 - x) as usize, (c1 - c0) as usize);
        let dst = (cy as usize * canvas.w + c0 as usize) * 3;
        let src = (ty * top.w + t0) * 3;
        out.data[dst..dst + n * 3].copy_from_slice(&top.data[src..src + n * 3]);
    }
    out
}

/// A uint8 frame as a [3, h, w] plane in [−1, 1]: `2·(u/255) − 1` in f32, diffusers' op order.
pub fn unit_range_chw(img: &RgbImage) -> Vec<f32> {
    let hw = img.h * img.w;
    let mut out = vec![0f32; 3 * hw];
    for (i, px) in img.data.chunks_exact(3).enumerate() {
        for ch in 0..3 {
            out[ch * hw + i] = 2.0 * (px[ch] as f32 / 255.0) - 1.0;
        }
    }
    out
}

/// The VAE input of one camera frame: `resize_frame` then `unit_range_chw`, [3, height, width].
pub fn vae_input(img: &RgbImage, f: &VaeFrame) -> Result<Vec<f32>> {
    Ok(unit_range_chw(&resize_frame(img, f)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(height: usize, width: usize, resize_mode: ResizeMode) -> VaeFrame {
        VaeFrame { height, width, resample: Filter::Lanczos, resize_mode }
    }

    #[test]
    fn unit_range_is_diffusers_float32_mapping() {
        let img = RgbImage::new(1, 2, vec![0, 1, 127, 128, 254, 255]).unwrap();
        let v = unit_range_chw(&img);
        // planes: R = (0, 128), G = (1, 254), B = (127, 255)
        assert_eq!(v[0], -1.0);
        assert_eq!(v[5], 1.0);
        assert_eq!(v[1], 2.0 * (128f32 / 255.0) - 1.0);
        assert!(v.iter().all(|x| (-1.0..=1.0).contains(x)));
    }

    #[test]
    fn modes_give_the_asked_size_and_keep_or_not_the_aspect() {
        // A 40×80 frame: left half red, right half blue.
        let mut d = vec![];
        for _ in 0..40 {
            for x in 0..80 {
                d.extend_from_slice(if x < 40 { &[255, 0, 0] } else { &[0, 0, 255] });
            }
        }
        let img = RgbImage::new(40, 80, d).unwrap();
        for mode in [ResizeMode::Default, ResizeMode::Crop, ResizeMode::Fill] {
            let r = resize_frame(&img, &frame(64, 64, mode)).unwrap();
            assert_eq!((r.h, r.w, r.data.len()), (64, 64, 64 * 64 * 3), "{mode:?}");
        }
        // fill: the picture is 32 rows high, centred; the margins are resampled edge rows (red / blue, not black).
        let r = resize_frame(&img, &frame(64, 64, ResizeMode::Fill)).unwrap();
        let px = |y: usize, x: usize| &r.data[(y * 64 + x) * 3..(y * 64 + x) * 3 + 3];
        assert_eq!((px(0, 2), px(63, 61)), (&[255u8, 0, 0][..], &[0u8, 0, 255][..]));
        // crop: a 64-row cover, cut to the middle half of the width: red left, blue right.
        let r = resize_frame(&img, &frame(64, 64, ResizeMode::Crop)).unwrap();
        assert_eq!(&r.data[..3], &[255, 0, 0]);
        assert_eq!(&r.data[r.data.len() - 3..], &[0, 0, 255]);
    }

    #[test]
    fn bad_frames_are_errors() {
        let bad = RgbImage { h: 2, w: 2, data: vec![0; 5] };
        assert!(vae_input(&bad, &VaeFrame::default()).unwrap_err().to_string().contains("5 bytes"));
        let empty = RgbImage { h: 0, w: 3, data: vec![] };
        assert!(vae_input(&empty, &VaeFrame::default()).is_err());
        let img = RgbImage::new(2, 2, vec![9; 12]).unwrap();
        assert!(vae_input(&img, &frame(0, 32, ResizeMode::Default)).is_err());
        // fill of a 1×1000 strip into a square: a zero-row picture, refused (Pillow refuses it too).
        let strip = RgbImage::new(1, 1000, vec![7; 3000]).unwrap();
        assert!(resize_frame(&strip, &frame(32, 32, ResizeMode::Fill)).is_err());
        // crop of a 1000×1 strip into 4096²: a 4096000×4096 cover, over the pixel limit.
        let tall = RgbImage::new(1000, 1, vec![7; 3000]).unwrap();
        let e = resize_frame(&tall, &frame(4096, 4096, ResizeMode::Crop)).unwrap_err().to_string();
        assert!(e.contains("SGWAM_MAX_IMAGE_PIXELS"), "{e}");
    }
}
