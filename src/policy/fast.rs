//! `fast` mode (SPEC §8): the video expert runs once per control step on the clean conditioning
//! latents at t = 0 and leaves its per-layer K/V where the action graphs read them (device
//! memory on wgpu); then N Euler steps of the action expert, either
//! - on the device ([`FastMode::sample_on_device`]): all N steps as one graph
//!   (`model::wam::build_fast_loop_graph`), one submission and one readback of the final chunk, or
//! - from the host ([`FastMode::sample`]): `sampler.rs` calls the step graph once per step (the
//!   reference, and the CPU backend's path).
//!
//! With CFG the video graph makes `[guided; unguided]` K/V in one batch-2 pass and every step
//! runs both branches as one batch-2 pass.

use std::collections::BTreeMap;

use crate::backend::linked::Linked;
use crate::backend::DeviceCounters;
use crate::backend::{Backend, Executable};
use crate::bail;
use crate::error::{Error, Result};
use crate::graph::Graph;
use crate::model::wam::{
    action_inputs, build_action_step_graph, build_fast_loop_graph, build_video_kv_cfg_graph, build_video_kv_graph, names, video_inputs,
    VideoInputs, WamConfig, WamSpec,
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
    weights: WeightStore,
    /// The video-KV graph, whose K/V the action graphs read in place.
    video: Linked,
    /// The host loop's step graph, compiled on first use.
    step: Option<Box<dyn Executable>>,
    /// The device loops by step count, compiled on first use.
    loops: BTreeMap<usize, Box<dyn Executable>>,
    /// The graphs as built (for `sgwam graph`).
    pub video_graph: Graph,
    pub step_graph: Graph,
    pub loop_graphs: BTreeMap<usize, Graph>,
    /// The video pass ran since compile (the action graphs' K/V are valid).
    primed: bool,
}

/// What one action sampling run did.
pub struct FastOutput {
    pub sample: SampleOutput,
    /// Device work per denoising step (dispatches, submits, bytes up / down), where counted. The
    /// device loop does its single upload, submit and readback per chunk ([`Self::chunk`]), so
    /// only its dispatches repeat per step.
    pub per_step: Option<DeviceCounters>,
    /// Device work of the whole denoising loop, where counted.
    pub chunk: Option<DeviceCounters>,
}

impl FastMode {
    pub fn new(backend: &dyn Backend, cfg: &WamConfig, weights: &WeightStore, spec: &WamSpec, cfg_on: bool) -> Result<Self> {
        if cfg_on && spec.guidance_tokens.is_none() {
            bail!(Input, "fast mode: CFG needs guidance tokens");
        }
        let video_graph = if cfg_on { build_video_kv_cfg_graph(cfg, weights, spec)? } else { build_video_kv_graph(cfg, weights, spec)? };
        let step_graph = build_action_step_graph(cfg, weights, spec, if cfg_on { 2 } else { 1 })?;
        let linked: Vec<String> = (0..cfg.transformer.num_layers).flat_map(|i| [names::video_k(i), names::video_v(i)]).collect();
        let video = backend.compile_producer(&video_graph, &linked, weights)?;
        Ok(FastMode {
            spec: spec.clone(),
            cfg_on,
            cfg: cfg.clone(),
            weights: weights.clone(),
            video,
            step: None,
            loops: BTreeMap::new(),
            video_graph,
            step_graph,
            loop_graphs: BTreeMap::new(),
            primed: false,
        })
    }

    /// The video pass over the conditioning latents; its timestep is forced to 0 (clean tokens).
    pub fn video_pass(&mut self, video: &VideoInputs) -> Result<()> {
        let n = if self.spec.per_token_timestep { self.spec.video_keys() } else { self.spec.views };
        let v = VideoInputs { timestep: vec![0.0; n], ..video.clone() };
        self.primed = false;
        self.video.producer.run(&video_inputs(&self.spec, &v)?)?;
        self.primed = true;
        Ok(())
    }

    /// Compiles the device loop of `steps` steps (and the host loop's step graph with `host`)
    /// ahead of the first call, so that call runs warm.
    pub fn warm(&mut self, backend: &dyn Backend, steps: usize, host: bool) -> Result<()> {
        if host {
            self.step_exec(backend)?;
        }
        self.loop_exec(backend, steps).map(|_| ())
    }

    fn step_exec(&mut self, backend: &dyn Backend) -> Result<&mut Box<dyn Executable>> {
        if self.step.is_none() {
            self.step = Some(self.video.bind(backend, &self.step_graph, &self.weights)?);
        }
        Ok(self.step.as_mut().expect("compiled above"))
    }

    fn loop_exec(&mut self, backend: &dyn Backend, steps: usize) -> Result<&mut Box<dyn Executable>> {
        if !self.loops.contains_key(&steps) {
            let g = build_fast_loop_graph(&self.cfg, &self.weights, &self.spec, steps, self.cfg_on)?;
            let exec = self.video.bind(backend, &g, &self.weights)?;
            self.loop_graphs.insert(steps, g);
            self.loops.insert(steps, exec);
        }
        Ok(self.loops.get_mut(&steps).expect("compiled above"))
    }

    fn check(&self, state: &[f32], noise: &[f32], w: f32) -> Result<()> {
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
        Ok(())
    }

    /// N Euler steps from `noise` (H × A) along `sigmas` (N + 1 values) with guidance scale `w`
    /// (`w ≠ 1` needs a CFG-compiled mode), driven from the host: one step-graph run per step.
    /// `state` is the normalized robot state (S values).
    pub fn sample(
        &mut self,
        backend: &dyn Backend,
        state: &[f32],
        noise: Vec<f32>,
        sigmas: &[f32],
        w: f32,
        record: bool,
    ) -> Result<FastOutput> {
        self.check(state, &noise, w)?;
        let a = &self.cfg.action_expert;
        let (h, ad, sd) = (a.action_horizon, a.action_dim, a.state_dim);
        let bsz = if self.cfg_on { 2 } else { 1 };
        let state_b = Tensor::new(&[bsz, sd], state.repeat(bsz))?;
        let step = self.step_exec(backend)?;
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
        let after = step.device_counters();
        let per_step = DeviceCounters::per_step(before, after, steps);
        let chunk = before.zip(after).map(|(b, a)| a - b);
        Ok(FastOutput { sample, per_step, chunk })
    }

    /// As [`Self::sample`] (no trajectory), with all N steps run on the device as one graph: one
    /// upload of the state, noise, σ table and scale, one submission, one readback of the chunk.
    pub fn sample_on_device(
        &mut self,
        backend: &dyn Backend,
        state: &[f32],
        noise: Vec<f32>,
        sigmas: &[f32],
        w: f32,
    ) -> Result<FastOutput> {
        self.check(state, &noise, w)?;
        if sigmas.len() < 2 {
            bail!(Input, "fast mode: a schedule of {} sigmas has no step", sigmas.len());
        }
        let steps = sigmas.len() - 1;
        let a = &self.cfg.action_expert;
        let (h, ad, sd) = (a.action_horizon, a.action_dim, a.state_dim);
        let mut ins = Tensors::new();
        ins.insert(names::STATE.into(), Tensor::new(&[1, sd], state.to_vec())?);
        ins.insert(names::ACTIONS.into(), Tensor::new(&[1, h, ad], noise)?);
        ins.insert(names::ACTION_SIGMAS.into(), Tensor::new(&[steps + 1], sigmas.to_vec())?);
        if self.cfg_on {
            ins.insert(names::CFG_SCALE.into(), Tensor::new(&[1], vec![w])?);
        }
        let exec = self.loop_exec(backend, steps)?;
        let before = exec.device_counters();
        let mut out = exec.run(&ins)?;
        let after = exec.device_counters();
        let x = out.remove(names::ACTION_SAMPLE).ok_or_else(|| Error::Device("the fast loop returned no action sample".into()))?;
        let x = x.into_f32()?;
        if let Some(i) = x.iter().position(|v| !v.is_finite()) {
            bail!(NonFinite, "fast mode: the denoised action chunk is non-finite at index {i}");
        }
        let chunk = before.zip(after).map(|(b, a)| a - b);
        let per_step = chunk.map(|c| DeviceCounters::loop_step(c, steps));
        let g = if self.cfg_on { 2 } else { 1 };
        let sample = SampleOutput { x, passes: vec![1; steps], evaluations: vec![g; steps], ..Default::default() };
        Ok(FastOutput { sample, per_step, chunk })
    }
}
