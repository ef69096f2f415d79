//! NumPy `.npy` files (format version 1.0): what `sgwam run --out` writes
//! (actions, video latents, foresight maps) and what it may read back.
//!
//! Layout: the magic `\x93NUMPY`, version bytes `1 0`, a little-endian u16
//! header length, then an ASCII Python dict literal
//! `{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }` padded with
//! spaces and ending in `\n` so that the data starts at a multiple of 64 bytes
//! (what numpy itself writes), then the C-order little-endian data.
//! `np.save` of the same array produces identical bytes.

use std::io::Write;
use std::path::Path;

use crate::bail;
use crate::error::{Error, Result};
use crate::tensor::numel;

const MAGIC: &[u8] = b"\x93NUMPY";

fn shape_literal(shape: &[usize]) -> String {
    match shape.len() {
        0 => "()".to_string(),
        1 => format!("({},)", shape[0]),
        _ => format!("({})", shape.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")),
    }
}

fn header(descr: &str, shape: &[usize]) -> Result<Vec<u8>> {
    let dict = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {}, }}", shape_literal(shape));
    // magic (6) + version (2) + header length (2) + dict + padding + '\n' ≡ 0 mod 64
    let unpadded = 10 + dict.len() + 1;
    let pad = (64 - unpadded % 64) % 64;
    let hlen = dict.len() + pad + 1;
    if hlen > u16::MAX as usize {
        bail!(Input, "npy: shape {shape:?} needs a header longer than format 1.0 allows");
    }
    let mut out = Vec::with_capacity(10 + hlen);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(hlen as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out.extend(std::iter::repeat_n(b' ', pad));
    out.push(b'\n');
    Ok(out)
}

/// The bytes of an f32 `.npy` file holding `data` with `shape` (C order).
pub fn encode_f32(shape: &[usize], data: &[f32]) -> Result<Vec<u8>> {
    if numel(shape) != data.len() {
        bail!(Shape, "npy: shape {shape:?} needs {} values, got {}", numel(shape), data.len());
    }
    let mut out = header("<f4", shape)?;
    out.reserve(data.len() * 4);
    for &x in data {
        out.extend_from_slice(&x.to_le_bytes());
    }
    Ok(out)
}

/// The bytes of an i32 `.npy` file.
pub fn encode_i32(shape: &[usize], data: &[i32]) -> Result<Vec<u8>> {
    if numel(shape) != data.len() {
        bail!(Shape, "npy: shape {shape:?} needs {} values, got {}", numel(shape), data.len());
    }
    let mut out = header("<i4", shape)?;
    for &x in data {
        out.extend_from_slice(&x.to_le_bytes());
    }
    Ok(out)
}

/// Writes an f32 array as `.npy` (format 1.0); the error names the file.
pub fn write_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<()> {
    let bytes = encode_f32(shape, data).map_err(|e| Error::Input(format!("{}: {e}", path.display())))?;
    let mut f = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    f.write_all(&bytes).map_err(|e| Error::io(path, e))?;
    f.sync_all().map_err(|e| Error::io(path, e))
}

/// Writes an i32 array as `.npy` (format 1.0).
pub fn write_i32(path: &Path, shape: &[usize], data: &[i32]) -> Result<()> {
    let bytes = encode_i32(shape, data).map_err(|e| Error::Input(format!("{}: {e}", path.display())))?;
    std::fs::write(path, bytes).map_err(|e| Error::io(path, e))
}

/// An array read from `.npy`, widened to f32.
#[derive(Clone, Debug, PartialEq)]
pub struct NpyArray {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
    /// The stored dtype descriptor, e.g. `<f4`.
    pub descr: String,
}

fn dict_value<'a>(dict: &'a str, key: &str) -> Option<&'a str> {
    let k = format!("'{key}':");
    let i = dict.find(&k)? + k.len();
    Some(dict[i..].trim_start())
}

/// Parses `.npy` bytes (versions 1.0–3.0) of dtype f32, f64, f16, i32, i64, u8 or bool,
/// C order, little-endian (or byte-order-free); values are widened/narrowed to f32.
pub fn decode(bytes: &[u8]) -> Result<NpyArray> {
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        bail!(Input, "npy: not a .npy file (bad magic)");
    }
    let (hlen, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                bail!(Input, "npy: truncated header");
            }
            (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12)
        }
        v => bail!(Input, "npy: unsupported format version {v}"),
    };
    if bytes.len() < start + hlen {
        bail!(Input, "npy: header length {hlen} exceeds the file ({} bytes)", bytes.len());
    }
    let dict = std::str::from_utf8(&bytes[start..start + hlen]).map_err(|_| Error::Input("npy: header is not UTF-8".into()))?;
    let descr = dict_value(dict, "descr")
        .and_then(|v| v.strip_prefix('\''))
        .and_then(|v| v.split('\'').next())
        .ok_or_else(|| Error::Input(format!("npy: no 'descr' in header {dict:?}")))?
        .to_string();
    let fortran = dict_value(dict, "fortran_order").ok_or_else(|| Error::Input(format!("npy: no 'fortran_order' in header {dict:?}")))?;
    if fortran.starts_with("True") {
        bail!(Input, "npy: Fortran-order arrays are not supported");
    }
    let shape_txt = dict_value(dict, "shape")
        .and_then(|v| v.strip_prefix('('))
        .and_then(|v| v.split(')').next())
        .ok_or_else(|| Error::Input(format!("npy: no 'shape' in header {dict:?}")))?;
    let mut shape = vec![];
    for part in shape_txt.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        shape.push(part.parse::<usize>().map_err(|_| Error::Input(format!("npy: bad shape entry {part:?}")))?);
    }
    let body = &bytes[start + hlen..];
    let (size, conv): (usize, fn(&[u8]) -> f32) = match descr.as_str() {
        "<f4" => (4, |c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
        "<f8" => (8, |c| f64::from_le_bytes(c.try_into().unwrap()) as f32),
        "<f2" => (2, |c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()),
        "<i4" => (4, |c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f32),
        "<i8" => (8, |c| i64::from_le_bytes(c.try_into().unwrap()) as f32),
        "|u1" | "|b1" => (1, |c| c[0] as f32),
        other => bail!(Input, "npy: unsupported dtype {other:?} (want <f4, <f8, <f2, <i4, <i8, |u1 or |b1)"),
    };
    // checked: a hostile shape must not overflow into a small, "valid" byte count
    let need = shape.iter().try_fold(size, |a, &d| a.checked_mul(d));
    match need {
        Some(need) if need == body.len() => {}
        Some(need) => bail!(Input, "npy: shape {shape:?} of {descr} needs {need} data bytes, file has {}", body.len()),
        None => bail!(Input, "npy: shape {shape:?} of {descr} overflows the addressable size"),
    }
    let data = body.chunks_exact(size).map(conv).collect();
    Ok(NpyArray { shape, data, descr })
}

/// Reads a `.npy` file (see `decode`); errors name the file.
pub fn read(path: &Path) -> Result<NpyArray> {
    let bytes = crate::io_limits::read_bounded(path, crate::io_limits::MAX_ARRAY_FILE_BYTES, ".npy file")?;
    decode(&bytes).map_err(|e| Error::Input(format!("{}: {e}", path.display())))
}
