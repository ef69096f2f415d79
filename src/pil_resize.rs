//! Pillow-exact resampling of 8-bit RGB images: `Image.resize((w, h), filter)` of Pillow
//! 13.0.0 (`src/libImaging/Resample.c`, the version pinned in
//! weights_tool/python/requirements.txt) bit for bit, for the convolution filters upstream
//! preprocessors use: bilinear (support 1), bicubic (Keys a = −0.5, support 2) and Lanczos
//! (sinc·sinc(x/3), support 3).
//!
//! Pillow's scheme: the filter's support is scaled by the downscale factor (antialiasing when
//! shrinking), each output pixel's weights are normalized to sum 1 in f64 and rounded to
//! 22-bit fixed point (`precompute_coeffs`, `normalize_coeffs_8bpc`), and the two separable
//! passes run in integer arithmetic with a uint8 intermediate. Pass order as Pillow 13's
//! `ImagingResampleInner` (Pillow ≤ 12 always ran horizontal first; the orders differ by ±1
//! in a few pixels).
//!
//! Users: the Qwen3.5 image processor (bicubic, `model/qwen3_5/preprocess.rs`) and the VAE
//! camera frames (Lanczos by default, diffusers' `VaeImageProcessor`, `policy/camera.rs`).

use crate::bail;
use crate::error::Result;
use crate::rgb_image::RgbImage;

/// A Pillow resampling filter (`PIL.Image.Resampling`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Filter {
    /// `BILINEAR` (triangle, support 1).
    Bilinear,
    /// `BICUBIC` (Keys cubic, a = −0.5, support 2).
    Bicubic,
    /// `LANCZOS` (3-lobe windowed sinc, support 3).
    Lanczos,
}

impl Filter {
    pub const ALL: [Filter; 3] = [Filter::Bilinear, Filter::Bicubic, Filter::Lanczos];

    /// The lowercase name diffusers' `PIL_INTERPOLATION` uses.
    pub fn name(self) -> &'static str {
        match self {
            Filter::Bilinear => "bilinear",
            Filter::Bicubic => "bicubic",
            Filter::Lanczos => "lanczos",
        }
    }

    pub fn parse(s: &str) -> Option<Filter> {
        Filter::ALL.into_iter().find(|f| f.name() == s)
    }

    /// Half-width of the kernel at scale 1.
    pub fn support(self) -> f64 {
        match self {
            Filter::Bilinear => 1.0,
            Filter::Bicubic => 2.0,
            Filter::Lanczos => 3.0,
        }
    }

    /// The kernel, written as Resample.c writes it (same operations, same order).
    fn eval(self, x: f64) -> f64 {
        match self {
            Filter::Bilinear => {
                let x = x.abs();
                if x < 1.0 {
                    1.0 - x
                } else {
                    0.0
                }
            }
            Filter::Bicubic => {
                const A: f64 = -0.5;
                let x = x.abs();
                if x < 1.0 {
                    ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
                } else if x < 2.0 {
                    (((x - 5.0) * x + 8.0) * x - 4.0) * A
                } else {
                    0.0
                }
            }
            // Pillow's half-open window [−3, 3).
            Filter::Lanczos if (-3.0..3.0).contains(&x) => sinc(x) * sinc(x / 3.0),
            Filter::Lanczos => 0.0,
        }
    }
}

impl std::fmt::Display for Filter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

fn sinc(x: f64) -> f64 {
    if x == 0.0 {
        return 1.0;
    }
    let x = x * std::f64::consts::PI;
    x.sin() / x
}

/// Fixed-point fraction bits of the 8-bit passes (32 − 8 − 2: room for negative lobes and
/// sums above 1).
const PRECISION_BITS: u32 = 32 - 8 - 2;

/// Per output pixel: the first input index and the tap count; then `ksize` weights each.
struct Coeffs {
    ksize: usize,
    bounds: Vec<(usize, usize)>,
    k: Vec<i32>,
}

impl Coeffs {
    /// Pillow's `precompute_coeffs` + `normalize_coeffs_8bpc`: `out_size` pixels from the
    /// source span [in0, in1) of an axis of `in_size` pixels (Pillow's box is f32).
    fn new(in_size: usize, in0: f32, in1: f32, out_size: usize, filter: Filter) -> Coeffs {
        let scale = (in1 - in0) as f64 / out_size as f64;
        let filterscale = scale.max(1.0);
        let support = filter.support() * filterscale;
        let ksize = support.ceil() as usize * 2 + 1;
        let inv = 1.0 / filterscale;
        let mut bounds = Vec::with_capacity(out_size);
        let mut kk = vec![0i32; out_size * ksize];
        let mut w = vec![0f64; ksize];
        for xx in 0..out_size {
            let center = in0 as f64 + (xx as f64 + 0.5) * scale;
            // C casts truncate toward zero; center − support + 0.5 can be negative.
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize - xmin;
            let mut ww = 0.0;
            for (x, wx) in w.iter_mut().enumerate().take(xmax) {
                *wx = filter.eval((x as f64 + xmin as f64 - center + 0.5) * inv);
                ww += *wx;
            }
            for (x, out) in kk[xx * ksize..(xx + 1) * ksize].iter_mut().enumerate() {
                let v = match x < xmax {
                    true if ww != 0.0 => w[x] / ww,
                    true => w[x],
                    false => 0.0,
                };
                let f = v * (1u32 << PRECISION_BITS) as f64;
                *out = if v < 0.0 { (-0.5 + f) as i32 } else { (0.5 + f) as i32 };
            }
            bounds.push((xmin, xmax));
        }
        Coeffs { ksize, bounds, k: kk }
    }

    /// The whole axis [0, in_size).
    fn full(in_size: usize, out_size: usize, filter: Filter) -> Coeffs {
        Coeffs::new(in_size, 0.0, in_size as f32, out_size, filter)
    }

    /// The taps of output pixel `i`: (first input index, weights).
    fn taps(&self, i: usize) -> (usize, &[i32]) {
        let (min, n) = self.bounds[i];
        (min, &self.k[i * self.ksize..i * self.ksize + n])
    }
}

fn clip8(v: i32) -> u8 {
    if v >= (1 << PRECISION_BITS << 8) {
        255
    } else if v <= 0 {
        0
    } else {
        (v >> PRECISION_BITS) as u8
    }
}

fn dot(k: &[i32], px: impl Iterator<Item = u8>) -> u8 {
    let mut ss: i32 = 1 << (PRECISION_BITS - 1);
    for (&kx, p) in k.iter().zip(px) {
        ss = ss.wrapping_add(p as i32 * kx);
    }
    clip8(ss)
}

/// Horizontal pass of an `sw`-wide image of `rows` rows to the columns of `c`.
fn pass_h(src: &[u8], sw: usize, rows: usize, c: &Coeffs) -> Vec<u8> {
    let w = c.bounds.len();
    let mut out = vec![0u8; rows * w * 3];
    for yy in 0..rows {
        let srow = &src[yy * sw * 3..(yy + 1) * sw * 3];
        for xx in 0..w {
            let (xmin, k) = c.taps(xx);
            for ch in 0..3 {
                out[(yy * w + xx) * 3 + ch] = dot(k, (0..k.len()).map(|x| srow[(x + xmin) * 3 + ch]));
            }
        }
    }
    out
}

/// Vertical pass of an `sw`-wide image to the rows of `c`.
fn pass_v(src: &[u8], sw: usize, c: &Coeffs) -> Vec<u8> {
    let h = c.bounds.len();
    let mut out = vec![0u8; h * sw * 3];
    for yy in 0..h {
        let (ymin, k) = c.taps(yy);
        for xx in 0..sw {
            for ch in 0..3 {
                out[(yy * sw + xx) * 3 + ch] = dot(k, (0..k.len()).map(|y| src[((y + ymin) * sw + xx) * 3 + ch]));
            }
        }
    }
    out
}

/// Pillow-exact `img.resize((w, h), filter)` of an RGB image (see the module doc); the same
/// size returns a copy, as Pillow does. Pass order as Pillow 13 (`ImagingResampleInner`):
/// vertical first when the height shrinks by more than twice the width's shrink (in pixels),
/// else horizontal first.
pub fn resize(img: &RgbImage, h: usize, w: usize, filter: Filter) -> Result<RgbImage> {
    check(img, h, w)?;
    resize_box(img, h, w, [0.0, 0.0, img.w as f32, img.h as f32], filter)
}

/// Pillow-exact `img.resize((w, h), filter, box=(x0, y0, x1, y1))` where the box spans the
/// whole image or only one axis needs resampling (as diffusers' `resize_mode="fill"` asks:
/// its margin bands are resampled from a zero-height or zero-width box at an edge). A box
/// needing both passes is refused: Pillow 13's pass order for it is not pinned by a test here.
pub fn resize_box(img: &RgbImage, h: usize, w: usize, bx: [f32; 4], filter: Filter) -> Result<RgbImage> {
    check(img, h, w)?;
    let [x0, y0, x1, y1] = bx;
    // Pillow's own checks (`_imaging.c` resize): offsets ≥ 0, inside the image, not inverted.
    if !bx.iter().all(|v| v.is_finite()) || x0 < 0.0 || y0 < 0.0 || x1 > img.w as f32 || y1 > img.h as f32 || x1 < x0 || y1 < y0 {
        bail!(Input, "resize box {bx:?} is not inside the {}×{} image", img.h, img.w);
    }
    let need_h = w != img.w || x0 != 0.0 || x1 != w as f32;
    let need_v = h != img.h || y0 != 0.0 || y1 != h as f32;
    let full = bx == [0.0, 0.0, img.w as f32, img.h as f32];
    let data = match (need_h, need_v) {
        (false, false) => return Ok(img.clone()),
        (true, false) => pass_h(&img.data, img.w, img.h, &Coeffs::new(img.w, x0, x1, w, filter)),
        (false, true) => pass_v(&img.data, img.w, &Coeffs::new(img.h, y0, y1, h, filter)),
        (true, true) if !full => bail!(Unsupported, "resize box {bx:?} of a {}×{} image to {h}×{w} resamples both axes", img.h, img.w),
        (true, true) => {
            let (dh, dw) = (img.h as i64 - h as i64, img.w as i64 - w as i64);
            let (ch, cv) = (Coeffs::full(img.w, w, filter), Coeffs::full(img.h, h, filter));
            if dh > 0 && dh > dw * 2 {
                pass_h(&pass_v(&img.data, img.w, &cv), img.w, h, &ch)
            } else {
                pass_v(&pass_h(&img.data, img.w, img.h, &ch), w, &cv)
            }
        }
    };
    RgbImage::new(h, w, data)
}

fn check(img: &RgbImage, h: usize, w: usize) -> Result<()> {
    if h == 0 || w == 0 {
        bail!(Input, "resize to {h}×{w}: empty target");
    }
    if img.h == 0 || img.w == 0 || img.data.len() != img.h * img.w * 3 {
        bail!(Input, "resize of an image of {}×{} with {} bytes", img.h, img.w, img.data.len());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(h: usize, w: usize, seed: u64) -> RgbImage {
        let mut rng = crate::tensor::Rng::new(seed);
        RgbImage::new(h, w, (0..h * w * 3).map(|_| rng.below(256) as u8).collect()).unwrap()
    }

    #[test]
    fn same_size_is_a_copy_and_constant_images_stay_constant() {
        let img = image(5, 7, 1);
        for f in Filter::ALL {
            assert_eq!(resize(&img, 5, 7, f).unwrap(), img);
            // Weights sum to 1 in fixed point (±rounding), so a flat image stays flat up and down.
            let flat = RgbImage::new(9, 11, [17u8, 128, 250].repeat(99)).unwrap();
            for (h, w) in [(4, 5), (20, 3), (9, 30), (1, 1)] {
                let r = resize(&flat, h, w, f).unwrap();
                assert!(r.data.chunks_exact(3).all(|p| p == [17, 128, 250]), "{f} {h}×{w}: {:?}", &r.data[..6]);
            }
        }
    }

    #[test]
    fn weights_are_normalized_and_windows_match_the_support() {
        for f in Filter::ALL {
            for (i, o) in [(100usize, 33usize), (33, 100), (7, 7), (640, 256), (1, 4)] {
                let c = Coeffs::full(i, o, f);
                let span = f.support() * (i as f64 / o as f64).max(1.0);
                assert_eq!(c.ksize, span.ceil() as usize * 2 + 1);
                for j in 0..o {
                    let (min, k) = c.taps(j);
                    assert!(min + k.len() <= i && !k.is_empty(), "{f} {i}→{o} pixel {j}");
                    let sum: i64 = k.iter().map(|&x| x as i64).sum();
                    assert!((sum - (1 << PRECISION_BITS)).abs() <= k.len() as i64, "{f} {i}→{o} pixel {j}: sum {sum}");
                }
            }
        }
        // Lanczos has negative lobes, bilinear none.
        assert!(Coeffs::full(10, 20, Filter::Lanczos).k.iter().any(|&x| x < 0));
        assert!(Coeffs::full(10, 20, Filter::Bilinear).k.iter().all(|&x| x >= 0));
        // A zero-height box at the top edge: every output row mixes the first rows alike.
        let c = Coeffs::new(10, 0.0, 0.0, 4, Filter::Lanczos);
        assert!((0..4).all(|i| c.taps(i) == c.taps(0)) && c.taps(0).0 == 0 && c.taps(0).1.len() == 3);
        assert_eq!(Filter::Lanczos.eval(3.0), 0.0);
        assert!(Filter::Lanczos.eval(-3.0).abs() < 1e-15, "sinc(−π·3) is 0 up to rounding");
    }

    #[test]
    fn bad_sizes_are_errors() {
        let img = image(4, 4, 2);
        assert!(resize(&img, 0, 3, Filter::Lanczos).is_err());
        assert!(resize(&img, 3, 0, Filter::Bicubic).is_err());
        let broken = RgbImage { h: 4, w: 4, data: vec![0; 47] };
        assert!(resize(&broken, 2, 2, Filter::Lanczos).unwrap_err().to_string().contains("47 bytes"));
        assert!(resize_box(&img, 2, 4, [0.0, 0.0, 4.0, 5.0], Filter::Lanczos).is_err(), "box below the image");
        assert!(resize_box(&img, 2, 4, [0.0, 3.0, 4.0, 1.0], Filter::Lanczos).is_err(), "inverted box");
        assert!(resize_box(&img, 2, 4, [0.0, f32::NAN, 4.0, 1.0], Filter::Lanczos).is_err());
        assert!(resize_box(&img, 2, 2, [1.0, 1.0, 3.0, 3.0], Filter::Lanczos).is_err(), "both axes of a partial box");
        assert_eq!(resize_box(&img, 4, 4, [0.0, 0.0, 4.0, 4.0], Filter::Bicubic).unwrap(), img);
        assert_eq!(Filter::parse("lanczos"), Some(Filter::Lanczos));
        assert_eq!(Filter::parse("nearest"), None);
    }
}
