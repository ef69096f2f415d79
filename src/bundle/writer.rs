//! Streaming safetensors writing: the header is computed from (name, dtype, shape) up front,
//! then the data is appended tensor by tensor, in any chunk sizes, so no tensor (let alone a
//! bundle) ever has to be held in memory whole.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use super::manifest::{Manifest, MANIFEST_FILE};
use super::validate::dtype_str;
use crate::bail;
use crate::error::{Error, Result};
use crate::tensor::{numel, DType};

/// A tensor to be written.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorMeta {
    pub name: String,
    pub dtype: DType,
    pub shape: Vec<usize>,
}

impl TensorMeta {
    pub fn new(name: impl Into<String>, dtype: DType, shape: &[usize]) -> Self {
        TensorMeta { name: name.into(), dtype, shape: shape.to_vec() }
    }
    pub fn nbytes(&self) -> usize {
        numel(&self.shape) * self.dtype.size()
    }
}

/// The data order of a file: widest dtype first (so every tensor is aligned to its element
/// size), then by name — the order `safetensors.serialize` uses.
pub fn data_order(tensors: &mut [TensorMeta]) {
    tensors.sort_by(|a, b| b.dtype.size().cmp(&a.dtype.size()).then_with(|| a.name.cmp(&b.name)));
}

/// Writes one safetensors file: `create` writes the header, `write` appends data in the
/// order of `order()` (chunks may be of any size and may span tensors), `finish` checks that
/// every declared byte arrived and syncs the file.
pub struct SafetensorsWriter {
    path: PathBuf,
    out: std::io::BufWriter<std::fs::File>,
    order: Vec<TensorMeta>,
    cur: usize,
    cur_written: usize,
    total: u64,
    written: u64,
}

impl SafetensorsWriter {
    pub fn create(path: &Path, mut tensors: Vec<TensorMeta>, metadata: &BTreeMap<String, String>) -> Result<Self> {
        data_order(&mut tensors);
        for w in tensors.windows(2) {
            if w[0].name == w[1].name {
                bail!(Weights, "{}: tensor {} is declared twice", path.display(), w[0].name);
            }
        }
        let mut header = serde_json::Map::new();
        if !metadata.is_empty() {
            header.insert("__metadata__".into(), serde_json::to_value(metadata).expect("string map"));
        }
        let mut off = 0u64;
        for t in &tensors {
            if t.name == "__metadata__" || t.name.is_empty() {
                bail!(Weights, "{}: {:?} is not a valid tensor name", path.display(), t.name);
            }
            let end = off + t.nbytes() as u64;
            header.insert(t.name.clone(), serde_json::json!({"dtype": dtype_str(t.dtype), "shape": t.shape, "data_offsets": [off, end]}));
            off = end;
        }
        let mut h = serde_json::to_vec(&serde_json::Value::Object(header)).expect("header serializes");
        while !h.len().is_multiple_of(8) {
            h.push(b' ');
        }
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        }
        let f = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
        let mut out = std::io::BufWriter::with_capacity(8 << 20, f);
        out.write_all(&(h.len() as u64).to_le_bytes()).map_err(|e| Error::io(path, e))?;
        out.write_all(&h).map_err(|e| Error::io(path, e))?;
        let mut w = SafetensorsWriter { path: path.to_path_buf(), out, order: tensors, cur: 0, cur_written: 0, total: off, written: 0 };
        w.skip_empty();
        Ok(w)
    }

    fn skip_empty(&mut self) {
        while self.cur < self.order.len() && self.order[self.cur].nbytes() == self.cur_written {
            self.cur += 1;
            self.cur_written = 0;
        }
    }

    /// Tensors in data order.
    pub fn order(&self) -> &[TensorMeta] {
        &self.order
    }

    /// The tensor the next byte belongs to.
    pub fn current(&self) -> Option<&TensorMeta> {
        self.order.get(self.cur)
    }

    /// Total data bytes the header declares.
    pub fn data_bytes(&self) -> u64 {
        self.total
    }

    /// Appends raw little-endian data.
    pub fn write(&mut self, mut bytes: &[u8]) -> Result<()> {
        while !bytes.is_empty() {
            let Some(t) = self.order.get(self.cur) else {
                bail!(Weights, "{}: more data written than the header declares ({} bytes)", self.path.display(), self.total);
            };
            let take = (t.nbytes() - self.cur_written).min(bytes.len());
            self.out.write_all(&bytes[..take]).map_err(|e| Error::io(&self.path, e))?;
            self.cur_written += take;
            self.written += take as u64;
            bytes = &bytes[take..];
            self.skip_empty();
        }
        Ok(())
    }

    /// Appends the whole of tensor `name`, which must be next in data order.
    pub fn write_tensor(&mut self, name: &str, bytes: &[u8]) -> Result<()> {
        match self.order.get(self.cur) {
            Some(t) if t.name == name && self.cur_written == 0 && t.nbytes() == bytes.len() => self.write(bytes),
            Some(t) => bail!(
                Weights,
                "{}: expected tensor {} ({} bytes) next, got {name} ({} bytes)",
                self.path.display(),
                t.name,
                t.nbytes() - self.cur_written,
                bytes.len()
            ),
            None => bail!(Weights, "{}: tensor {name} written after the last declared tensor", self.path.display()),
        }
    }

    /// Flushes and syncs; fails if data is missing.
    pub fn finish(mut self) -> Result<u64> {
        if self.written != self.total {
            let t = self.current().map(|t| t.name.clone()).unwrap_or_default();
            bail!(Weights, "{}: only {} of {} data bytes written (next tensor {t})", self.path.display(), self.written, self.total);
        }
        self.out.flush().map_err(|e| Error::io(&self.path, e))?;
        let f = self.out.into_inner().map_err(|e| Error::io(&self.path, e.into_error()))?;
        f.sync_all().map_err(|e| Error::io(&self.path, e))?;
        Ok(self.total)
    }
}

/// Splits tensors (in data order) into shards of at most `max_bytes` each (a tensor larger
/// than that gets a shard of its own).
pub fn plan_shards(mut tensors: Vec<TensorMeta>, max_bytes: u64) -> Vec<Vec<TensorMeta>> {
    data_order(&mut tensors);
    let mut shards: Vec<Vec<TensorMeta>> = vec![];
    let mut size = 0u64;
    for t in tensors {
        let b = t.nbytes() as u64;
        if shards.is_empty() || (size + b > max_bytes && size > 0) {
            shards.push(vec![]);
            size = 0;
        }
        size += b;
        shards.last_mut().unwrap().push(t);
    }
    if shards.is_empty() {
        shards.push(vec![]);
    }
    shards
}

/// File names for `n` shards: `model.safetensors`, or `model-00001-of-0000n.safetensors`.
pub fn shard_names(stem: &str, n: usize) -> Vec<String> {
    if n <= 1 {
        vec![format!("{stem}.safetensors")]
    } else {
        (1..=n).map(|i| format!("{stem}-{i:05}-of-{n:05}.safetensors")).collect()
    }
}

/// Appends `values` encoded as `dtype` (round-to-nearest-even for 16-bit types).
pub fn encode_f32(values: &[f32], dtype: DType, out: &mut Vec<u8>) {
    out.reserve(values.len() * dtype.size());
    match dtype {
        DType::F32 => values.iter().for_each(|v| out.extend_from_slice(&v.to_le_bytes())),
        DType::F16 => values.iter().for_each(|v| out.extend_from_slice(&half::f16::from_f32(*v).to_le_bytes())),
        DType::BF16 => values.iter().for_each(|v| out.extend_from_slice(&half::bf16::from_f32(*v).to_le_bytes())),
        DType::I32 => values.iter().for_each(|v| out.extend_from_slice(&(*v as i32).to_le_bytes())),
    }
}

/// Converts raw float data between dtypes (same bytes when `from == to`).
pub fn convert_bytes(src: &[u8], from: DType, to: DType, out: &mut Vec<u8>) -> Result<()> {
    if from == to {
        out.extend_from_slice(src);
        return Ok(());
    }
    let widen = |c: &[u8]| -> f32 {
        match from {
            DType::F32 => f32::from_le_bytes([c[0], c[1], c[2], c[3]]),
            DType::F16 => half::f16::from_le_bytes([c[0], c[1]]).to_f32(),
            DType::BF16 => half::bf16::from_le_bytes([c[0], c[1]]).to_f32(),
            DType::I32 => unreachable!(),
        }
    };
    if from == DType::I32 || to == DType::I32 {
        bail!(Unsupported, "dtype conversion {} -> {} (only between f32, f16 and bf16)", from.name(), to.name());
    }
    out.reserve(src.len() / from.size() * to.size());
    for c in src.chunks_exact(from.size()) {
        let v = widen(c);
        match to {
            DType::F32 => out.extend_from_slice(&v.to_le_bytes()),
            DType::F16 => out.extend_from_slice(&half::f16::from_f32(v).to_le_bytes()),
            DType::BF16 => out.extend_from_slice(&half::bf16::from_f32(v).to_le_bytes()),
            DType::I32 => unreachable!(),
        }
    }
    Ok(())
}

/// Writes `sgwam.json` atomically (temporary file, then rename) — the last step of writing a
/// bundle, so a directory without it is an incomplete bundle.
pub fn write_manifest(dir: &Path, manifest: &Manifest) -> Result<()> {
    let tmp = dir.join(format!("{MANIFEST_FILE}.tmp"));
    let dst = dir.join(MANIFEST_FILE);
    {
        let mut f = std::fs::File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
        f.write_all(manifest.to_json().as_bytes()).map_err(|e| Error::io(&tmp, e))?;
        f.sync_all().map_err(|e| Error::io(&tmp, e))?;
    }
    std::fs::rename(&tmp, &dst).map_err(|e| Error::io(&dst, e))
}

/// Writes a JSON value (pretty) to `path`, creating parent directories.
pub fn write_json(path: &Path, v: &serde_json::Value) -> Result<()> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
    }
    let mut s = serde_json::to_string_pretty(v).expect("json serializes");
    s.push('\n');
    std::fs::write(path, s).map_err(|e| Error::io(path, e))
}

/// Prepares an output bundle directory: it must not exist or be empty, unless `force`, in
/// which case the old `sgwam.json` and the component sub-directories are removed first.
/// `weights_tool` writes through `Staging` instead, which never removes anything before the
/// new bundle is complete; this stays for callers writing into a directory they own.
pub fn prepare_out_dir(out: &Path, force: bool) -> Result<()> {
    if out.exists() {
        if !out.is_dir() {
            bail!(Input, "{}: exists and is not a directory", out.display());
        }
        let non_empty = std::fs::read_dir(out).map_err(|e| Error::io(out, e))?.next().is_some();
        if non_empty && !force {
            bail!(Input, "{}: directory is not empty (pass --force to overwrite a bundle there)", out.display());
        }
        if non_empty {
            if !is_bundle_dir(out) {
                bail!(
                    Input,
                    "{}: holds no {MANIFEST_FILE}, so it is not a bundle; refusing to overwrite it even with --force",
                    out.display()
                );
            }
            for f in [MANIFEST_FILE.to_string(), format!("{MANIFEST_FILE}.tmp")] {
                let p = out.join(f);
                if p.exists() {
                    std::fs::remove_file(&p).map_err(|e| Error::io(&p, e))?;
                }
            }
            for c in super::Component::ALL {
                let p = out.join(c.name());
                if p.is_dir() {
                    std::fs::remove_dir_all(&p).map_err(|e| Error::io(&p, e))?;
                }
            }
        }
    }
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))
}

/// Whether `dir` holds a bundle written before (its manifest, or the `.invalid` one a failed
/// validation leaves).
pub fn is_bundle_dir(dir: &Path) -> bool {
    dir.join(MANIFEST_FILE).is_file() || dir.join(format!("{MANIFEST_FILE}.invalid")).is_file()
}

/// Refuses an output location that equals, contains or lies inside one of `inputs` (compared
/// with symlinks resolved): writing or replacing it could destroy what the run reads.
pub fn check_out_against_inputs(out: &Path, inputs: &[(&str, &Path)]) -> Result<()> {
    let o = crate::io_limits::resolve(out)?;
    for (what, i) in inputs {
        let Ok(c) = std::fs::canonicalize(i) else { continue };
        let rel = if o == c {
            "is"
        } else if c.starts_with(&o) {
            "contains"
        } else if o.starts_with(&c) {
            "lies inside"
        } else {
            continue;
        };
        bail!(
            Input,
            "--out {} {rel} the input {what} {}: the output must be a separate directory (nothing an input holds is ever replaced)",
            out.display(),
            i.display()
        );
    }
    Ok(())
}

/// An output bundle written in a fresh temporary directory beside the target and moved into
/// place by `commit` only when complete: an interrupted or failed run leaves the target as it
/// was, and nothing is removed before the new bundle exists. Dropped without `commit`, the
/// temporary directory is removed (it holds only what this run wrote).
pub struct Staging {
    tmp: PathBuf,
    target: PathBuf,
    committed: bool,
}

impl Staging {
    /// Checks `target` against `inputs` and its current content (an existing non-empty target
    /// needs `force` and must itself be a bundle), then creates the temporary directory.
    pub fn begin(target: &Path, force: bool, inputs: &[(&str, &Path)]) -> Result<Staging> {
        let t = target.display();
        check_out_against_inputs(target, inputs)?;
        match std::fs::symlink_metadata(target) {
            Ok(m) if m.file_type().is_symlink() => {
                bail!(Input, "{t}: is a symbolic link; give the directory it points to, or a new path")
            }
            Ok(m) if !m.is_dir() => bail!(Input, "{t}: exists and is not a directory"),
            Ok(_) => {
                let non_empty = std::fs::read_dir(target).map_err(|e| Error::io(target, e))?.next().is_some();
                if non_empty && !force {
                    bail!(Input, "{t}: directory is not empty (pass --force to replace a bundle there)");
                }
                if non_empty && !is_bundle_dir(target) {
                    bail!(Input, "{t}: holds no {MANIFEST_FILE}, so it is not a bundle; refusing to replace it even with --force");
                }
            }
            Err(_) => {}
        }
        let abs = crate::io_limits::resolve(target)?;
        let (Some(parent), Some(name)) = (abs.parent(), abs.file_name()) else {
            bail!(Input, "{t}: not a usable output directory");
        };
        std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        let stamp = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
        let tmp = parent.join(format!(".{}.partial-{}-{stamp}", name.to_string_lossy(), std::process::id()));
        // create_dir (not _all): fails if the name exists, so the directory is ours alone
        std::fs::create_dir(&tmp).map_err(|e| Error::io(&tmp, e))?;
        Ok(Staging { tmp, target: abs, committed: false })
    }

    /// Where to write the bundle.
    pub fn path(&self) -> &Path {
        &self.tmp
    }

    /// Moves the finished bundle into place. An existing target is first renamed aside and
    /// removed only after the new bundle is in place (restored if the move fails).
    pub fn commit(mut self) -> Result<()> {
        let target = self.target.clone();
        let exists = std::fs::symlink_metadata(&target).is_ok();
        if exists {
            let empty = std::fs::read_dir(&target).map_err(|e| Error::io(&target, e))?.next().is_none();
            if empty {
                std::fs::remove_dir(&target).map_err(|e| Error::io(&target, e))?;
                std::fs::rename(&self.tmp, &target).map_err(|e| Error::io(&target, e))?;
            } else {
                let old = self
                    .tmp
                    .with_file_name(format!("{}.old", self.tmp.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default()));
                std::fs::rename(&target, &old).map_err(|e| Error::io(&target, e))?;
                if let Err(e) = std::fs::rename(&self.tmp, &target) {
                    let _ = std::fs::rename(&old, &target);
                    return Err(Error::io(&target, e));
                }
                std::fs::remove_dir_all(&old).map_err(|e| Error::io(&old, e))?;
            }
        } else {
            std::fs::rename(&self.tmp, &target).map_err(|e| Error::io(&target, e))?;
        }
        if let Some(p) = target.parent() {
            if let Ok(d) = std::fs::File::open(p) {
                let _ = d.sync_all();
            }
        }
        self.committed = true;
        Ok(())
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.tmp);
        }
    }
}
