//! SG-WAM's planner-side heads (docs/sgwam_heads.md §1–§5): query tokens,
//! the resamplers R_tg / R_spa, and the gated fusion into the guidance tokens Z.

pub mod config;
pub mod fusion;
pub mod queries;
pub mod resampler;

use crate::bail;
use crate::error::Result;
use crate::graph::{GraphBuilder, Var};
use config::{Branch, HeadsConfig};

/// The heads' values in a graph.
pub struct Heads {
    /// F_tg `[V, K, P, d_tg]`.
    pub f_tg: Var,
    /// F_spa `[V, K, P, d_spa]`.
    pub f_spa: Var,
    /// Z `[1, V·K·P, D]`.
    pub z: Var,
    /// x after each resampler layer, `[V, K, P, d_r]`, named `resampler_{m}.layer{j}`.
    pub layer_states: Vec<(String, Var)>,
}

/// M_m^k = [H_base^k ; H_m^k] for all (v, k): `qs` `[V·K, 3Q, hidden]` → `[V·K, 2Q, hidden]`.
pub fn branch_memory(b: &mut GraphBuilder, cfg: &HeadsConfig, qs: Var, branch: Branch) -> Result<Var> {
    let lay = cfg.query_layout();
    let q = cfg.num_query_tokens;
    let (ob, om) = (lay.branch_offset(Branch::Base), lay.branch_offset(branch));
    if om == ob + q {
        return b.slice(qs, 1, ob, 2 * q);
    }
    let base = b.slice(qs, 1, ob, q)?;
    let mine = b.slice(qs, 1, om, q)?;
    b.concat(&[base, mine], 1)
}

/// Both resamplers and the fusion for V views at once.
///
/// `image_states` E `[V, N_img, hidden]`; `query_states` `[V, K, 3Q, hidden]`, each copy in
/// `query_order` (what `queries::planner_states` returns).
pub fn heads(b: &mut GraphBuilder, cfg: &HeadsConfig, image_states: Var, query_states: Var) -> Result<Heads> {
    let (se, sq) = (b.shape(image_states).to_vec(), b.shape(query_states).to_vec());
    let (hid, k, q3) = (cfg.planner_hidden, cfg.num_keyframes, 3 * cfg.num_query_tokens);
    if se.len() != 3 || se[2] != hid {
        bail!(Shape, "sgwam heads: image states {se:?} are not [V, N_img, {hid}]");
    }
    if sq != [se[0], k, q3, hid] {
        bail!(Shape, "sgwam heads: query states {sq:?}, expected [{}, {k}, {q3}, {hid}]", se[0]);
    }
    let v = se[0];
    let (p, dr) = (cfg.num_grid(), cfg.resampler_hidden);
    let qs = b.reshape(query_states, &[v * k, q3, hid])?;
    let mut layer_states = vec![];
    let mut f = vec![];
    for br in [Branch::Tg, Branch::Spa] {
        let m = branch_memory(b, cfg, qs, br)?;
        let (fm, states) = resampler::resampler_with_states(b, cfg, br, image_states, m)?;
        for (j, s) in states.into_iter().enumerate() {
            let s = b.reshape(s, &[v, k, p, dr])?;
            layer_states.push((format!("resampler_{}.layer{j}", br.name()), s));
        }
        f.push(fm);
    }
    let z = fusion::fusion(b, cfg, f[0], f[1])?;
    let f_tg = b.reshape(f[0], &[v, k, p, cfg.out_dim_tg])?;
    let f_spa = b.reshape(f[1], &[v, k, p, cfg.out_dim_spa])?;
    Ok(Heads { f_tg, f_spa, z, layer_states })
}

/// (name, shape) of every `sgwam.*` tensor the heads read at `cfg` (query tokens,
/// both resamplers, fusion), learned from the graph code itself with a recording builder.
pub fn heads_weight_specs(cfg: &HeadsConfig) -> Result<Vec<(String, Vec<usize>)>> {
    let store = crate::weights::WeightStore::new();
    let mut b = GraphBuilder::recording(&store);
    let hid = cfg.planner_hidden;
    let e = b.input("image_states", &[1, 1, hid], crate::tensor::DType::F32);
    let q = b.input("query_states", &[1, cfg.num_keyframes, 3 * cfg.num_query_tokens, hid], crate::tensor::DType::F32);
    heads(&mut b, cfg, e, q)?;
    queries::query_block(&mut b, cfg)?;
    Ok(b.recorded().to_vec())
}
