//! A camera frame as the engine takes it: 8-bit RGB, HWC. Decoding is strict (a truncated or
//! corrupted file is an error, never a partly grey picture) and bounded by `limits` before the
//! decoder allocates; every consumer (the planner's preprocessing, the VAE's frame, the server)
//! reads this one type.

use std::path::Path;

use crate::bail;
use crate::error::{Error, Result};

/// An 8-bit RGB image, rows of `w` pixels, HWC.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    pub h: usize,
    pub w: usize,
    pub data: Vec<u8>,
}

impl RgbImage {
    pub fn new(h: usize, w: usize, data: Vec<u8>) -> Result<Self> {
        if h == 0 || w == 0 || data.len() != h * w * 3 {
            bail!(Input, "RGB image {h}×{w} needs {} bytes, got {}", h * w * 3, data.len());
        }
        Ok(RgbImage { h, w, data })
    }

    /// Decodes a PNG, JPEG or GIF (any color type; converted to RGB like `do_convert_rgb`),
    /// strictly: a truncated or corrupted file is an error, never a partly grey picture, and
    /// a header announcing more than `limits::IMAGE_PIXELS` pixels is refused before the
    /// decoder allocates. `what` names the image in errors.
    pub fn decode(bytes: &[u8], what: &str) -> Result<Self> {
        let max_pixels = crate::limits::IMAGE_PIXELS.get_usize()?;
        let bad = |e: &dyn std::fmt::Display| Error::Input(format!("{what}: cannot decode image: {e}"));
        let format = image::guess_format(bytes).map_err(|e| bad(&e))?;
        let check_size = |w: usize, h: usize| -> Result<()> {
            if w == 0 || h == 0 {
                bail!(Input, "{what}: image of {w}×{h} pixels is empty");
            }
            if w.saturating_mul(h) > max_pixels {
                return Err(crate::limits::IMAGE_PIXELS.exceeded(what, format!("{w}×{h} = {}", w * h), max_pixels));
            }
            Ok(())
        };
        let (h, w, data) = match format {
            image::ImageFormat::Jpeg => {
                // image's own JPEG path runs zune-jpeg in lenient mode, which turns a truncated
                // scan into grey pixels; strict mode makes it an error.
                use zune_core::colorspace::ColorSpace;
                let opts = zune_core::options::DecoderOptions::default()
                    .set_strict_mode(true)
                    .set_max_width(max_pixels.min(u16::MAX as usize))
                    .set_max_height(max_pixels.min(u16::MAX as usize))
                    .jpeg_set_out_colorspace(ColorSpace::RGB);
                let mut d = zune_jpeg::JpegDecoder::new_with_options(zune_core::bytestream::ZCursor::new(bytes), opts);
                d.decode_headers().map_err(|e| bad(&format!("{e:?}")))?;
                let info = d.info().ok_or_else(|| bad(&"no JPEG frame header"))?;
                let (w, h) = (info.width as usize, info.height as usize);
                check_size(w, h)?;
                let px = d.decode().map_err(|e| bad(&format!("{e:?}")))?;
                if !ends_with_eoi(bytes) {
                    bail!(Input, "{what}: cannot decode image: the JPEG has no end-of-image marker (truncated file?)");
                }
                (h, w, px)
            }
            image::ImageFormat::Png | image::ImageFormat::Gif => {
                let mut r = image::ImageReader::with_format(std::io::Cursor::new(bytes), format);
                let mut lim = image::Limits::default();
                let side = max_pixels.min(u32::MAX as usize) as u32;
                lim.max_image_width = Some(side);
                lim.max_image_height = Some(side);
                // decoded RGBA16 of the largest allowed image, plus the decoder's working set
                lim.max_alloc = Some((max_pixels as u64).saturating_mul(16));
                r.limits(lim.clone());
                let (w, h) = r.into_dimensions().map_err(|e| bad(&e))?;
                check_size(w as usize, h as usize)?;
                let mut r = image::ImageReader::with_format(std::io::Cursor::new(bytes), format);
                r.limits(lim);
                let img = r.decode().map_err(|e| bad(&e))?;
                let rgb = img.to_rgb8();
                (rgb.height() as usize, rgb.width() as usize, rgb.into_raw())
            }
            other => bail!(Input, "{what}: {other:?} images are not read; camera frames must be PNG, JPEG or GIF"),
        };
        if data.len() != h * w * 3 {
            bail!(Input, "{what}: the decoder gave {} bytes for {w}×{h} RGB", data.len());
        }
        Self::new(h, w, data)
    }

    /// Reads and decodes an image file: only a regular file of at most `limits::IMAGE_BYTES`
    /// (a FIFO or device is refused before it is opened).
    pub fn open(path: &Path) -> Result<Self> {
        let max = crate::limits::IMAGE_BYTES.get()? as u64;
        let m = crate::io_limits::check_regular_file(path, "image")?;
        if m.len() > max {
            return Err(crate::limits::IMAGE_BYTES.exceeded(&format!("image {}", path.display()), m.len(), max));
        }
        let bytes = crate::io_limits::read_bounded(path, max, "image")?;
        Self::decode(&bytes, &path.display().to_string())
    }
}

/// Whether JPEG data ends with the end-of-image marker FF D9 (trailing zero padding allowed,
/// as some cameras write).
fn ends_with_eoi(bytes: &[u8]) -> bool {
    let end = bytes.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
    end >= 2 && bytes[end - 2..end] == [0xFF, 0xD9]
}
