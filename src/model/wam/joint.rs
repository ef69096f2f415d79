//! The three WAM graphs: `fast` mode's video-KV graph and action-step graph, and `joint`
//! mode's graph advancing both streams layer by layer.
//!
//! CFG as one batch: the guided and the unguided pass run as one batch of 2 branches
//! (`[guided; unguided]`, each the V views) through one layer stack, over one embedding of the
//! inputs; the guidance branch `attn_guid` is added to the guided rows only (a 0/1 gate).
//!
//! Joint attention mask (docs/sgwam_heads.md §7.3): video queries see the video keys of their
//! own view only (ordinary per-view self-attention, so the video stream never depends on the
//! actions); action/state queries see all video keys of all views and all action keys, in one
//! softmax (the fused attention op's two key segments).

use crate::error::Result;
use crate::graph::{Graph, GraphBuilder, Var};
use crate::model::ltx::timestep::SINUSOID_DIM;
use crate::model::ltx::transformer::{block_contexts, output_head, Context, CrossKv, VideoStream};
use crate::tensor::DType;
use crate::weights::WeightStore;

use super::{action_expert as ae, names, WamConfig, WamSpec};

/// Video-side inputs and the embedded video stream.
fn video_embed(b: &mut GraphBuilder, cfg: &WamConfig, spec: &WamSpec) -> Result<(VideoStream, Option<Var>)> {
    spec.check(cfg)?;
    let t = &cfg.transformer;
    let n = spec.tokens();
    let tt = if spec.per_token_timestep { n } else { 1 };
    let lat = b.input(names::VIDEO_LATENTS, &[spec.views, n, t.in_channels], DType::F32);
    let ts = b.input(names::VIDEO_TIMESTEP_PROJ, &[spec.views, tt, SINUSOID_DIM], DType::F32);
    let text = b.input(names::TEXT_EMBEDS, &[1, spec.text_len, t.caption_channels], DType::F32);
    let mask = b.input(names::TEXT_MASK, &[1, spec.text_len], DType::F32);
    let z = spec.guidance_tokens.map(|nz| b.input(names::GUIDANCE, &[1, nz, cfg.dim()], DType::F32));
    let s = t.embed(b, lat, ts, text, mask, spec.grid, &spec.coords(cfg))?;
    Ok((s, z))
}

/// Action-side inputs (batch `batch`) and the embedded action stream.
fn action_embed(b: &mut GraphBuilder, cfg: &WamConfig, batch: usize) -> Result<ae::ActionStream> {
    let a = &cfg.action_expert;
    let st = b.input(names::STATE, &[batch, a.state_dim], DType::F32);
    let ac = b.input(names::ACTIONS, &[batch, a.action_horizon, a.action_dim], DType::F32);
    let ts = b.input(names::ACTION_TIMESTEP_PROJ, &[batch, 1, SINUSOID_DIM], DType::F32);
    ae::prep(b, cfg, st, ac, ts)
}

/// Layer K or V [G·V, N, D] viewed as one key sequence per branch [G, V·N, D] (view-major;
/// no copy).
fn branch_keys(b: &mut GraphBuilder, x: Var, branches: usize) -> Result<Var> {
    let s = b.shape(x).to_vec();
    b.reshape(x, &[branches, s[0] / branches * s[1], s[2]])
}

/// The video stream as one batch of `branches` (rows `branch·V + view`): the tokens repeated,
/// and the timestep embedding too where it is per view (V > 1; batch 1 broadcasts). With two
/// branches, also the guidance gate [2V, 1, D]: 1 on the guided rows, 0 on the unguided ones.
pub(crate) fn video_branches(b: &mut GraphBuilder, s: &VideoStream, branches: usize) -> Result<(VideoStream, Option<Var>)> {
    if branches == 1 {
        return Ok((*s, None));
    }
    let repeat = |b: &mut GraphBuilder, x: Var| -> Result<Var> {
        if b.shape(x)[0] == 1 {
            Ok(x)
        } else {
            b.concat(&vec![x; branches], 0)
        }
    };
    let views = b.shape(s.x)[0];
    let d = b.shape(s.x)[2];
    let x = b.concat(&vec![s.x; branches], 0)?;
    let (e, temb) = (repeat(b, s.e)?, repeat(b, s.temb)?);
    let gate: Vec<f32> = (0..branches * views).flat_map(|r| std::iter::repeat_n(if r < views { 1.0 } else { 0.0 }, d)).collect();
    let gate = b.constant("guidance_gate", &[branches * views, 1, d], gate)?;
    Ok((VideoStream { x, e, temb, ..*s }, Some(gate)))
}

/// `fast` mode, once per control step: the video stream over the conditioning latents.
///
/// Inputs: `video_latents` [V, N, C_in], `video_timestep_proj` [V, T, 256] (t = 0 in fast mode),
/// `text_embeds` [1, L, C_txt], `text_mask` [1, L], and `guidance` [1, Nz, D] when
/// `spec.guidance_tokens` is set (else the guidance branch is skipped in every block).
/// Outputs: `video_k.{i}`, `video_v.{i}` [1, V·N, D] for every layer i (keys after qk-norm and
/// rope). The last block's post-attention half and the video head are not built.
pub fn build_video_kv_graph(cfg: &WamConfig, weights: &WeightStore, spec: &WamSpec) -> Result<Graph> {
    let mut b = GraphBuilder::new(weights);
    build_video_kv_into(&mut b, cfg, spec)?;
    Ok(b.finish())
}

pub fn build_video_kv_into(b: &mut GraphBuilder, cfg: &WamConfig, spec: &WamSpec) -> Result<()> {
    let (s, z) = video_embed(b, cfg, spec)?;
    for (i, (k, v)) in video_kv_layers(b, cfg, &s, z, 1)?.into_iter().enumerate() {
        b.output(&names::video_k(i), k);
        b.output(&names::video_v(i), v);
    }
    Ok(())
}

/// The layer stack of the video-KV pass over `branches` (2: guided and unguided as one batch):
/// `(k, v)` `[G, V·N, D]` of every layer.
fn video_kv_layers(b: &mut GraphBuilder, cfg: &WamConfig, s: &VideoStream, z: Option<Var>, branches: usize) -> Result<Vec<(Var, Var)>> {
    let t = &cfg.transformer;
    let Some(text) = s.ctx else { crate::bail!(Shape, "video-KV graph: the video stream was embedded without its caption") };
    let (s, gate) = video_branches(b, s, branches)?;
    let mut x = s.x;
    let mut out = vec![];
    for i in 0..t.num_layers {
        let pre = t.block_pre(b, i, x, &s, true)?;
        out.push((branch_keys(b, pre.k, branches)?, branch_keys(b, pre.v, branches)?));
        if i + 1 < t.num_layers {
            x = t.block_post_ctx(b, i, x, &pre, &s, Context::Raw(text), z.map(Context::Raw), gate)?;
        }
    }
    Ok(out)
}

/// `fast` mode with CFG, once per control step: the guided and the unguided (guidance dropped)
/// video passes as one batch of 2 over one embedding of the shared inputs. Inputs as
/// [`build_video_kv_graph`] with guidance; outputs `video_k.{i}`, `video_v.{i}` `[2, V·N, D]`
/// = `[guided; unguided]`, the batch the CFG action step reads.
pub fn build_video_kv_cfg_graph(cfg: &WamConfig, weights: &WeightStore, spec: &WamSpec) -> Result<Graph> {
    if spec.guidance_tokens.is_none() {
        crate::bail!(Input, "the CFG video pass needs a guided spec (guidance_tokens)");
    }
    let mut b = GraphBuilder::new(weights);
    let (s, z) = video_embed(&mut b, cfg, spec)?;
    for (i, (k, v)) in video_kv_layers(&mut b, cfg, &s, z, 2)?.into_iter().enumerate() {
        b.output(&names::video_k(i), k);
        b.output(&names::video_v(i), v);
    }
    Ok(b.finish())
}

/// `fast` mode, once per denoising step (per CFG branch, or both at once with `batch` = 2):
/// the action expert against cached video K/V.
///
/// Inputs: `video_k.{i}`, `video_v.{i}` [B, V·N, D] for every layer, `state` [B, S],
/// `actions` [B, H, A], `action_timestep_proj` [B, 1, 256]. Output: `action_velocity` [B, H, A].
/// Batch rows are independent (B = 2 runs the guided and the unguided cache in one pass).
pub fn build_action_step_graph(cfg: &WamConfig, weights: &WeightStore, spec: &WamSpec, batch: usize) -> Result<Graph> {
    let mut b = GraphBuilder::new(weights);
    build_action_step_into(&mut b, cfg, spec, batch)?;
    Ok(b.finish())
}

pub fn build_action_step_into(b: &mut GraphBuilder, cfg: &WamConfig, spec: &WamSpec, batch: usize) -> Result<()> {
    if batch == 0 || spec.video_keys() == 0 {
        crate::bail!(Shape, "action step graph: batch {batch}, video keys {}", spec.video_keys());
    }
    let s = action_embed(b, cfg, batch)?;
    let kv = video_kv_inputs(b, cfg, spec, batch);
    let out = ae::layers(b, cfg, &s, &kv)?;
    b.output(names::ACTION_VELOCITY, out);
    Ok(())
}

/// The inputs `video_k.{i}`, `video_v.{i}` [B, V·N, D] of every layer.
pub(crate) fn video_kv_inputs(b: &mut GraphBuilder, cfg: &WamConfig, spec: &WamSpec, batch: usize) -> Vec<(Var, Var)> {
    let (d, nk) = (cfg.dim(), spec.video_keys());
    (0..cfg.action_expert.num_layers)
        .map(|i| (b.input(&names::video_k(i), &[batch, nk, d], DType::F32), b.input(&names::video_v(i), &[batch, nk, d], DType::F32)))
        .collect()
}

/// `joint` mode: both streams advance layer by layer; action block i reads video block i's K/V.
///
/// Inputs: the video inputs of [`build_video_kv_graph`] plus `state` [1, S], `actions` [1, H, A],
/// `action_timestep_proj` [1, 1, 256]. Outputs: `video_sample` [V, N, C_out], `action_velocity`
/// [1, H, A], and with `kv_outputs` also `video_k.{i}`, `video_v.{i}` [1, V·N, D].
pub fn build_joint_graph(cfg: &WamConfig, weights: &WeightStore, spec: &WamSpec, kv_outputs: bool) -> Result<Graph> {
    let mut b = GraphBuilder::new(weights);
    build_joint_into(&mut b, cfg, spec, kv_outputs)?;
    Ok(b.finish())
}

pub fn build_joint_into(b: &mut GraphBuilder, cfg: &WamConfig, spec: &WamSpec, kv_outputs: bool) -> Result<()> {
    let (s, z) = video_embed(b, cfg, spec)?;
    let a = action_embed(b, cfg, 1)?;
    let Some(text) = s.ctx else { crate::bail!(Shape, "joint graph: the video stream was embedded without its caption") };
    let contexts = vec![(Context::Raw(text), z.map(Context::Raw)); cfg.transformer.num_layers];
    let (vs, av) = joint_layers(b, cfg, &s, &a, &contexts, kv_outputs, None)?;
    b.output(names::VIDEO_SAMPLE, vs);
    b.output(names::ACTION_VELOCITY, av);
    Ok(())
}

/// Both streams through every block and their output heads: (video sample, action velocity).
/// `contexts[i]` is block i's text context and guidance (None: the guidance branch is skipped),
/// raw or already projected. The streams are batched over G branches (G = the action batch;
/// video rows `branch·V + view`); `gate` is [`video_branches`]' guidance gate when G = 2.
pub(crate) fn joint_layers(
    b: &mut GraphBuilder,
    cfg: &WamConfig,
    s: &VideoStream,
    a: &ae::ActionStream,
    contexts: &[(Context, Option<Context>)],
    kv_outputs: bool,
    gate: Option<Var>,
) -> Result<(Var, Var)> {
    let t = &cfg.transformer;
    let branches = b.shape(a.x)[0];
    let (mut x, mut xa) = (s.x, a.x);
    for (i, &(text, guidance)) in contexts.iter().enumerate() {
        let pre = t.block_pre(b, i, x, s, kv_outputs)?;
        let pre_a = ae::block_pre(b, cfg, i, xa, a)?;
        let k = branch_keys(b, pre.k, branches)?;
        let v = branch_keys(b, pre.v, branches)?;
        if kv_outputs {
            b.output(&names::video_k(i), k);
            b.output(&names::video_v(i), v);
        }
        xa = ae::block_post(b, cfg, i, xa, &pre_a, k, v)?;
        x = t.block_post_ctx(b, i, x, &pre, s, text, guidance, gate)?;
    }
    let vs = output_head(b, "scale_shift_table", s.e, x, "proj_out", t.out_channels)?;
    let av = ae::head(b, cfg, xa, a)?;
    Ok((vs, av))
}

/// `joint` mode, once per control step: every block's text (`attn2`) and guidance (`attn_guid`)
/// keys/values, which depend only on the instruction and Z, not on the denoising step.
///
/// Inputs: `text_embeds` [1, L, C_txt] and `guidance` [1, Nz, D]. Outputs `text_k.{i}`,
/// `text_v.{i}` [1, L, D] and `guid_k.{i}`, `guid_v.{i}` [1, Nz, D] for every layer i.
pub fn build_context_kv_graph(cfg: &WamConfig, weights: &WeightStore, spec: &WamSpec) -> Result<Graph> {
    spec.check(cfg)?;
    let Some(nz) = spec.guidance_tokens else { crate::bail!(Input, "the context K/V graph needs guidance tokens") };
    let t = &cfg.transformer;
    let mut b = GraphBuilder::new(weights);
    let text = b.input(names::TEXT_EMBEDS, &[1, spec.text_len, t.caption_channels], DType::F32);
    let z = b.input(names::GUIDANCE, &[1, nz, cfg.dim()], DType::F32);
    let ctx = t.caption_projection(&mut b, text)?;
    for i in 0..t.num_layers {
        let (tk, gk) = block_contexts(&mut b, t, i, ctx, Some(z))?;
        let gk = gk.expect("guidance given");
        b.output(&names::text_k(i), tk.k);
        b.output(&names::text_v(i), tk.v);
        b.output(&names::guid_k(i), gk.k);
        b.output(&names::guid_v(i), gk.v);
    }
    Ok(b.finish())
}

/// The outputs of [`build_context_kv_graph`] that [`build_joint_step_graph`] reads.
pub fn context_kv_names(cfg: &WamConfig) -> Vec<String> {
    (0..cfg.transformer.num_layers).flat_map(|i| [names::text_k(i), names::text_v(i), names::guid_k(i), names::guid_v(i)]).collect()
}

/// `joint` mode, once per denoising step, against the context K/V of [`build_context_kv_graph`]:
/// as [`build_joint_graph`] without `text_embeds` and `guidance`, reading `text_k.{i}` …
/// `guid_v.{i}` instead. With `cfg_on` the guided and the unguided (guidance dropped) passes run
/// as one batch of 2 over one embedding: outputs `video_sample` `[2V, N, C_out]` and
/// `action_velocity` `[2, H, A]`, each `[guided; unguided]`.
pub fn build_joint_step_graph(cfg: &WamConfig, weights: &WeightStore, spec: &WamSpec, cfg_on: bool) -> Result<Graph> {
    spec.check(cfg)?;
    let t = &cfg.transformer;
    let mut b = GraphBuilder::new(weights);
    let n = spec.tokens();
    let tt = if spec.per_token_timestep { n } else { 1 };
    let lat = b.input(names::VIDEO_LATENTS, &[spec.views, n, t.in_channels], DType::F32);
    let ts = b.input(names::VIDEO_TIMESTEP_PROJ, &[spec.views, tt, SINUSOID_DIM], DType::F32);
    let mask = b.input(names::TEXT_MASK, &[1, spec.text_len], DType::F32);
    let s = t.embed_video(&mut b, lat, ts, None, mask, spec.grid, &spec.coords(cfg))?;
    let a = action_embed(&mut b, cfg, 1)?;
    let contexts = context_kv_inputs(&mut b, cfg, spec)?;
    let branches = if cfg_on { 2 } else { 1 };
    let (s, gate) = video_branches(&mut b, &s, branches)?;
    let a = ae::branches(&mut b, &a, branches)?;
    let (vs, av) = joint_layers(&mut b, cfg, &s, &a, &contexts, false, gate)?;
    b.output(names::VIDEO_SAMPLE, vs);
    b.output(names::ACTION_VELOCITY, av);
    Ok(b.finish())
}

/// The inputs `text_k.{i}` … `guid_v.{i}` of every layer (the context graph's outputs), as the
/// blocks' projected contexts.
pub(crate) fn context_kv_inputs(b: &mut GraphBuilder, cfg: &WamConfig, spec: &WamSpec) -> Result<Vec<(Context, Option<Context>)>> {
    let Some(nz) = spec.guidance_tokens else { crate::bail!(Input, "the joint step graph needs guidance tokens") };
    let (d, l) = (cfg.dim(), spec.text_len);
    let mut out = vec![];
    for i in 0..cfg.transformer.num_layers {
        let tk = CrossKv { k: b.input(&names::text_k(i), &[1, l, d], DType::F32), v: b.input(&names::text_v(i), &[1, l, d], DType::F32) };
        let gk = CrossKv { k: b.input(&names::guid_k(i), &[1, nz, d], DType::F32), v: b.input(&names::guid_v(i), &[1, nz, d], DType::F32) };
        out.push((Context::Projected(tk), Some(Context::Projected(gk))));
    }
    Ok(out)
}
