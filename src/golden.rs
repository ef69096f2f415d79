//! Golden files: safetensors written by the PyTorch generators under
//! `weights_tool/python/`, holding a component's inputs and expected outputs.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::bail;
use crate::error::{Error, Result};
use crate::tensor::{compare, ErrorStats, Tensor};
use crate::weights::WeightStore;

/// One golden file, memory-mapped.
pub struct Golden {
    pub path: PathBuf,
    store: WeightStore,
    raw: BTreeMap<String, (String, Vec<usize>, Vec<u8>)>,
}

impl Golden {
    pub fn open(path: &Path) -> Result<Golden> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let st = safetensors::SafeTensors::deserialize(&bytes)
            .map_err(|e| Error::Input(format!("{}: not a valid safetensors golden file: {e}", path.display())))?;
        let mut raw = BTreeMap::new();
        let mut store = WeightStore::new();
        for (name, v) in st.tensors() {
            let dt = format!("{:?}", v.dtype());
            match v.dtype() {
                safetensors::Dtype::F32 | safetensors::Dtype::BF16 | safetensors::Dtype::F16 => {
                    let d = match v.dtype() {
                        safetensors::Dtype::F32 => crate::tensor::DType::F32,
                        safetensors::Dtype::F16 => crate::tensor::DType::F16,
                        _ => crate::tensor::DType::BF16,
                    };
                    store.insert_bytes(&name, d, v.shape(), v.data().to_vec());
                }
                _ => {}
            }
            raw.insert(name.to_string(), (dt, v.shape().to_vec(), v.data().to_vec()));
        }
        Ok(Golden { path: path.to_path_buf(), store, raw })
    }

    pub fn has(&self, name: &str) -> bool {
        self.raw.contains_key(name)
    }

    pub fn names(&self) -> impl Iterator<Item = &String> {
        self.raw.keys()
    }

    pub fn shape(&self, name: &str) -> Result<Vec<usize>> {
        Ok(self.entry(name)?.1.clone())
    }

    fn entry(&self, name: &str) -> Result<&(String, Vec<usize>, Vec<u8>)> {
        self.raw.get(name).ok_or_else(|| Error::Input(format!("{}: golden tensor {name} is missing", self.path.display())))
    }

    /// A floating tensor (f32, or f16/bf16 widened).
    pub fn f32(&self, name: &str) -> Result<Tensor> {
        let (dt, shape, _) = self.entry(name)?;
        if !self.store.contains(name) {
            bail!(Input, "{}: golden tensor {name} is {dt}, expected a float", self.path.display());
        }
        Tensor::new(shape, self.store.get(name)?.to_f32()?)
    }

    /// An integer tensor (i64/i32/u8/bool) as i64 values.
    pub fn ints(&self, name: &str) -> Result<(Vec<usize>, Vec<i64>)> {
        let (dt, shape, b) = self.entry(name)?;
        let v: Vec<i64> = match dt.as_str() {
            "I64" => b.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap())).collect(),
            "I32" => b.chunks_exact(4).map(|c| i32::from_le_bytes(c.try_into().unwrap()) as i64).collect(),
            "U8" | "BOOL" => b.iter().map(|&x| x as i64).collect(),
            _ => bail!(Input, "{}: golden tensor {name} is {dt}, expected an integer tensor", self.path.display()),
        };
        Ok((shape.clone(), v))
    }

    /// An integer tensor as i32 ids (range-checked).
    pub fn ids(&self, name: &str) -> Result<Tensor> {
        let (shape, v) = self.ints(name)?;
        let mut out = Vec::with_capacity(v.len());
        for x in v {
            if x < i32::MIN as i64 || x > i32::MAX as i64 {
                bail!(Input, "{}: {name} value {x} does not fit i32", self.path.display());
            }
            out.push(x as i32);
        }
        Tensor::new_i32(&shape, out)
    }

    /// A scalar integer (shape [] or [1]).
    pub fn scalar_int(&self, name: &str) -> Result<i64> {
        let (_, v) = self.ints(name)?;
        v.first().copied().ok_or_else(|| Error::Input(format!("{}: {name} is empty", self.path.display())))
    }
}

/// The comparison of one output against its golden.
#[derive(Clone, Debug)]
pub struct Row {
    pub output: String,
    pub stats: ErrorStats,
}

/// `sgwam verify`'s result: each output's error against a tolerance.
#[derive(Clone, Debug)]
pub struct Report {
    pub component: String,
    pub backend: String,
    pub tol: f64,
    pub rows: Vec<Row>,
}

impl Report {
    pub fn new(component: &str, backend: &str, tol: f64) -> Self {
        Report { component: component.into(), backend: backend.into(), tol, rows: vec![] }
    }
    /// Compares `got` with golden tensor `name`; shapes must match in element count.
    pub fn compare(&mut self, output: &str, got: &[f32], want: &Tensor) -> Result<()> {
        let w = want.f32()?;
        if got.len() != w.len() {
            bail!(Shape, "output {output}: {} values, golden has {} ({:?})", got.len(), w.len(), want.shape);
        }
        self.rows.push(Row { output: output.into(), stats: compare(got, w) });
        Ok(())
    }
    pub fn max_rel(&self) -> f64 {
        self.rows.iter().map(|r| r.stats.max_rel).fold(0.0, f64::max)
    }
    pub fn passed(&self) -> bool {
        !self.rows.is_empty() && self.rows.iter().all(|r| !r.stats.non_finite && r.stats.max_rel <= self.tol)
    }
    pub fn print(&self) {
        println!("{} on {} (tolerance {:.0e} max-norm relative)", self.component, self.backend, self.tol);
        for r in &self.rows {
            let ok = !r.stats.non_finite && r.stats.max_rel <= self.tol;
            println!("  {:<28} max_rel {:.3e}  nmse {:.3e}  {}", r.output, r.stats.max_rel, r.stats.nmse, if ok { "ok" } else { "FAIL" });
        }
        println!("{}", if self.passed() { "PASS" } else { "FAIL" });
    }
}
