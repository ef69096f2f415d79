//! The planner graph of one prompt layout: Qwen3.5 over V views (batched) with the query tokens
//! appended, then the SG-WAM heads → guidance tokens Z and the foresight maps F_tg / F_spa.
//! The graph depends on the views, the image grid and where the image pads sit in the prompt,
//! not on the instruction's token ids (an input), so instructions of one length share it.

use crate::backend::{Backend, Executable};
use crate::error::{Error, Result};
use crate::graph::{Graph, GraphBuilder};
use crate::model::heads::config::HeadsConfig;
use crate::model::heads::heads;
use crate::model::heads::queries::{planner_states, query_block};
use crate::model::qwen3_5::prompt::ImageGrid;
use crate::model::qwen3_5::prompt::Prompt;
use crate::model::qwen3_5::{decoder, embed_tokens, splice_images, token_types, vision_tower, Positions, Qwen35Config};
use crate::tensor::Tensors;
use crate::tensor::{DType, Tensor};
use crate::weights::WeightStore;

/// What a planner graph is compiled for.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct PlannerKey {
    pub views: usize,
    /// (t, h, w) patch grid of every view.
    pub grid: [usize; 3],
    /// Per prompt id: 1 at an image pad (fixes the length and the image spans).
    pub layout: Vec<u8>,
}

impl PlannerKey {
    pub fn new(views: usize, grid: ImageGrid, prompt: &Prompt) -> Self {
        PlannerKey { views, grid: [grid.t, grid.h, grid.w], layout: prompt.mm_token_type_ids.clone() }
    }
}

pub struct Planner {
    pub graph: Graph,
    exec: Box<dyn Executable>,
}

/// The planner's outputs of one call.
pub struct PlannerOut {
    /// Z `[1, V·K·P, D]`.
    pub guidance: Tensor,
    /// `[V, K, P, d_tg]`, `[V, K, P, d_spa]`.
    pub f_tg: Tensor,
    pub f_spa: Tensor,
}

impl Planner {
    pub fn new(
        backend: &dyn Backend,
        cfg: &Qwen35Config,
        heads_cfg: &HeadsConfig,
        weights: &WeightStore,
        key: &PlannerKey,
        prompt: &Prompt,
    ) -> Result<Self> {
        let graph = build(cfg, heads_cfg, weights, key, prompt)?;
        let exec = backend.compile(&graph, weights)?;
        Ok(Planner { graph, exec })
    }

    /// `ids` the prompt's ids (one copy, shared by the views); `pixels` `[rows, patch_dim]` of all views.
    pub fn run(&mut self, ids: &[i32], pixels: Tensor) -> Result<PlannerOut> {
        let v = self.graph.inputs().find(|(n, _)| *n == "input_ids").map(|(_, node)| node.shape[0]).unwrap_or(1);
        let mut ins = Tensors::new();
        ins.insert("input_ids".into(), Tensor::new_i32(&[v, ids.len()], ids.repeat(v))?);
        ins.insert("pixel_values".into(), pixels);
        let mut out = self.exec.run(&ins)?;
        let mut take = |n: &str| out.remove(n).ok_or_else(|| Error::Device(format!("planner graph lost its output {n}")));
        Ok(PlannerOut { guidance: take("guidance")?, f_tg: take("f_tg")?, f_spa: take("f_spa")? })
    }
}

fn build(cfg: &Qwen35Config, heads_cfg: &HeadsConfig, weights: &WeightStore, key: &PlannerKey, prompt: &Prompt) -> Result<Graph> {
    let (v, grid) = (key.views, key.grid);
    let mut b = GraphBuilder::new(weights);
    let l = prompt.input_ids.len();
    let idv = b.input("input_ids", &[v, l], DType::I32);
    let emb = embed_tokens(&mut b, &cfg.text, idv)?;
    let grids = vec![grid; v];
    let n = crate::model::qwen3_5::vision::check_grids(&cfg.vision, &grids)?;
    let pxv = b.input("pixel_values", &[n, cfg.vision.patch_dim()], DType::F32);
    let img_e = vision_tower(&mut b, &cfg.vision, pxv, &grids)?;
    let ids = prompt.input_ids_i32();
    let pad: Vec<bool> = ids.iter().map(|&t| t == cfg.image_token_id).collect();
    let x = splice_images(&mut b, emb, img_e, &vec![pad; v])?;
    let q = query_block(&mut b, heads_cfg)?;
    let qs = b.shape(q).to_vec();
    let q = b.reshape(q, &[1, qs[0], qs[1]])?;
    let qv = if v == 1 { q } else { b.concat(&vec![q; v], 0)? };
    let x = b.concat(&[x, qv], 1)?;
    let types = token_types(&ids, cfg.image_token_id, cfg.video_token_id);
    let mut pos = Positions::from_token_types(&types, &[grid], &[], cfg.vision.spatial_merge_size)?;
    pos.extend_text(qs[0]);
    let hidden = decoder(&mut b, &cfg.text, x, &pos)?;
    let (e, qst) = planner_states(&mut b, heads_cfg, hidden, prompt)?;
    let h = heads(&mut b, heads_cfg, e, qst)?;
    b.output("guidance", h.z);
    b.output("f_tg", h.f_tg);
    b.output("f_spa", h.f_spa);
    Ok(b.finish())
}
