//! Weights: named tensors in their storage dtype (f32, f16 or bf16), memory-
//! mapped from safetensors or generated in memory. Kernels unpack 16-bit
//! weights themselves, so nothing is widened on the host unless asked.

use std::collections::BTreeMap;
use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex, OnceLock};

use crate::bail;
use crate::error::{Error, Result};
use crate::tensor::{numel, DType};

#[derive(Clone)]
enum Source {
    Mapped {
        map: Arc<memmap2::Mmap>,
        start: usize,
        end: usize,
    },
    Owned(Arc<Vec<u8>>),
    /// Shape and dtype only: enough to build (and check) a graph, not to run it.
    Meta,
    /// The rows of `parts` stacked (`WeightStore::rows_of`), joined on the first read of the
    /// bytes: a device backend that already holds the joined weight never builds it.
    Rows {
        parts: Vec<Weight>,
        joined: Arc<OnceLock<Vec<u8>>>,
    },
}

/// Process-unique id per inserted tensor, so device caches never confuse
/// two stores that use the same names.
static NEXT_UID: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
fn next_uid() -> u64 {
    NEXT_UID.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
}

#[derive(Clone)]
pub struct Weight {
    pub uid: u64,
    pub dtype: DType,
    pub shape: Vec<usize>,
    /// Where the tensor came from (file name), for error messages.
    pub origin: String,
    src: Source,
}

impl std::fmt::Debug for Weight {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Weight({} {:?} from {})", self.dtype.name(), self.shape, self.origin)
    }
}

impl Weight {
    pub fn numel(&self) -> usize {
        numel(&self.shape)
    }
    pub fn nbytes(&self) -> usize {
        self.numel() * self.dtype.size()
    }
    pub fn bytes(&self) -> Result<&[u8]> {
        match &self.src {
            Source::Mapped { map, start, end } => Ok(&map[*start..*end]),
            Source::Owned(v) => Ok(v),
            Source::Meta => bail!(Weights, "weight from {} has no data (shape-only store)", self.origin),
            Source::Rows { parts, joined } => {
                if let Some(p) = parts.iter().find(|p| !p.has_data()) {
                    bail!(Weights, "weight from {} has no data (shape-only store)", p.origin);
                }
                // Mapped and owned parts' bytes never fail (checked above).
                Ok(joined.get_or_init(|| parts.iter().flat_map(|p| p.bytes().unwrap_or_default().iter().copied()).collect()))
            }
        }
    }
    /// Drops this tensor's resident pages of a mapped file (after its device copy is made), so
    /// the host does not hold a second copy of uploaded weights; a later read faults them back
    /// in from the file (a joined weight's: its parts'). Owned and shape-only tensors are left
    /// as they are.
    pub fn release_host_pages(&self) {
        if let Source::Rows { parts, .. } = &self.src {
            parts.iter().for_each(Weight::release_host_pages);
        }
        if let Source::Mapped { map, start, end } = &self.src {
            // Whole pages inside the tensor only (its neighbours may still be in use), at 64 KiB
            // so that every page size the kernel may use divides it; a misaligned range would
            // only make madvise refuse.
            let page = 64 << 10;
            let (a, b) = (start.next_multiple_of(page), end / page * page);
            if b > a {
                // SAFETY: DONTNEED on a read-only file mapping only drops resident pages; later
                // reads fault them back in from the file.
                unsafe {
                    let _ = map.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, a, b - a);
                }
            }
        }
    }
    pub fn has_data(&self) -> bool {
        match &self.src {
            Source::Meta => false,
            Source::Rows { parts, .. } => parts.iter().all(Weight::has_data),
            _ => true,
        }
    }
    /// Widened to f32 (host copy).
    pub fn to_f32(&self) -> Result<Vec<f32>> {
        let b = self.bytes()?;
        Ok(match self.dtype {
            DType::F32 => b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
            DType::F16 => b.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
            DType::BF16 => b.chunks_exact(2).map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
            DType::I32 => b.chunks_exact(4).map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f32).collect(),
        })
    }
}

/// The uids of joined weights (`WeightStore::rows_of`) by their parts' uids, and back.
#[derive(Default)]
struct Joined {
    by_parts: HashMap<Vec<u64>, u64>,
    parts: HashMap<u64, Vec<u64>>,
}
static JOINED: OnceLock<Mutex<Joined>> = OnceLock::new();

fn joined_uid(parts: Vec<u64>) -> u64 {
    let mut j = JOINED.get_or_init(Default::default).lock().unwrap_or_else(|e| e.into_inner());
    if let Some(&uid) = j.by_parts.get(&parts) {
        return uid;
    }
    let uid = next_uid();
    j.parts.insert(uid, parts.clone());
    j.by_parts.insert(parts, uid);
    uid
}

/// The uids of the parts a joined weight of uid `uid` was stacked from (None for any other
/// uid): so a memory report counts a joined device copy with its parts' component.
pub fn joined_parts(uid: u64) -> Option<Vec<u64>> {
    JOINED.get()?.lock().unwrap_or_else(|e| e.into_inner()).parts.get(&uid).cloned()
}

/// Every weight a model may reference, by name.
#[derive(Clone, Default)]
pub struct WeightStore {
    map: BTreeMap<String, Weight>,
}

impl WeightStore {
    pub fn new() -> Self {
        Self::default()
    }

    /// Memory-maps one safetensors file and adds all its tensors (names kept as in the file).
    pub fn load_safetensors(&mut self, path: &Path) -> Result<usize> {
        self.load_safetensors_prefixed(path, "")
    }

    /// As `load_safetensors`, with `prefix` prepended to every name.
    pub fn load_safetensors_prefixed(&mut self, path: &Path, prefix: &str) -> Result<usize> {
        let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        // SAFETY: the map is read-only; a file truncated underneath us is the
        // usual mmap caveat, and safetensors validates offsets against its length.
        let map = Arc::new(unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::io(path, e))?);
        let st = safetensors::SafeTensors::deserialize(&map)
            .map_err(|e| Error::Weights(format!("{}: not a valid safetensors file: {e}", path.display())))?;
        let base = map.as_ptr() as usize;
        let origin = path.file_name().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
        let mut n = 0;
        for (name, view) in st.tensors() {
            let dtype = match view.dtype() {
                safetensors::Dtype::F32 => DType::F32,
                safetensors::Dtype::F16 => DType::F16,
                safetensors::Dtype::BF16 => DType::BF16,
                safetensors::Dtype::I32 => DType::I32,
                other => bail!(Weights, "{}: tensor {name} has unsupported dtype {other:?}", path.display()),
            };
            let start = view.data().as_ptr() as usize - base;
            let end = start + view.data().len();
            self.map.insert(
                format!("{prefix}{name}"),
                Weight {
                    uid: next_uid(),
                    dtype,
                    shape: view.shape().to_vec(),
                    origin: origin.clone(),
                    src: Source::Mapped { map: map.clone(), start, end },
                },
            );
            n += 1;
        }
        Ok(n)
    }

    /// Loads a checkpoint directory as published upstream: `model.safetensors`,
    /// or shards listed in `*.safetensors.index.json`, or every `*.safetensors` file.
    pub fn load_dir(&mut self, dir: &Path) -> Result<usize> {
        let mut n = 0;
        let rd = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
        let mut index = None;
        let mut files = vec![];
        for e in rd {
            let p = e.map_err(|e| Error::io(dir, e))?.path();
            let name = p.file_name().unwrap_or_default().to_string_lossy().to_string();
            if name.ends_with(".safetensors.index.json") {
                index = Some(p);
            } else if name.ends_with(".safetensors") && name != "golden.safetensors" {
                files.push(p);
            }
        }
        if let Some(ix) = index {
            let text = std::fs::read_to_string(&ix).map_err(|e| Error::io(&ix, e))?;
            let v: serde_json::Value =
                serde_json::from_str(&text).map_err(|e| Error::Weights(format!("{}: invalid JSON: {e}", ix.display())))?;
            let wm = v
                .get("weight_map")
                .and_then(|m| m.as_object())
                .ok_or_else(|| Error::Weights(format!("{}: no weight_map", ix.display())))?;
            let mut shards: Vec<String> = wm.values().filter_map(|s| s.as_str().map(String::from)).collect();
            shards.sort();
            shards.dedup();
            for s in &shards {
                let p = dir.join(s);
                if !p.exists() {
                    bail!(Weights, "{}: shard {s} listed in the index is missing", dir.display());
                }
                n += self.load_safetensors(&p)?;
            }
            for name in wm.keys() {
                if !self.map.contains_key(name) {
                    bail!(Weights, "{}: tensor {name} is listed in the index but in no shard", dir.display());
                }
            }
        } else {
            if files.is_empty() {
                bail!(Weights, "{}: no .safetensors file", dir.display());
            }
            files.sort();
            for p in files {
                n += self.load_safetensors(&p)?;
            }
        }
        Ok(n)
    }

    pub fn insert_f32(&mut self, name: &str, shape: &[usize], data: Vec<f32>) {
        assert_eq!(numel(shape), data.len(), "insert_f32 {name}: shape/data mismatch");
        let bytes: Vec<u8> = bytemuck::cast_slice(&data).to_vec();
        self.insert_bytes(name, DType::F32, shape, bytes);
    }

    /// Stores f32 values converted to a 16-bit dtype (or kept f32).
    pub fn insert_as(&mut self, name: &str, dtype: DType, shape: &[usize], data: &[f32]) {
        let bytes: Vec<u8> = match dtype {
            DType::F32 => bytemuck::cast_slice(data).to_vec(),
            DType::F16 => data.iter().flat_map(|&x| half::f16::from_f32(x).to_le_bytes()).collect(),
            DType::BF16 => data.iter().flat_map(|&x| half::bf16::from_f32(x).to_le_bytes()).collect(),
            DType::I32 => data.iter().flat_map(|&x| (x as i32).to_le_bytes()).collect(),
        };
        self.insert_bytes(name, dtype, shape, bytes);
    }

    pub fn insert_bytes(&mut self, name: &str, dtype: DType, shape: &[usize], bytes: Vec<u8>) {
        assert_eq!(numel(shape) * dtype.size(), bytes.len(), "insert_bytes {name}: size mismatch");
        self.map.insert(
            name.to_string(),
            Weight { uid: next_uid(), dtype, shape: shape.to_vec(), origin: "memory".into(), src: Source::Owned(Arc::new(bytes)) },
        );
    }

    /// A shape-only entry (for building graphs of models too large to hold here).
    pub fn insert_meta(&mut self, name: &str, dtype: DType, shape: &[usize]) {
        self.map
            .insert(name.to_string(), Weight { uid: next_uid(), dtype, shape: shape.to_vec(), origin: "meta".into(), src: Source::Meta });
    }

    pub fn get(&self, name: &str) -> Result<&Weight> {
        self.map.get(name).ok_or_else(|| Error::Weights(format!("missing tensor {name}")))
    }

    /// Weight `name`, or where `parts` are given the rows of those weights stacked (`rows_of`):
    /// how the backends read a graph's weight node.
    pub fn resolve(&self, name: &str, parts: &[String]) -> Result<Weight> {
        if parts.is_empty() {
            return self.get(name).cloned();
        }
        self.rows_of(parts)
    }

    /// The rows of weights `names` stacked along the first axis, as one weight: the matrices of
    /// linears over the same x, joined into one linear over their output features side by
    /// side (their biases likewise). The parts must share their dtype and later dims. The
    /// bytes are joined on first read; the uid is the same for the same parts, so a device
    /// cache keeps one copy of the joined weight.
    pub fn rows_of(&self, names: &[String]) -> Result<Weight> {
        let parts: Vec<Weight> = names.iter().map(|n| self.get(n).cloned()).collect::<Result<_>>()?;
        let Some(first) = parts.first() else { bail!(Weights, "a joined weight of no parts") };
        let mut shape = first.shape.clone();
        if shape.is_empty() {
            bail!(Weights, "tensor {} (from {}) is a scalar: its rows cannot be joined", names[0], first.origin);
        }
        shape[0] = 0;
        for (n, w) in names.iter().zip(&parts) {
            if w.dtype != first.dtype || w.shape.len() != first.shape.len() || w.shape[1..] != first.shape[1..] {
                bail!(
                    Weights,
                    "tensor {n} (from {}) is {} {:?}, but {} is {} {:?}: their rows cannot be joined",
                    w.origin,
                    w.dtype.name(),
                    w.shape,
                    names[0],
                    first.dtype.name(),
                    first.shape
                );
            }
            shape[0] += w.shape[0];
        }
        let uid = joined_uid(parts.iter().map(|w| w.uid).collect());
        let origin = format!("{} joined", first.origin);
        Ok(Weight { uid, dtype: first.dtype, shape, origin, src: Source::Rows { parts, joined: Arc::new(OnceLock::new()) } })
    }

    /// The weight, checked against the shape the model expects.
    pub fn get_shaped(&self, name: &str, shape: &[usize]) -> Result<&Weight> {
        let w = self.get(name)?;
        if w.shape != shape {
            bail!(Weights, "tensor {name} (from {}) has shape {:?}, expected {shape:?}", w.origin, w.shape);
        }
        Ok(w)
    }

    /// Adds every tensor of `other` (shared, not copied); names already here are kept.
    pub fn merge_from(&mut self, other: &WeightStore) {
        for (k, w) in &other.map {
            self.map.entry(k.clone()).or_insert_with(|| w.clone());
        }
    }

    pub fn contains(&self, name: &str) -> bool {
        self.map.contains_key(name)
    }
    pub fn names(&self) -> impl Iterator<Item = &String> {
        self.map.keys()
    }
    pub fn iter(&self) -> impl Iterator<Item = (&String, &Weight)> {
        self.map.iter()
    }
    pub fn len(&self) -> usize {
        self.map.len()
    }
    /// Bytes of all tensors as stored (on disk, for a bundle's).
    pub fn nbytes(&self) -> u64 {
        self.map.values().map(|w| w.nbytes() as u64).sum()
    }
    pub fn is_empty(&self) -> bool {
        self.map.is_empty()
    }

    /// Fails naming the first tensor that holds NaN or Inf.
    pub fn check_finite(&self) -> Result<()> {
        for (name, w) in &self.map {
            if !w.has_data() || w.dtype == DType::I32 {
                continue;
            }
            if let Some(i) = w.to_f32()?.iter().position(|x| !x.is_finite()) {
                bail!(NonFinite, "weight {name} (from {}) has a non-finite value at flat index {i}", w.origin);
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Stacked rows: the parts' bytes in order, the summed first dim, one uid for the same parts
    /// (so device caches keep one copy) and another for others; parts that differ in dtype or
    /// later dims are refused naming both tensors.
    #[test]
    fn rows_of_stacks_parts_in_order_with_one_uid_per_parts() {
        let mut ws = WeightStore::new();
        let (a, b): (Vec<f32>, Vec<f32>) = ((0..6).map(|i| i as f32 * 0.25 - 1.0).collect(), (0..9).map(|i| 3.0 - i as f32).collect());
        ws.insert_as("q.weight", DType::BF16, &[2, 3], &a);
        ws.insert_as("k.weight", DType::BF16, &[3, 3], &b);
        ws.insert_as("h.weight", DType::F16, &[3, 3], &b);
        ws.insert_as("w.weight", DType::BF16, &[2, 4], &[0.5; 8]);
        let names = |n: &[&str]| n.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let j = ws.rows_of(&names(&["q.weight", "k.weight"])).unwrap();
        assert_eq!((j.shape.clone(), j.dtype), (vec![5, 3], DType::BF16));
        // (Quarters and integers: exact in bf16.)
        assert_eq!(j.to_f32().unwrap(), a.iter().chain(&b).copied().collect::<Vec<_>>());
        assert_eq!(j.uid, ws.rows_of(&names(&["q.weight", "k.weight"])).unwrap().uid, "the same parts, the same uid");
        assert_ne!(j.uid, ws.rows_of(&names(&["k.weight", "q.weight"])).unwrap().uid, "other parts, another uid");
        for bad in [["q.weight", "h.weight"], ["q.weight", "w.weight"]] {
            let e = ws.rows_of(&names(&bad)).unwrap_err().to_string();
            assert!(e.contains(bad[1]) && e.contains("q.weight"), "{e}");
        }
        assert!(ws.rows_of(&names(&["q.weight", "missing.weight"])).unwrap_err().to_string().contains("missing.weight"));
        assert_eq!(ws.resolve("q.weight", &[]).unwrap().uid, ws.get("q.weight").unwrap().uid);
    }
}
