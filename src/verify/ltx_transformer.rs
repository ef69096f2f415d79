//! `sgwam verify --component ltx_transformer`: the LTX-Video DiT against goldens written
//! by `weights_tool/python/gen_ltx_transformer.py` (diffusers 0.43).
//!
//! `checkpoint`: the transformer folder (`config.json` + weights). `golden`: one golden file,
//! or a folder whose `golden*.safetensors` files are all run. Rows are named `{case}.{output}`.

use std::path::{Path, PathBuf};

use crate::backend::Backend;
use crate::bail;
use crate::error::{Error, Result};
use crate::golden::{Golden, Report};
use crate::model::ltx::rope::video_rope;
use crate::model::ltx::{self, transformer::names, LtxSpec, VideoCoords, VideoGrid};

/// The golden files under `golden` (itself if a file), sorted.
pub fn golden_files(golden: &Path) -> Result<Vec<PathBuf>> {
    if golden.is_file() {
        return Ok(vec![golden.to_path_buf()]);
    }
    let mut v = vec![];
    for e in std::fs::read_dir(golden).map_err(|e| Error::io(golden, e))? {
        let p = e.map_err(|e| Error::io(golden, e))?.path();
        let n = p.file_name().unwrap_or_default().to_string_lossy().to_string();
        if n.starts_with("golden") && n.ends_with(".safetensors") {
            v.push(p);
        }
    }
    if v.is_empty() {
        bail!(Input, "{}: no golden*.safetensors file", golden.display());
    }
    v.sort();
    Ok(v)
}

/// From this many rope frequencies on (two AVX2 vectors), torch's pow runs vectorized.
const SLEEF_POW_MIN: usize = 16;

pub fn verify(checkpoint: &Path, golden: &Path, backend: &dyn Backend, tol: f64) -> Result<Report> {
    let (cfg, weights) = ltx::load_checkpoint(checkpoint)?;
    let mut report = Report::new("ltx_transformer", &backend.name(), tol);
    for file in golden_files(golden)? {
        let g = Golden::open(&file)?;
        let case = file.file_stem().unwrap_or_default().to_string_lossy().to_string();
        let hs = g.f32("hidden_states")?;
        let text = g.f32("encoder_hidden_states")?;
        if hs.shape.len() != 3 || text.shape.len() != 3 {
            bail!(Input, "{}: hidden_states {:?} / encoder_hidden_states {:?} must be rank 3", file.display(), hs.shape, text.shape);
        }
        let grid = VideoGrid::new(g.scalar_int("num_frames")? as usize, g.scalar_int("height")? as usize, g.scalar_int("width")? as usize);
        let (batch, n) = (hs.shape[0], hs.shape[1]);
        if grid.tokens() != n {
            bail!(Input, "{}: grid {grid:?} has {} tokens, hidden_states has {n}", file.display(), grid.tokens());
        }
        let t = g.f32("timestep")?;
        let per_token = t.numel() == batch * n && t.numel() != batch;
        if !per_token && t.numel() != batch {
            bail!(Input, "{}: timestep {:?} is neither [B] nor [B, N]", file.display(), t.shape);
        }
        let coords = if g.has("video_coords") {
            let vc = g.f32("video_coords")?;
            VideoCoords::Explicit { batch: vc.shape[0], coords: vc.f32()?.to_vec() }
        } else if g.has("rope_interpolation_scale") {
            let s = g.f32("rope_interpolation_scale")?;
            let s = s.f32()?;
            if s.len() != 3 {
                bail!(Input, "{}: rope_interpolation_scale has {} values, expected 3", file.display(), s.len());
            }
            VideoCoords::Scaled([s[0], s[1], s[2]])
        } else {
            VideoCoords::Raw
        };
        let (_, mask) = g.ints("encoder_attention_mask")?;
        let mask: Vec<f32> = mask.iter().map(|&m| m as f32).collect();
        let debug = g.has("embedded_timestep") && g.has("temb");
        let spec = LtxSpec {
            batch,
            grid,
            coords: coords.clone(),
            per_token_timestep: per_token,
            text_len: text.shape[1],
            text_batch: text.shape[0],
            debug_outputs: debug,
        };
        let graph = ltx::build_ltx_graph(&cfg, &weights, &spec)?;
        let inputs = ltx::ltx_inputs(&spec, hs, t.f32()?, text, &mask)?;
        let out = backend.compile(&graph, &weights)?.run(&inputs)?;
        report.compare(&format!("{case}.sample"), &out[names::SAMPLE], &g.f32("sample")?)?;
        if debug {
            // The engine keeps a token axis ([B, 1, D] for a per-sample timestep, [B, T, D] per
            // token); diffusers returns [B, D] for the per-sample case.
            let per_sample = |t: &crate::tensor::Tensor| -> Vec<usize> {
                match t.shape.as_slice() {
                    [b, 1, d] => vec![*b, *d],
                    s => s.to_vec(),
                }
            };
            for (name, key) in [("embedded_timestep", names::EMBEDDED_TIMESTEP), ("temb", names::TEMB)] {
                let t = &out[key];
                report.compare_flat(&format!("{case}.{name}"), t.f32()?, &per_sample(t), &g.f32(name)?)?;
            }
        }
        if g.has("rope_cos") && g.has("rope_sin") {
            let d = cfg.dim();
            let tables = video_rope(d, grid, &coords)?;
            let (c, s) = tables.full_width(d % 6);
            if d / 6 < SLEEF_POW_MIN {
                report.compare_flat(&format!("{case}.rope_cos"), &c, &[1, c.len() / d, d], &g.f32("rope_cos")?)?;
                report.compare_flat(&format!("{case}.rope_sin"), &s, &[1, s.len() / d, d], &g.f32("rope_sin")?)?;
            } else {
                // torch evaluates `10000 ** linspace` with SIMD Sleef powf (≤ 1 ulp) on the
                // vectorized part: a few frequencies differ by one ulp from libm's, i.e. up to
                // ~1e-4 (D = 256) … 4e-3 (D = 2048) in cos/sin at |angle| ≈ 1.6e4. Informative only.
                let ec = crate::tensor::compare(&c, g.f32("rope_cos")?.f32()?);
                let es = crate::tensor::compare(&s, g.f32("rope_sin")?.f32()?);
                eprintln!("note: {case}: rope tables vs torch (Sleef pow, not compared): cos {:.2e}, sin {:.2e}", ec.max_rel, es.max_rel);
            }
        }
    }
    Ok(report)
}
