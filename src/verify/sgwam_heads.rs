//! `sgwam verify --component sgwam_heads`: the resamplers and the fusion on a golden's
//! `image_states` / `query_states` (kernels_tests/golden/sgwam/resampler_fusion).
//! Compares F_tg, F_spa, Z, each resampler layer's state, and the host PE table.

use std::path::Path;

use crate::backend::Backend;
use crate::error::Result;
use crate::golden::{Golden, Report};
use crate::graph::GraphBuilder;
use crate::model::heads::config::HeadsConfig;
use crate::model::heads::{fusion, heads};
use crate::tensor::DType;
use crate::tensor::Tensors;
use crate::weights::WeightStore;

/// `checkpoint`: a directory with `config.json` and the `sgwam.*` weights; `golden`: the
/// golden file (or its directory, then `golden.safetensors` in it).
pub fn verify(checkpoint: &Path, golden: &Path, backend: &dyn Backend, tol: f64) -> Result<Report> {
    let cfg = HeadsConfig::from_file(checkpoint)?;
    let mut weights = WeightStore::new();
    weights.load_dir(checkpoint)?;
    let gpath = if golden.is_dir() { golden.join("golden.safetensors") } else { golden.to_path_buf() };
    let g = Golden::open(&gpath)?;
    let e = g.f32("image_states")?;
    let q = g.f32("query_states")?;
    let mut b = GraphBuilder::new(&weights);
    let ev = b.input("image_states", &e.shape, DType::F32);
    let qv = b.input("query_states", &q.shape, DType::F32);
    let h = heads(&mut b, &cfg, ev, qv)?;
    b.output("F_tg", h.f_tg);
    b.output("F_spa", h.f_spa);
    b.output("Z", h.z);
    for (n, v) in &h.layer_states {
        b.output(n, *v);
    }
    let graph = b.finish();
    let mut inputs = Tensors::new();
    inputs.insert("image_states".into(), e);
    inputs.insert("query_states".into(), q);
    let out = backend.compile(&graph, &weights)?.run(&inputs)?;
    let mut report = Report::new("sgwam_heads", &backend.name(), tol);
    let mut names = vec!["F_tg".to_string(), "F_spa".to_string(), "Z".to_string()];
    names.extend(h.layer_states.iter().map(|(n, _)| n.clone()));
    for n in &names {
        let want = g.f32(n)?;
        report.compare(n, &out[n], &want)?;
    }
    let k = g.shape("F_tg")?.get(1).copied().unwrap_or(cfg.num_keyframes);
    let pe = fusion::fusion_pe(k, cfg.grid[0], cfg.grid[1], cfg.video_width, cfg.pe_theta);
    report.compare_flat("fusion_pe", &pe, &[pe.len() / cfg.video_width.max(1), cfg.video_width], &g.f32("fusion_pe")?)?;
    Ok(report)
}
