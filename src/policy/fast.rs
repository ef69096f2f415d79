//! `fast` mode (SPEC §8): the video expert runs once per control step on the clean conditioning
//! latents at t = 0 and leaves its per-layer K/V where the action-step graph reads them (device
//! memory on wgpu: a step uploads only its state, noisy actions and timestep); then N Euler
//! steps of the action expert. With CFG the video graph makes `[guided; unguided]` K/V in one
//! pass and every step runs both branches as one batch-2 pass.

use crate::backend::linked::Linked;
use crate::backend::Backend;
use crate::backend::DeviceCounters;
use crate::bail;
use crate::error::{Error, Result};
use crate::graph::Graph;
use crate::model::wam::{
    action_inputs, build_action_step_graph, build_video_kv_cfg_graph, build_video_kv_graph, names, video_inputs, VideoInputs, WamConfig,
    WamSpec,
};
use crate::sampler::{sample_batched, Guided, SampleOptions, SampleOutput};
use crate::tensor::Tensor;
use crate::tensor::Tensors;
use crate::weights::WeightStore;

/// Compiled `fast`-mode graphs for one [`WamSpec`] and CFG on/off.
pub struct FastMode {
    pub spec: WamSpec,
    /// The graphs batch the unguided branch (guidance scale ≠ 1).
    pub cfg_on: bool,
    cfg: WamConfig,
    graphs: Linked,
    /// The two graphs as built (for `sgwam graph`).
    pub video_graph: Graph,
    pub step_graph: Graph,
    /// The video pass ran since compile (the step graph's K/V are valid).
    primed: bool,
}

/// What one action sampling run did.
pub struct FastOutput {
    pub sample: SampleOutput,
    /// Device work per denoising step (dispatches, submits, bytes uploaded), where counted.
    pub per_step: Option<DeviceCounters>,
}

impl FastMode {
    pub fn new(backend: &dyn Backend, cfg: &WamConfig, weights: &WeightStore, spec: &WamSpec, cfg_on: bool) -> Result<Self> {
        if cfg_on && spec.guidance_tokens.is_none() {
            bail!(Input, "fast mode: CFG needs guidance tokens");
        }
        let video = if cfg_on { build_video_kv_cfg_graph(cfg, weights, spec)? } else { build_video_kv_graph(cfg, weights, spec)? };
        let step = build_action_step_graph(cfg, weights, spec, if cfg_on { 2 } else { 1 })?;
        let linked: Vec<String> = (0..cfg.transformer.num_layers).flat_map(|i| [names::video_k(i), names::video_v(i)]).collect();
        let graphs = backend.compile_linked(&video, &step, &linked, weights)?;
        Ok(FastMode { spec: spec.clone(), cfg_on, cfg: cfg.clone(), graphs, video_graph: video, step_graph: step, primed: false })
    }

    /// The video pass over the conditioning latents; its timestep is forced to 0 (clean tokens).
    pub fn video_pass(&mut self, video: &VideoInputs) -> Result<()> {
        let n = if self.spec.per_token_timestep { self.spec.video_keys() } else { self.spec.views };
        let v = VideoInputs { timestep: vec![0.0; n], ..video.clone() };
        self.primed = false;
        self.graphs.producer.run(&video_inputs(&self.spec, &v)?)?;
        self.primed = true;
        Ok(())
    }

    /// N Euler steps from `noise` (H × A) along `sigmas` (N + 1 values) with guidance scale `w`
    /// (`w ≠ 1` needs a CFG-compiled mode). `state` is the normalized robot state (S values).
    pub fn sample(&mut self, state: &[f32], noise: Vec<f32>, sigmas: &[f32], w: f32, record: bool) -> Result<FastOutput> {
        if !self.primed {
            bail!(Input, "fast mode: run the video pass before sampling actions");
        }
        if (w != 1.0) != self.cfg_on {
            bail!(Input, "fast mode compiled with CFG {} cannot sample at guidance scale {w}", if self.cfg_on { "on" } else { "off" });
        }
        let a = &self.cfg.action_expert;
        let (h, ad, sd) = (a.action_horizon, a.action_dim, a.state_dim);
        if state.len() != sd || noise.len() != h * ad {
            bail!(Input, "fast mode: state of {} values / noise of {} (expected {sd} / {})", state.len(), noise.len(), h * ad);
        }
        let bsz = if self.cfg_on { 2 } else { 1 };
        let state_b = Tensor::new(&[bsz, sd], state.repeat(bsz))?;
        let step = &mut self.graphs.consumer;
        let before = step.device_counters();
        let mut steps = 0usize;
        let sample = sample_batched(noise, sigmas, SampleOptions { guidance_scale: w, record }, |_, tau, x, want_u| {
            steps += 1;
            let acts = Tensor::new(&[bsz, h, ad], x.repeat(bsz))?;
            let ins: Tensors = action_inputs(&state_b, &acts, &vec![tau * 1000.0; bsz])?;
            let out = step.run(&ins)?;
            let vel = out.get(names::ACTION_VELOCITY).ok_or_else(|| Error::Device("action step returned no velocity".into()))?.f32()?;
            let per = h * ad;
            let cond = vel[..per].to_vec();
            let uncond = want_u.then(|| vel[per..2 * per].to_vec());
            Ok(Guided { cond, uncond })
        })?;
        let per_step = DeviceCounters::per_step(before, step.device_counters(), steps);
        Ok(FastOutput { sample, per_step })
    }
}
