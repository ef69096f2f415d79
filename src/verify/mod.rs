//! `sgwam verify`: runs one component on a golden file's inputs and reports
//! the error of each output. One file per component; each exposes
//! `verify(checkpoint, golden, backend) -> Report`.

pub mod t5;

use std::path::Path;

use crate::backend::Backend;
use crate::bail;
use crate::error::Result;
use crate::golden::Report;

/// Components `sgwam verify --component` accepts.
pub const COMPONENTS: &[&str] = &["t5"];

/// The default tolerance for a backend: cpu ≤ 1e-4, wgpu ≤ 1e-3 (max-norm relative).
pub fn default_tol(backend_name: &str) -> f64 {
    if backend_name.starts_with("cpu") {
        1e-4
    } else {
        1e-3
    }
}

pub fn verify(component: &str, checkpoint: &Path, golden: &Path, backend: &dyn Backend, tol: Option<f64>) -> Result<Report> {
    let tol = tol.unwrap_or_else(|| default_tol(&backend.name()));
    let _ = (checkpoint, golden, tol);
    match component {
        "t5" => t5::verify(checkpoint, golden, backend, tol),
        _ => bail!(Input, "unknown component {component:?}; known: {}", COMPONENTS.join(", ")),
    }
}
