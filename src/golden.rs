//! Golden files: safetensors written by the PyTorch generators under
//! `weights_tool/python/`, holding a component's inputs and expected outputs.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::bail;
use crate::error::{Error, Result};
use crate::tensor::{compare, compare_f64, ErrorStats, Tensor};
use crate::weights::WeightStore;

/// One golden file, memory-mapped.
pub struct Golden {
    pub path: PathBuf,
    store: WeightStore,
    raw: BTreeMap<String, (String, Vec<usize>, Vec<u8>)>,
}

impl Golden {
    pub fn open(path: &Path) -> Result<Golden> {
        let bytes = crate::io_limits::read_bounded(path, crate::io_limits::MAX_ARRAY_FILE_BYTES, "golden file")?;
        Self::from_bytes(&bytes, path)
    }

    /// Parses golden file bytes; `path` names them in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Golden> {
        let st = safetensors::SafeTensors::deserialize(bytes)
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

    /// A floating tensor as f64 values: F64 exactly (the float64 references), f32/f16/bf16 widened.
    pub fn f64s(&self, name: &str) -> Result<(Vec<usize>, Vec<f64>)> {
        let (dt, shape, b) = self.entry(name)?;
        if dt == "F64" {
            return Ok((shape.clone(), b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect()));
        }
        Ok((shape.clone(), self.f32(name)?.f32()?.iter().map(|&x| x as f64).collect()))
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
    /// NaN/Inf in the output or in the golden: the row fails whatever the error.
    pub non_finite: Option<String>,
    /// Rows against a float64 reference: PyTorch's own f32 error against the same reference.
    /// Such a row passes when it is within `BASELINE_FACTOR` times that error (max_rel and
    /// √nmse), whatever the report's tolerance.
    pub baseline: Option<ErrorStats>,
}

/// How far a backend may be from a float64 reference, in multiples of PyTorch f32's own error.
pub const BASELINE_FACTOR: f64 = 2.0;

impl Row {
    pub fn ok(&self, tol: f64) -> bool {
        if self.non_finite.is_some() || self.stats.non_finite {
            return false;
        }
        match &self.baseline {
            Some(b) => self.stats.max_rel <= BASELINE_FACTOR * b.max_rel && self.stats.nmse <= BASELINE_FACTOR.powi(2) * b.nmse,
            None => self.stats.max_rel <= tol,
        }
    }

    /// This row's error in multiples of PyTorch f32's (max_rel, √nmse), for rows with a baseline.
    pub fn vs_baseline(&self) -> Option<(f64, f64)> {
        self.baseline.map(|b| (self.stats.max_rel / b.max_rel, (self.stats.nmse / b.nmse).sqrt()))
    }
}

/// Where `v` holds NaN/Inf: (count, first index, first value).
fn non_finite(v: &[f32]) -> Option<(usize, usize, f32)> {
    let first = v.iter().position(|x| !x.is_finite())?;
    Some((v.iter().filter(|x| !x.is_finite()).count(), first, v[first]))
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

    /// Compares output tensor `got` with golden tensor `want`: shapes must be equal.
    pub fn compare(&mut self, output: &str, got: &Tensor, want: &Tensor) -> Result<()> {
        self.compare_flat(output, got.f32()?, &got.shape, want)
    }

    /// Compares `got` (of shape `got_shape`) with golden tensor `want`: the shapes must be
    /// equal — the same element count in another shape is an error, not a pass. NaN/Inf on
    /// either side fails the row with a message saying which side and where.
    pub fn compare_flat(&mut self, output: &str, got: &[f32], got_shape: &[usize], want: &Tensor) -> Result<()> {
        let w = want.f32()?;
        if got_shape != want.shape.as_slice() {
            bail!(Shape, "output {output}: shape {got_shape:?}, golden has {:?}", want.shape);
        }
        if got.len() != w.len() {
            bail!(Shape, "output {output}: {} values for shape {got_shape:?}", got.len());
        }
        let mut why = vec![];
        if let Some((n, i, x)) = non_finite(w) {
            why.push(format!("the golden has {n} non-finite value(s), the first ({x}) at flat index {i}: a broken golden file"));
        }
        if let Some((n, i, x)) = non_finite(got) {
            why.push(format!("the output has {n} non-finite value(s), the first ({x}) at flat index {i}"));
        }
        let stats =
            if why.is_empty() { compare(got, w) } else { ErrorStats { max_rel: f64::INFINITY, nmse: f64::INFINITY, non_finite: true } };
        self.rows.push(Row { output: output.into(), stats, non_finite: (!why.is_empty()).then(|| why.join("; ")), baseline: None });
        Ok(())
    }

    /// Compares `got` with a float64 reference `want` (shape `want_shape`), next to PyTorch's
    /// f32 output `torch_f32` against the same reference: the row holds within
    /// `BASELINE_FACTOR`× PyTorch's error (see `Row::baseline`). A non-finite value anywhere
    /// fails the row.
    pub fn compare_vs_f64(
        &mut self,
        output: &str,
        got: &[f32],
        got_shape: &[usize],
        want: &[f64],
        want_shape: &[usize],
        torch_f32: &[f32],
    ) -> Result<()> {
        if got_shape != want_shape {
            bail!(Shape, "output {output}: shape {got_shape:?}, golden has {want_shape:?}");
        }
        if got.len() != want.len() || torch_f32.len() != want.len() {
            bail!(Shape, "output {output}: {} values, PyTorch's f32 {}, the float64 reference {}", got.len(), torch_f32.len(), want.len());
        }
        let mut why = vec![];
        if let Some(i) = want.iter().position(|x| !x.is_finite()) {
            why.push(format!("the float64 reference has a non-finite value ({}) at flat index {i}: a broken golden file", want[i]));
        }
        if let Some((n, i, x)) = non_finite(torch_f32) {
            why.push(format!("PyTorch's f32 output has {n} non-finite value(s), the first ({x}) at flat index {i}"));
        }
        if let Some((n, i, x)) = non_finite(got) {
            why.push(format!("the output has {n} non-finite value(s), the first ({x}) at flat index {i}"));
        }
        let (stats, baseline) = (compare_f64(got, want), compare_f64(torch_f32, want));
        if why.is_empty() && !(baseline.max_rel > 0.0 && baseline.nmse > 0.0) {
            why.push("PyTorch's f32 output equals the float64 reference exactly: not an f32 forward".into());
        }
        self.rows.push(Row {
            output: output.into(),
            stats,
            non_finite: (!why.is_empty()).then(|| why.join("; ")),
            baseline: Some(baseline),
        });
        Ok(())
    }

    pub fn max_rel(&self) -> f64 {
        self.rows.iter().map(|r| r.stats.max_rel).fold(0.0, f64::max)
    }

    pub fn passed(&self) -> bool {
        !self.rows.is_empty() && self.rows.iter().all(|r| r.ok(self.tol))
    }

    /// Why the report failed, one clause per failing output (empty when it passed).
    pub fn failure_summary(&self) -> String {
        if self.rows.is_empty() {
            return format!("{}: no output was compared", self.component);
        }
        let bad: Vec<String> = self
            .rows
            .iter()
            .filter(|r| !r.ok(self.tol))
            .map(|r| match &r.non_finite {
                Some(why) => format!("{}: {why}", r.output),
                None => match (r.baseline, r.vs_baseline()) {
                    (Some(b), Some((xm, xn))) => format!(
                        "{}: max_rel {:.3e} / nmse {:.3e} are {xm:.2}× / {xn:.2}× PyTorch f32's ({:.3e} / {:.3e}) against the float64 \
                         reference, above {BASELINE_FACTOR}×",
                        r.output, r.stats.max_rel, r.stats.nmse, b.max_rel, b.nmse
                    ),
                    _ => format!("{}: max relative error {:.3e} above tolerance {:.0e}", r.output, r.stats.max_rel, self.tol),
                },
            })
            .collect();
        format!("{}: {}", self.component, bad.join("; "))
    }

    pub fn print(&self) {
        println!("{} on {} (tolerance {:.0e} max-norm relative)", self.component, self.backend, self.tol);
        for r in &self.rows {
            let verdict = match &r.non_finite {
                Some(why) => format!("FAIL ({why})"),
                None if r.ok(self.tol) => "ok".to_string(),
                None => "FAIL".to_string(),
            };
            println!("  {:<28} max_rel {:.3e}  nmse {:.3e}  {verdict}", r.output, r.stats.max_rel, r.stats.nmse);
            if let (Some(b), Some((xm, xn))) = (r.baseline, r.vs_baseline()) {
                println!(
                    "  {:<28} max_rel {:.3e}  nmse {:.3e}  (this backend: {xm:.2}× / {xn:.2}× of it; bound {BASELINE_FACTOR}×)",
                    "  pytorch f32 vs float64", b.max_rel, b.nmse
                );
            }
        }
        println!("{}", if self.passed() { "PASS" } else { "FAIL" });
    }
}
