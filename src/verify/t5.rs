//! `sgwam verify --component t5`: the T5 encoder on a golden's `input_ids`
//! (with its `attention_mask` inside T5 iff the golden's `used_mask` = 1),
//! compared with `last_hidden_state`; the host-side relative position buckets
//! are compared with `relative_position_bucket` when the golden has them. A golden
//! with `last_hidden_state_f64` (a float64 forward, `gen_t5.py --f64-reference`)
//! adds a row against it, printed next to PyTorch f32's own error against it: that
//! row holds within `golden::BASELINE_FACTOR`× PyTorch's error.

use std::path::Path;

use crate::backend::Backend;
use crate::bail;
use crate::error::{Error, Result};
use crate::golden::{Golden, Report};
use crate::graph::GraphBuilder;
use crate::model::t5::{self, T5Config};
use crate::weights::WeightStore;

pub fn verify(checkpoint: &Path, golden: &Path, backend: &dyn Backend, tol: f64) -> Result<Report> {
    let mut cfg = T5Config::from_file(&checkpoint.join("config.json"))?;
    let mut weights = WeightStore::new();
    weights.load_dir(checkpoint)?;
    let g = Golden::open(golden)?;
    let ids = g.ids("input_ids")?;
    if ids.shape.len() != 2 {
        bail!(Input, "{}: input_ids has shape {:?}, expected [B, L]", golden.display(), ids.shape);
    }
    let (bn, l) = (ids.shape[0], ids.shape[1]);
    cfg.mask_in_encoder = g.scalar_int("used_mask")? != 0;
    let (ms, mask) = g.ints("attention_mask")?;
    if ms != ids.shape {
        bail!(Input, "{}: attention_mask {ms:?} vs input_ids {:?}", golden.display(), ids.shape);
    }
    let mask: Vec<f32> = mask.iter().map(|&m| if m != 0 { 1.0 } else { 0.0 }).collect();
    let graph = {
        let mut b = GraphBuilder::new(&weights);
        t5::build_graph(&mut b, &cfg, bn, l)?;
        b.finish()
    };
    let inputs = t5::graph_inputs(&cfg, bn, ids.i32()?, &mask)?;
    let mut report = Report::new(if cfg.mask_in_encoder { "t5 (mask inside T5)" } else { "t5 (no mask inside T5)" }, &backend.name(), tol);
    if g.has("relative_position_bucket") {
        let (shape, want) = g.ints("relative_position_bucket")?;
        let want: Vec<f32> = want.iter().map(|&x| x as f32).collect();
        let buckets = &inputs[t5::BUCKETS];
        let got: Vec<f32> = buckets.i32()?.iter().map(|&x| x as f32).collect();
        report.compare_flat("relative_position_bucket", &got, &buckets.shape, &crate::tensor::Tensor::new(&shape, want)?)?;
    }
    let out = backend.compile(&graph, &weights)?.run(&inputs)?;
    let got = out.get(t5::OUTPUT).ok_or_else(|| Error::Device(format!("t5: no {} output", t5::OUTPUT)))?;
    let torch_f32 = g.f32("last_hidden_state")?;
    report.compare("last_hidden_state", got, &torch_f32)?;
    if g.has("last_hidden_state_f64") {
        let (shape, want) = g.f64s("last_hidden_state_f64")?;
        report.compare_vs_f64("last_hidden_state vs float64", got.f32()?, &got.shape, &want, &shape, torch_f32.f32()?)?;
    }
    Ok(report)
}
