//! `joint` mode's imagined future, decoded by the VAE: frames per view, and writers for PNG
//! frames and an animated GIF per view.

use std::path::{Path, PathBuf};

use crate::bail;
use crate::error::{Error, Result};
use crate::rgb_image::RgbImage;
use crate::tensor::Tensor;

/// Decoded frames per camera view (frame 0 reconstructs the conditioning frame).
#[derive(Clone, Debug)]
pub struct FutureVideo {
    /// (view name, frames).
    pub views: Vec<(String, Vec<RgbImage>)>,
    /// The decoder's output per view (same order), `[1, 3, F, H, W]` in about [−1, 1], before
    /// the frames are clamped and rounded to 8 bits.
    pub decoded: Vec<Tensor>,
}

/// `[1, 3, F, H, W]` in [−1, 1] → F RGB frames (clamped, rounded).
pub fn frames_of(video: &Tensor) -> Result<Vec<RgbImage>> {
    let s = &video.shape;
    if s.len() != 5 || s[0] != 1 || s[1] != 3 {
        bail!(Shape, "decoded video {s:?} is not [1, 3, F, H, W]");
    }
    let (f, h, w) = (s[2], s[3], s[4]);
    let x = video.f32()?;
    (0..f)
        .map(|fi| {
            let mut data = vec![0u8; h * w * 3];
            for c in 0..3 {
                let plane = &x[((c * f) + fi) * h * w..((c * f) + fi + 1) * h * w];
                for (i, &v) in plane.iter().enumerate() {
                    data[i * 3 + c] = ((v.clamp(-1.0, 1.0) + 1.0) * 127.5).round() as u8;
                }
            }
            RgbImage::new(h, w, data)
        })
        .collect()
}

fn io(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Input(format!("{}: {e}", path.display()))
}

/// Writes `img` as a PNG.
pub fn save_png(img: &RgbImage, path: &Path) -> Result<()> {
    let buf = image::RgbImage::from_raw(img.w as u32, img.h as u32, img.data.clone())
        .ok_or_else(|| Error::Input(format!("{}: image buffer of the wrong size", path.display())))?;
    buf.save_with_format(path, image::ImageFormat::Png).map_err(|e| io(path, e))
}

impl FutureVideo {
    /// `DIR/{view}_{i:02}.png` per frame and `DIR/{view}.gif` (looping, `frame_ms` per frame).
    /// Returns the files written.
    pub fn save(&self, dir: &Path, frame_ms: u32) -> Result<Vec<PathBuf>> {
        std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
        let mut written = vec![];
        for (view, frames) in &self.views {
            for (i, f) in frames.iter().enumerate() {
                let p = dir.join(format!("{view}_{i:02}.png"));
                save_png(f, &p)?;
                written.push(p);
            }
            let p = dir.join(format!("{view}.gif"));
            let file = std::fs::File::create(&p).map_err(|e| io(&p, e))?;
            let mut enc = image::codecs::gif::GifEncoder::new(std::io::BufWriter::new(file));
            enc.set_repeat(image::codecs::gif::Repeat::Infinite).map_err(|e| io(&p, e))?;
            for f in frames {
                let mut rgba = Vec::with_capacity(f.h * f.w * 4);
                for px in f.data.chunks_exact(3) {
                    rgba.extend_from_slice(&[px[0], px[1], px[2], 255]);
                }
                let buf = image::RgbaImage::from_raw(f.w as u32, f.h as u32, rgba)
                    .ok_or_else(|| Error::Input(format!("{}: frame of the wrong size", p.display())))?;
                let frame = image::Frame::from_parts(buf, 0, 0, image::Delay::from_numer_denom_ms(frame_ms, 1));
                enc.encode_frame(frame).map_err(|e| io(&p, e))?;
            }
            written.push(p);
        }
        Ok(written)
    }
}
