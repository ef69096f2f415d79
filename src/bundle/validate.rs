//! Checks a bundle's weight files against what the model expects, and scans
//! them for NaN/Inf — streaming, one chunk at a time, returning the pages to the
//! OS as it goes, so a 20 GB bundle is checked in bounded memory.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use crate::error::{Error, Result};
use crate::tensor::DType;
use crate::weights::WeightStore;

/// How many names one problem category lists before "… and N more".
pub const LIST_LIMIT: usize = 12;

/// One tensor entry of a safetensors header.
#[derive(Clone, Debug, PartialEq)]
pub struct HeaderEntry {
    pub name: String,
    /// The safetensors dtype string (`BF16`, `F32`, …).
    pub dtype: String,
    pub shape: Vec<usize>,
    /// Byte range inside the data section.
    pub begin: usize,
    pub end: usize,
}

impl HeaderEntry {
    /// Our dtype, if it is one the engine loads.
    pub fn dtype(&self) -> Option<DType> {
        parse_dtype(&self.dtype)
    }
}

pub fn parse_dtype(s: &str) -> Option<DType> {
    match s {
        "F32" => Some(DType::F32),
        "F16" => Some(DType::F16),
        "BF16" => Some(DType::BF16),
        "I32" => Some(DType::I32),
        _ => None,
    }
}

pub fn dtype_str(d: DType) -> &'static str {
    match d {
        DType::F32 => "F32",
        DType::F16 => "F16",
        DType::BF16 => "BF16",
        DType::I32 => "I32",
    }
}

/// Size in bytes of one element of a safetensors dtype string.
pub fn dtype_str_size(s: &str) -> Option<usize> {
    Some(match s {
        "BOOL" | "U8" | "I8" | "F8_E5M2" | "F8_E4M3" => 1,
        "I16" | "U16" | "F16" | "BF16" => 2,
        "I32" | "U32" | "F32" => 4,
        "I64" | "U64" | "F64" => 8,
        _ => return None,
    })
}

/// A parsed safetensors header (read without mapping the data).
#[derive(Clone, Debug, PartialEq)]
pub struct Header {
    pub entries: Vec<HeaderEntry>,
    pub metadata: BTreeMap<String, String>,
    /// Offset of the data section in the file.
    pub data_start: usize,
    pub file_len: u64,
}

/// Reads and checks a safetensors header: JSON, dtypes, `data_offsets` against shape × dtype
/// and the file length, overlaps. Errors name the file and the tensor.
pub fn read_header(path: &Path) -> Result<Header> {
    use std::io::Read;
    let p = path.display();
    crate::io_limits::check_regular_file(path, "safetensors file")?;
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let file_len = f.metadata().map_err(|e| Error::io(path, e))?.len();
    let mut n = [0u8; 8];
    if file_len < 8 {
        return Err(Error::Weights(format!("{p}: not a safetensors file ({file_len} bytes, shorter than the 8-byte header length)")));
    }
    f.read_exact(&mut n).map_err(|e| Error::io(path, e))?;
    let hlen = u64::from_le_bytes(n);
    if hlen > 100_000_000 || 8 + hlen > file_len {
        return Err(Error::Weights(format!("{p}: not a safetensors file (header length {hlen} does not fit the file's {file_len} bytes)")));
    }
    let mut h = vec![0u8; hlen as usize];
    f.read_exact(&mut h).map_err(|e| Error::io(path, e))?;
    let v: serde_json::Value =
        serde_json::from_slice(&h).map_err(|e| Error::Weights(format!("{p}: safetensors header is not valid JSON: {e}")))?;
    let obj = v.as_object().ok_or_else(|| Error::Weights(format!("{p}: safetensors header is not a JSON object")))?;
    let data_start = 8 + hlen as usize;
    let data_len = file_len - data_start as u64;
    let mut entries = vec![];
    let mut metadata = BTreeMap::new();
    for (name, t) in obj {
        if name == "__metadata__" {
            if let Some(m) = t.as_object() {
                for (k, v) in m {
                    metadata.insert(k.clone(), v.as_str().map(String::from).unwrap_or_else(|| v.to_string()));
                }
            }
            continue;
        }
        let bad = |what: &str| Error::Weights(format!("{p}: tensor {name}: {what}"));
        let dtype = t.get("dtype").and_then(|d| d.as_str()).ok_or_else(|| bad("no dtype"))?.to_string();
        let shape: Vec<usize> = t
            .get("shape")
            .and_then(|s| s.as_array())
            .and_then(|a| a.iter().map(|x| x.as_u64().map(|x| x as usize)).collect::<Option<Vec<_>>>())
            .ok_or_else(|| bad("shape is not a list of integers"))?;
        let off: Vec<u64> = t
            .get("data_offsets")
            .and_then(|s| s.as_array())
            .and_then(|a| a.iter().map(|x| x.as_u64()).collect::<Option<Vec<_>>>())
            .filter(|o| o.len() == 2)
            .ok_or_else(|| bad("data_offsets is not [begin, end]"))?;
        let size = dtype_str_size(&dtype).ok_or_else(|| bad(&format!("unknown dtype {dtype}")))?;
        // checked: a hostile shape must not overflow into a small, "valid" byte count
        let want = shape
            .iter()
            .try_fold(size as u64, |acc, &d| acc.checked_mul(d as u64))
            .ok_or_else(|| bad(&format!("shape {shape:?} of {dtype} overflows a 64-bit byte count")))?;
        if off[1] < off[0] || off[1] - off[0] != want {
            return Err(bad(&format!(
                "data_offsets {off:?} span {} bytes, shape {shape:?} of {dtype} needs {want}",
                off[1].saturating_sub(off[0])
            )));
        }
        if off[1] > data_len {
            return Err(bad(&format!(
                "data ends at byte {} of the data section but the file has only {data_len} data bytes (truncated file?)",
                off[1]
            )));
        }
        entries.push(HeaderEntry { name: name.clone(), dtype, shape, begin: off[0] as usize, end: off[1] as usize });
    }
    entries.sort_by_key(|e| (e.begin, e.end));
    for w in entries.windows(2) {
        if w[1].begin < w[0].end {
            return Err(Error::Weights(format!("{p}: tensors {} and {} overlap in the data section", w[0].name, w[1].name)));
        }
    }
    Ok(Header { entries, metadata, data_start, file_len })
}

/// A tensor holding NaN or Inf.
#[derive(Clone, Debug, PartialEq)]
pub struct NonFiniteTensor {
    pub file: String,
    pub name: String,
    /// Flat index of the first bad element and how many there are.
    pub first: usize,
    pub count: usize,
    pub first_is_nan: bool,
}

impl std::fmt::Display for NonFiniteTensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}: tensor {} has {} non-finite value(s), the first ({}) at flat index {}",
            self.file,
            self.name,
            self.count,
            if self.first_is_nan { "NaN" } else { "Inf" },
            self.first
        )
    }
}

/// Counts non-finite elements of raw little-endian data: (count, first index, first is NaN).
pub fn non_finite_in(bytes: &[u8], dtype: DType) -> (usize, Option<(usize, bool)>) {
    let mut count = 0;
    let mut first = None;
    match dtype {
        DType::BF16 | DType::F16 => {
            let (exp, man) = if dtype == DType::BF16 { (0x7F80u16, 0x007Fu16) } else { (0x7C00, 0x03FF) };
            for (i, c) in bytes.chunks_exact(2).enumerate() {
                let b = u16::from_le_bytes([c[0], c[1]]);
                if b & exp == exp {
                    count += 1;
                    if first.is_none() {
                        first = Some((i, b & man != 0));
                    }
                }
            }
        }
        DType::F32 => {
            for (i, c) in bytes.chunks_exact(4).enumerate() {
                let b = u32::from_le_bytes([c[0], c[1], c[2], c[3]]);
                if b & 0x7F80_0000 == 0x7F80_0000 {
                    count += 1;
                    if first.is_none() {
                        first = Some((i, b & 0x007F_FFFF != 0));
                    }
                }
            }
        }
        DType::I32 => {}
    }
    (count, first)
}

/// Elements of each 16-bit tensor sampled by `dtype_mislabels`.
pub const MISLABEL_SAMPLE: usize = 1 << 16;

/// Whether 16-bit weight data looks like it was written in the other 16-bit dtype than the
/// header declares: `Some(reason)` when it clearly does, `None` when it is plausible or
/// cannot be told (small tensors, narrow distributions such as norm scales near 1).
///
/// * bf16 read as f16: every bf16 weight of magnitude 2⁻²⁰..2⁴ has its top byte in
///   0x35..0x41, which as f16 is a magnitude in [0.25, 4). Weights of mixed sign cross zero,
///   so real f16 weights always have values below 0.25; an "f16" tensor of mixed signs with
///   none (and a bf16 reading spread over ≥ 4 binary exponents) was written as bf16.
/// * f16 read as bf16: f16 weights have top bytes ≤ 0x4C, i.e. bf16 magnitudes below 2⁻³⁰;
///   a "bf16" tensor with nothing but such values is f16 data.
pub fn mislabel_in(bytes: &[u8], dtype: DType) -> Option<&'static str> {
    let vals: Vec<u16> = bytes.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).filter(|b| b & 0x7FFF != 0).collect();
    if vals.len() < 256 {
        return None;
    }
    let bf16_exp = |b: u16| ((b >> 7) & 0xFF) as i32 - 127;
    match dtype {
        DType::F16 => {
            let f16_in_band = vals.iter().all(|&b| {
                let m = half::f16::from_bits(b).to_f32().abs();
                (0.25..4.0).contains(&m)
            });
            // mixed signs: a weight matrix or bias, whose values cross zero (norm scales near 1 are
            // all positive and stay undecided)
            let neg = vals.iter().filter(|&&b| b & 0x8000 != 0).count() as f64 / vals.len() as f64;
            let exps: std::collections::BTreeSet<i32> = vals.iter().map(|&b| bf16_exp(b)).collect();
            let plausible_bf16 = exps.iter().all(|&e| (-20..=4).contains(&e)) && exps.len() >= 4;
            (f16_in_band && (0.2..=0.8).contains(&neg) && plausible_bf16)
                .then_some("declared F16 but the data reads as BF16 weights (a bf16 file relabelled f16?)")
        }
        DType::BF16 => vals
            .iter()
            .all(|&b| bf16_exp(b) < -30)
            .then_some("declared BF16 but every value is below 1e-9: the data reads as F16 weights (an f16 file relabelled bf16?)"),
        _ => None,
    }
}

/// Tensors of a safetensors file whose 16-bit data looks like the other 16-bit dtype
/// (`mislabel_in` on the first `MISLABEL_SAMPLE` elements of each), one line each.
pub fn dtype_mislabels(path: &Path) -> Result<Vec<String>> {
    let header = read_header(path)?;
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    // SAFETY: read-only map of a file we do not modify; see weights.rs for the usual caveat.
    let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::io(path, e))?;
    let mut out = vec![];
    for e in &header.entries {
        let Some(dt @ (DType::F16 | DType::BF16)) = e.dtype() else { continue };
        let start = header.data_start + e.begin;
        let end = (header.data_start + e.end).min(start + 2 * MISLABEL_SAMPLE);
        if let Some(why) = mislabel_in(&map[start..end], dt) {
            out.push(format!("tensor {}: {why}", e.name));
        }
    }
    Ok(out)
}

/// Bytes scanned per step of the streaming scan.
pub const SCAN_CHUNK: usize = 64 << 20;

/// Scans every float tensor of a safetensors file for NaN/Inf through its own read-only map,
/// `SCAN_CHUNK` bytes at a time, dropping each chunk's pages afterwards (resident memory stays
/// about one chunk). `progress` receives byte counts.
pub fn scan_file_finite(path: &Path, mut progress: impl FnMut(u64)) -> Result<Vec<NonFiniteTensor>> {
    let header = read_header(path)?;
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    // SAFETY: read-only map of a file we do not modify; see weights.rs for the usual caveat.
    let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::io(path, e))?;
    let _ = map.advise(memmap2::Advice::Sequential);
    let fname = path.file_name().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
    let mut out = vec![];
    for e in &header.entries {
        let Some(dt) = e.dtype() else { continue };
        let (start, end) = (header.data_start + e.begin, header.data_start + e.end);
        let mut off = start;
        let (mut count, mut first) = (0usize, None);
        while off < end {
            let stop = (off + SCAN_CHUNK).min(end);
            // keep chunk boundaries on element boundaries
            let stop = start + (stop - start) / dt.size() * dt.size();
            let stop = if stop <= off { end } else { stop };
            let (c, f) = non_finite_in(&map[off..stop], dt);
            if first.is_none() {
                if let Some((i, nan)) = f {
                    first = Some(((off - start) / dt.size() + i, nan));
                }
            }
            count += c;
            // SAFETY: DONTNEED on a private read-only file mapping only drops resident pages;
            // later reads fault them back in from the file.
            unsafe {
                let _ = map.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, off, stop - off);
            }
            progress((stop - off) as u64);
            off = stop;
        }
        if let Some((i, nan)) = first {
            out.push(NonFiniteTensor { file: fname.clone(), name: e.name.clone(), first: i, count, first_is_nan: nan });
        }
    }
    Ok(out)
}

fn listed<T: std::fmt::Display>(what: &str, items: &[T]) -> Vec<String> {
    let mut v: Vec<String> = items.iter().take(LIST_LIMIT).map(|x| format!("{what}{x}")).collect();
    if items.len() > LIST_LIMIT {
        v.push(format!("… and {} more like that", items.len() - LIST_LIMIT));
    }
    v
}

/// Problems of `store` against the expected (name, shape) list: missing tensors, unexpected
/// tensors, shape mismatches and non-float dtypes, each naming the component, tensor and file.
pub fn tensor_problems(component: &str, store: &WeightStore, expected: &[(String, Vec<usize>)]) -> Vec<String> {
    let mut out = vec![];
    let mut want: BTreeMap<&str, &[usize]> = BTreeMap::new();
    for (n, s) in expected {
        want.insert(n.as_str(), s.as_slice());
    }
    let mut missing = vec![];
    let mut shapes = vec![];
    for (n, s) in &want {
        match store.get(n) {
            Err(_) => missing.push(format!("{n} (expected shape {s:?})")),
            Ok(w) if w.shape.as_slice() != *s => shapes.push(format!("{n} in {} has shape {:?}, expected {s:?}", w.origin, w.shape)),
            Ok(_) => {}
        }
    }
    let mut extra = vec![];
    let mut dtypes = vec![];
    for (n, w) in store.iter() {
        if !want.contains_key(n.as_str()) {
            extra.push(format!("{n} {:?} in {}", w.shape, w.origin));
        }
        if w.dtype == DType::I32 {
            dtypes.push(format!("{n} in {} is i32; weights must be f32, f16 or bf16", w.origin));
        }
    }
    out.extend(listed(&format!("{component}: missing tensor "), &missing));
    out.extend(listed(&format!("{component}: tensor "), &shapes));
    out.extend(listed(&format!("{component}: unexpected tensor (the model does not use it) "), &extra));
    out.extend(listed(&format!("{component}: tensor "), &dtypes));
    out
}

/// Names that occur in more than one of `headers` (file name, header) pairs.
pub fn duplicate_names(headers: &[(String, &Header)]) -> Vec<String> {
    let mut seen: BTreeMap<&str, &str> = BTreeMap::new();
    let mut dups = BTreeSet::new();
    for (file, h) in headers {
        for e in &h.entries {
            if let Some(prev) = seen.insert(e.name.as_str(), file.as_str()) {
                dups.insert(format!("{} is in both {prev} and {file}", e.name));
            }
        }
    }
    dups.into_iter().collect()
}

/// Formats a list of problems as one error.
pub fn problems_error(context: &str, problems: &[String]) -> Error {
    let mut msg = format!("{context}: {} problem{}", problems.len(), if problems.len() == 1 { "" } else { "s" });
    for p in problems {
        msg.push_str("\n  - ");
        msg.push_str(p);
    }
    Error::Weights(msg)
}
