//! The planner query tokens (docs/sgwam_heads.md §3): learnable embeddings
//! `sgwam.queries.{base,tg,spa}` `[Q, hidden]`, appended after the prompt as K copies of
//! `[order[0] | order[1] | order[2]]` (used directly as input embeddings), and the
//! reading of the planner's final-norm states back into E and the query states.

use super::config::{Branch, HeadsConfig};
use crate::bail;
use crate::error::Result;
use crate::graph::{GraphBuilder, Var};
use crate::model::qwen3_5::prompt::Prompt;
use crate::weights::WeightStore;

/// `sgwam.queries.{branch}`.
pub fn query_weight_name(branch: Branch) -> String {
    format!("sgwam.queries.{}", branch.name())
}

/// The `[K·3Q, hidden]` block of query embeddings (K copies of the branches in `query_order`),
/// to concatenate after the prompt's token embeddings.
pub fn query_block(b: &mut GraphBuilder, cfg: &HeadsConfig) -> Result<Var> {
    let (q, h) = (cfg.num_query_tokens, cfg.planner_hidden);
    let mut parts = Vec::with_capacity(3);
    for br in cfg.query_order {
        parts.push(b.weight(&query_weight_name(br), &[q, h])?);
    }
    let all: Vec<Var> = (0..cfg.num_keyframes).flat_map(|_| parts.iter().copied()).collect();
    b.scoped("sgwam.queries", |b| b.concat(&all, 0))
}

/// The same block on the host (f32 rows, `[K·3Q, hidden]`), for a planner that assembles
/// `inputs_embeds` outside the graph.
pub fn query_block_host(weights: &WeightStore, cfg: &HeadsConfig) -> Result<Vec<f32>> {
    let (q, h) = (cfg.num_query_tokens, cfg.planner_hidden);
    let mut copy = Vec::with_capacity(3 * q * h);
    for br in cfg.query_order {
        copy.extend(weights.get_shaped(&query_weight_name(br), &[q, h])?.to_f32()?);
    }
    Ok(copy.repeat(cfg.num_keyframes))
}

/// Reads E and the query states out of the planner's final-norm states.
///
/// `hidden`: `[V, L, hidden]` (views as batch, every view with `prompt`'s layout) or
/// `[L, hidden]`. Returns E `[V, N_img, hidden]` (the `<|image_pad|>` rows of every image,
/// in sequence order) and the query states `[V, K, 3Q, hidden]` (each copy in `query_order`).
pub fn planner_states(b: &mut GraphBuilder, cfg: &HeadsConfig, hidden: Var, prompt: &Prompt) -> Result<(Var, Var)> {
    let Some(qs) = &prompt.queries else { bail!(Input, "planner_states: the prompt has no query slots") };
    if qs.layout != cfg.query_layout() {
        bail!(Input, "planner_states: prompt query layout {:?} differs from the config's {:?}", qs.layout, cfg.query_layout());
    }
    let hid = cfg.planner_hidden;
    let s = b.shape(hidden).to_vec();
    let hidden = match s.as_slice() {
        [l, h] if *h == hid => b.reshape(hidden, &[1, *l, *h])?,
        [_, _, h] if *h == hid => hidden,
        _ => bail!(Shape, "planner_states: hidden states {s:?} are not [V, L, {hid}]"),
    };
    let (v, l) = (b.shape(hidden)[0], b.shape(hidden)[1]);
    if l != prompt.len() {
        bail!(Shape, "planner_states: {l} hidden rows for a prompt of {} tokens", prompt.len());
    }
    if prompt.image_spans.is_empty() {
        bail!(Input, "planner_states: the prompt has no image");
    }
    b.scoped("planner_states", |b| {
        let mut runs = Vec::with_capacity(prompt.image_spans.len());
        for sp in &prompt.image_spans {
            runs.push(b.slice(hidden, 1, sp.start, sp.len())?);
        }
        let e = if runs.len() == 1 { runs[0] } else { b.concat(&runs, 1)? };
        let q = b.slice(hidden, 1, qs.range.start, qs.range.len())?;
        let q = b.reshape(q, &[v, cfg.num_keyframes, 3 * cfg.num_query_tokens, hid])?;
        Ok((e, q))
    })
}
