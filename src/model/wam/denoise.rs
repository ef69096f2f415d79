//! The denoising loops as graphs: all N flow-matching steps of a chunk unrolled into one graph,
//! so a chunk is one submission on a device. The timesteps are embedded from the σ table (a graph
//! input, uploaded once per chunk): the action stream's for all steps as one batch up front (and
//! each action block's modulation table added to all steps' rows at once), the video stream's
//! (per token) in each step. Each step runs the model as one batch over the CFG branches,
//! and applies the Euler update with the CFG combine in the graph; weights are shared by the
//! steps (one weight node per tensor). `sampler.rs` is the host loop these mirror, step for step:
//! the same inputs to the model, the same f32 update.

use crate::error::Result;
use crate::graph::{Graph, GraphBuilder, Var};
use crate::model::ltx::timestep::{sinusoid_freqs_constant, sinusoid_of_step, time_embed};
use crate::model::ltx::transformer::VideoStream;
use crate::tensor::DType;
use crate::weights::WeightStore;

use super::joint::{context_kv_inputs, joint_layers, video_branches, video_kv_inputs};
use super::{action_expert as ae, names, WamConfig, WamSpec};

/// The sampler inputs both loops read: the σ table of a stream and, with CFG, the scale w.
fn sigma_input(b: &mut GraphBuilder, name: &str, steps: usize) -> Var {
    b.input(name, &[steps + 1], DType::F32)
}

fn check_steps(steps: usize) -> Result<()> {
    if steps == 0 {
        crate::bail!(Input, "a denoising loop needs at least one step");
    }
    Ok(())
}

/// `fast` mode's N action steps against the cached video K/V.
///
/// Inputs: `video_k.{i}`, `video_v.{i}` `[G, V·N, D]` (the video-KV graph's outputs; G = 2
/// `[guided; unguided]` with `cfg_on`), `state` [1, S], `actions` [1, H, A] (the initial noise),
/// `action_sigmas` [N + 1] and with `cfg_on` `cfg_scale` [1]. Output: `action_sample` [1, H, A],
/// the denoised chunk (normalized space).
pub fn build_fast_loop_graph(cfg: &WamConfig, weights: &WeightStore, spec: &WamSpec, steps: usize, cfg_on: bool) -> Result<Graph> {
    check_steps(steps)?;
    let a = &cfg.action_expert;
    let branches = if cfg_on { 2 } else { 1 };
    let mut b = GraphBuilder::new(weights);
    let kv = video_kv_inputs(&mut b, cfg, spec, branches);
    let state = b.input(names::STATE, &[1, a.state_dim], DType::F32);
    let mut x = b.input(names::ACTIONS, &[1, a.action_horizon, a.action_dim], DType::F32);
    let sig = sigma_input(&mut b, names::ACTION_SIGMAS, steps);
    let w = cfg_on.then(|| b.input(names::CFG_SCALE, &[1], DType::F32));
    let freqs = sinusoid_freqs_constant(&mut b)?;
    let fixed = ae::prep_fixed(&mut b, cfg, state)?;
    let temb = ae::time_embed_steps(&mut b, cfg, sig, freqs, steps)?;
    for step in 0..steps {
        x = b.scoped(&format!("step{step}"), |b| {
            let t = temb.step(b, step)?;
            let s = ae::prep_step(b, cfg, &fixed, x, t)?;
            let s = ae::branches(b, &s, branches)?;
            let v = ae::layers(b, cfg, &s, &kv)?;
            b.euler_step(x, v, sig, w, step)
        })?;
    }
    b.output(names::ACTION_SAMPLE, x);
    Ok(b.finish())
}

/// `joint` mode's N steps of the video and action streams together, against the context K/V of
/// `build_context_kv_graph`. The video stream is the conditioning frame's latents (clean,
/// t = 0: the first H'·W' tokens of each view) followed by the future frames being denoised.
///
/// Inputs: `text_k.{i}` … `guid_v.{i}` (the context graph's outputs), `video_cond` [V, N_0, C],
/// `video_noise` [V, N_f, C] (the future latents' initial noise), `video_sigmas` [N + 1],
/// `text_mask` [1, L], `state` [1, S], `actions` [1, H, A] (initial noise), `action_sigmas`
/// [N + 1], and with `cfg_on` `cfg_scale` [1]. Outputs: `video_future` [V, N_f, C] and
/// `action_sample` [1, H, A].
pub fn build_joint_loop_graph(cfg: &WamConfig, weights: &WeightStore, spec: &WamSpec, steps: usize, cfg_on: bool) -> Result<Graph> {
    check_steps(steps)?;
    spec.check(cfg)?;
    let (t, a) = (&cfg.transformer, &cfg.action_expert);
    let (v, n) = (spec.views, spec.tokens());
    let n0 = spec.grid.height * spec.grid.width;
    if !spec.per_token_timestep || spec.grid.frames < 2 {
        crate::bail!(Input, "the joint loop needs per-token timesteps and at least 2 latent frames, got {:?}", spec.grid);
    }
    let (nf, c, d) = (n - n0, t.in_channels, cfg.dim());
    let branches = if cfg_on { 2 } else { 1 };
    let mut b = GraphBuilder::new(weights);
    let contexts = context_kv_inputs(&mut b, cfg, spec)?;
    let cond = b.input(names::VIDEO_COND, &[v, n0, c], DType::F32);
    let mut xv = b.input(names::VIDEO_NOISE, &[v, nf, c], DType::F32);
    let vsig = sigma_input(&mut b, names::VIDEO_SIGMAS, steps);
    let mask = b.input(names::TEXT_MASK, &[1, spec.text_len], DType::F32);
    let state = b.input(names::STATE, &[1, a.state_dim], DType::F32);
    let mut xa = b.input(names::ACTIONS, &[1, a.action_horizon, a.action_dim], DType::F32);
    let asig = sigma_input(&mut b, names::ACTION_SIGMAS, steps);
    let w = cfg_on.then(|| b.input(names::CFG_SCALE, &[1], DType::F32));
    let freqs = sinusoid_freqs_constant(&mut b)?;
    let fixed = ae::prep_fixed(&mut b, cfg, state)?;
    let atemb = ae::time_embed_steps(&mut b, cfg, asig, freqs, steps)?;
    let mut video: Option<VideoStream> = None;
    for step in 0..steps {
        (xv, xa) = b.scoped(&format!("step{step}"), |b| {
            let lat = b.concat(&[cond, xv], 1)?;
            let ts = sinusoid_of_step(b, vsig, freqs, step, [v, n], n0)?;
            // The first step embeds everything; later ones only what depends on the step (the
            // text bias and the rope tables are shared).
            let s = match video {
                None => t.embed_video(b, lat, ts, None, mask, spec.grid, &spec.coords(cfg))?,
                Some(first) => {
                    let x = b.linear(lat, "proj_in", d, true)?;
                    let (e, temb) = b.scoped("time_embed", |b| time_embed(b, ts, "time_embed", d))?;
                    VideoStream { x, e, temb, ..first }
                }
            };
            video.get_or_insert(s);
            let ta = atemb.step(b, step)?;
            let sa = ae::prep_step(b, cfg, &fixed, xa, ta)?;
            let (s, gate) = video_branches(b, &s, branches)?;
            let sa = ae::branches(b, &sa, branches)?;
            let (vs, av) = joint_layers(b, cfg, &s, &sa, &contexts, false, gate)?;
            // Rows branch·V + view; the velocity of the future tokens only.
            let vf = b.slice(vs, 1, n0, nf)?;
            Ok((b.euler_step(xv, vf, vsig, w, step)?, b.euler_step(xa, av, asig, w, step)?))
        })?;
    }
    b.output(names::VIDEO_FUTURE, xv);
    b.output(names::ACTION_SAMPLE, xa);
    Ok(b.finish())
}
