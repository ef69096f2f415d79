//! `sgwam verify --component qwen3_5`: the planner trunk on a golden file from
//! `weights_tool/python/gen_qwen3_5.py` (docs/golden/qwen3_5.md). Reports
//! `last_hidden_state` and `image_embeds`; with `SGWAM_VERIFY_DEBUG=1` also every
//! debug tensor the golden holds (vision_input, vision_hidden.i, inputs_embeds,
//! hidden_states.i), to locate a divergence.

use std::path::Path;

use crate::backend::Backend;
use crate::error::Result;
use crate::golden::{Golden, Report};
use crate::graph::GraphBuilder;
use crate::model::qwen3_5::{trunk, Qwen35, INPUT_IDS, PIXEL_VALUES};
use crate::tensor::Tensor;
use crate::tensor::Tensors;

pub fn verify(checkpoint: &Path, golden: &Path, backend: &dyn Backend, tol: f64) -> Result<Report> {
    let model = Qwen35::load(checkpoint)?;
    let g = Golden::open(golden)?;
    let ids = g.ids("input_ids")?;
    let id_vals = ids.i32()?.to_vec();
    let mm: Option<Vec<i32>> =
        if g.has("mm_token_type_ids") { Some(g.ints("mm_token_type_ids")?.1.iter().map(|&x| x as i32).collect()) } else { None };
    let grids: Vec<[usize; 3]> = if g.has("image_grid_thw") {
        let (_, v) = g.ints("image_grid_thw")?;
        v.chunks(3).map(|c| [c[0] as usize, c[1] as usize, c[2] as usize]).collect()
    } else {
        vec![]
    };
    let debug = std::env::var("SGWAM_VERIFY_DEBUG").map(|v| v == "1").unwrap_or(false);
    let mut b = GraphBuilder::new(&model.weights);
    let out = trunk(&mut b, &model.config, &id_vals, mm.as_deref(), &grids)?;
    b.output("last_hidden_state", out.last_hidden_state);
    if let Some(ie) = out.image_embeds {
        b.output("image_embeds", ie);
    }
    if debug {
        b.output("inputs_embeds", out.inputs_embeds);
        for (i, &v) in out.layers.iter().enumerate() {
            b.output(&format!("hidden_states.{i}"), v);
        }
        if let Some(vo) = &out.vision {
            b.output("vision_input", vo.vision_input);
            for (i, &v) in vo.blocks.iter().enumerate() {
                b.output(&format!("vision_hidden.{i}"), v);
            }
        }
    }
    let graph = b.finish();
    let mut inputs = Tensors::new();
    inputs.insert(INPUT_IDS.into(), Tensor::new_i32(&[1, id_vals.len()], id_vals.clone())?);
    if !grids.is_empty() {
        inputs.insert(PIXEL_VALUES.into(), g.f32("pixel_values")?);
    }
    let outs = backend.compile(&graph, &model.weights)?.run(&inputs)?;
    let mut report = Report::new("qwen3_5", &backend.name(), tol);
    for (name, _) in &graph.outputs {
        if !g.has(name) {
            continue;
        }
        report.compare(name, &outs[name], &g.f32(name)?)?;
    }
    Ok(report)
}
