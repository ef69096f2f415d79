//! `sgwam verify`: runs one component on a golden file's inputs and reports
//! the error of each output. One file per component; each exposes
//! `verify(checkpoint, golden, backend) -> Report`.

pub mod ltx_transformer;
pub mod ltx_vae;
pub mod qwen3_5;
pub mod sgwam_heads;
pub mod sgwam_wam;
pub mod t5;

use std::path::Path;

use crate::backend::{Backend, BackendKind};
use crate::bail;
use crate::error::Result;
use crate::golden::Report;

/// Components `sgwam verify --component` accepts.
pub const COMPONENTS: &[&str] = &["qwen3_5", "ltx_transformer", "sgwam_wam", "t5", "sgwam_heads", "ltx_vae_encoder", "ltx_vae_decoder"];

/// The default tolerance for a backend: cpu ≤ 1e-4, wgpu ≤ 1e-3 (max-norm relative).
pub fn default_tol(kind: BackendKind) -> f64 {
    match kind {
        BackendKind::Cpu => 1e-4,
        BackendKind::Wgpu => 1e-3,
    }
}

pub fn verify(component: &str, checkpoint: &Path, golden: &Path, backend: &dyn Backend, tol: Option<f64>) -> Result<Report> {
    let tol = tol.unwrap_or_else(|| default_tol(backend.kind()));
    if !(tol.is_finite() && tol > 0.0 && tol < 1.0) {
        bail!(Input, "--tol {tol}: the max-norm relative tolerance must be a number in (0, 1), e.g. 1e-3");
    }
    match component {
        "qwen3_5" => qwen3_5::verify(checkpoint, golden, backend, tol),
        "ltx_transformer" => ltx_transformer::verify(checkpoint, golden, backend, tol),
        "sgwam_wam" => sgwam_wam::verify(checkpoint, golden, backend, tol),
        "t5" => t5::verify(checkpoint, golden, backend, tol),
        "sgwam_heads" => sgwam_heads::verify(checkpoint, golden, backend, tol),
        "ltx_vae_encoder" => ltx_vae::verify_encoder(checkpoint, golden, backend, tol),
        "ltx_vae_decoder" => ltx_vae::verify_decoder(checkpoint, golden, backend, tol),
        _ => bail!(Input, "unknown component {component:?}; known: {}", COMPONENTS.join(", ")),
    }
}
