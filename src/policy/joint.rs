//! `joint` mode (SPEC §8): future video latents and the action chunk are denoised together.
//! The video stream is the conditioning frame's latents (kept clean, timestep 0) followed by the
//! future latent frames (noisy, timestep τ_video); both streams take the same number of steps,
//! each on its own schedule (LTX's resolution-shifted one for video, the action shift for
//! actions). The blocks' text and guidance K/V depend only on the instruction and Z: a context
//! graph computes them once per chunk and leaves them where the step graphs read them (device
//! memory on wgpu). With CFG the guided and the unguided pass run as one batch of 2.
//!
//! The loop runs on the device ([`JointMode::sample_on_device`]: all N steps as one graph, the
//! latents never leave the device until the final chunk is read back) or from the host
//! ([`JointMode::sample`]: `sampler.rs` calls the step graph once per step; the reference).

use std::collections::BTreeMap;

use crate::backend::linked::Linked;
use crate::backend::DeviceCounters;
use crate::backend::{Backend, Executable};
use crate::bail;
use crate::error::{Error, Result};
use crate::graph::Graph;
use crate::model::ltx::timestep::{sinusoid, SINUSOID_DIM};
use crate::model::wam::{
    action_inputs, build_context_kv_graph, build_joint_loop_graph, build_joint_step_graph, context_kv_names, names, WamConfig, WamSpec,
};
use crate::sampler::{sample_streams_batched, Guided, SampleOptions, Stream, StreamsOutput};
use crate::tensor::Tensor;
use crate::tensor::Tensors;
use crate::weights::WeightStore;

/// Compiled `joint`-mode graphs for one [`WamSpec`] (per-token timesteps) and CFG on/off.
pub struct JointMode {
    pub spec: WamSpec,
    pub cfg_on: bool,
    /// Tokens of the conditioning latent frame per view (the first F' = 1 frame of the grid).
    pub cond_tokens: usize,
    cfg: WamConfig,
    weights: WeightStore,
    /// The context K/V graph, whose outputs the step graphs read in place.
    context: Linked,
    /// The host loop's step graph, compiled on first use.
    step: Option<Box<dyn Executable>>,
    /// The device loops by step count, compiled on first use.
    loops: BTreeMap<usize, Box<dyn Executable>>,
    /// The graphs as built (for `sgwam graph`).
    pub context_graph: Graph,
    pub step_graph: Graph,
    pub loop_graphs: BTreeMap<usize, Graph>,
}

/// The per-call inputs of a joint run.
pub struct JointInputs<'a> {
    /// Conditioning latents `[V, cond_tokens, C]` (normalized, packed).
    pub cond: &'a Tensor,
    pub text_embeds: &'a Tensor,
    pub text_mask: &'a [f32],
    /// Guidance tokens `[1, Nz, D]`.
    pub guidance: &'a Tensor,
    /// Normalized state (S values).
    pub state: &'a [f32],
    /// Initial noise of the actions (H × A) and of the future latents (V × N_future × C).
    pub action_noise: Vec<f32>,
    pub video_noise: Vec<f32>,
    /// N + 1 sigmas of each stream.
    pub action_sigmas: &'a [f32],
    pub video_sigmas: &'a [f32],
    pub guidance_scale: f32,
    pub record: bool,
}

pub struct JointOutput {
    /// `x` = [video future tokens, actions]; passes / evaluations per step.
    pub streams: StreamsOutput,
    /// Final video latents `[V, N, C]` (conditioning tokens then the denoised future ones).
    pub video_latents: Tensor,
    pub per_step: Option<DeviceCounters>,
    /// Device work of the whole denoising loop (context graph included), where counted.
    pub chunk: Option<DeviceCounters>,
}

impl JointMode {
    pub fn new(backend: &dyn Backend, cfg: &WamConfig, weights: &WeightStore, spec: &WamSpec, cfg_on: bool) -> Result<Self> {
        if spec.guidance_tokens.is_none() {
            bail!(Input, "joint mode: the spec needs guidance tokens");
        }
        if !spec.per_token_timestep || spec.grid.frames < 2 {
            bail!(Input, "joint mode: needs per-token timesteps and at least 2 latent frames (conditioning + future), got {:?}", spec.grid);
        }
        let t = &cfg.transformer;
        if t.in_channels != t.out_channels {
            bail!(
                Weights,
                "joint mode: the video expert maps {} to {} channels; denoising needs them equal",
                t.in_channels,
                t.out_channels
            );
        }
        let context_graph = build_context_kv_graph(cfg, weights, spec)?;
        let step_graph = build_joint_step_graph(cfg, weights, spec, cfg_on)?;
        let context = backend.compile_producer(&context_graph, &context_kv_names(cfg), weights)?;
        let cond_tokens = spec.grid.height * spec.grid.width;
        Ok(JointMode {
            spec: spec.clone(),
            cfg_on,
            cond_tokens,
            cfg: cfg.clone(),
            weights: weights.clone(),
            context,
            step: None,
            loops: BTreeMap::new(),
            context_graph,
            step_graph,
            loop_graphs: BTreeMap::new(),
        })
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
            self.step = Some(self.context.bind(backend, &self.step_graph, &self.weights)?);
        }
        Ok(self.step.as_mut().expect("compiled above"))
    }

    fn loop_exec(&mut self, backend: &dyn Backend, steps: usize) -> Result<&mut Box<dyn Executable>> {
        if !self.loops.contains_key(&steps) {
            let g = build_joint_loop_graph(&self.cfg, &self.weights, &self.spec, steps, self.cfg_on)?;
            let exec = self.context.bind(backend, &g, &self.weights)?;
            self.loop_graphs.insert(steps, g);
            self.loops.insert(steps, exec);
        }
        Ok(self.loops.get_mut(&steps).expect("compiled above"))
    }

    /// Future latent tokens per view.
    pub fn future_tokens(&self) -> usize {
        self.spec.tokens() - self.cond_tokens
    }

    /// Checks a run's inputs and computes the context K/V of the chunk (the producer run).
    fn prepare(&mut self, x: &JointInputs) -> Result<()> {
        let w = x.guidance_scale;
        if (w != 1.0) != self.cfg_on {
            bail!(Input, "joint mode compiled with CFG {} cannot sample at guidance scale {w}", if self.cfg_on { "on" } else { "off" });
        }
        let (v, n0, nf) = (self.spec.views, self.cond_tokens, self.future_tokens());
        let c = self.cfg.transformer.in_channels;
        let a = &self.cfg.action_expert;
        let (h, ad, sd) = (a.action_horizon, a.action_dim, a.state_dim);
        if x.cond.shape != [v, n0, c] {
            bail!(Input, "joint mode: conditioning latents {:?}, expected [{v}, {n0}, {c}]", x.cond.shape);
        }
        if x.video_noise.len() != v * nf * c || x.action_noise.len() != h * ad || x.state.len() != sd {
            bail!(
                Input,
                "joint mode: video noise {} / action noise {} / state {} values, expected {} / {} / {sd}",
                x.video_noise.len(),
                x.action_noise.len(),
                x.state.len(),
                v * nf * c,
                h * ad
            );
        }
        if x.video_sigmas.len() != x.action_sigmas.len() || x.action_sigmas.len() < 2 {
            bail!(
                Input,
                "joint mode: {} video and {} action sigmas; both streams take the same steps (at least one)",
                x.video_sigmas.len(),
                x.action_sigmas.len()
            );
        }
        // Once per chunk: the text and guidance K/V of every block.
        let mut ctx = Tensors::new();
        ctx.insert(names::TEXT_EMBEDS.into(), x.text_embeds.clone());
        ctx.insert(names::GUIDANCE.into(), x.guidance.clone());
        self.context.producer.run(&ctx)?;
        Ok(())
    }

    /// The 0/1 text mask as the graphs read it.
    fn text_mask(x: &JointInputs) -> Result<Tensor> {
        Tensor::new(&[1, x.text_mask.len()], x.text_mask.iter().map(|&m| if m != 0.0 { 1.0 } else { 0.0 }).collect())
    }

    /// Conditioning tokens then the future ones per view: `[V, N, C]`.
    fn latents_of(&self, cond: &[f32], fut: &[f32]) -> Vec<f32> {
        join_latents(cond, fut, [self.spec.views, self.cond_tokens, self.future_tokens(), self.cfg.transformer.in_channels])
    }

    /// The chunk driven from the host: one step-graph run per step (`sampler.rs`).
    pub fn sample(&mut self, backend: &dyn Backend, x: &JointInputs) -> Result<JointOutput> {
        let c0 = backend.device_counters();
        self.prepare(x)?;
        let w = x.guidance_scale;
        let (v, n, n0, nf) = (self.spec.views, self.spec.tokens(), self.cond_tokens, self.future_tokens());
        let c = self.cfg.transformer.in_channels;
        let a = &self.cfg.action_expert;
        let (h, ad, sd) = (a.action_horizon, a.action_dim, a.state_dim);
        let cond = x.cond.f32()?;
        let streams = vec![
            Stream { name: "video".into(), x: x.video_noise.clone(), sigmas: x.video_sigmas.to_vec() },
            Stream { name: "actions".into(), x: x.action_noise.clone(), sigmas: x.action_sigmas.to_vec() },
        ];
        let state = Tensor::new(&[1, sd], x.state.to_vec())?;
        let text_mask = Self::text_mask(x)?;
        self.step_exec(backend)?;
        let lat_of = |fut: &[f32]| -> Vec<f32> { join_latents(cond, fut, [v, n0, nf, c]) };
        let step_in = |taus: &[f32], xs: &[Vec<f32>]| -> Result<Tensors> {
            // Per token: 0 on the conditioning frame, τ_video·1000 on the future frames.
            let mut ts = Vec::with_capacity(v * n);
            for _ in 0..v {
                ts.extend(std::iter::repeat_n(0.0, n0));
                ts.extend(std::iter::repeat_n(taus[0] * 1000.0, nf));
            }
            let mut ins = Tensors::new();
            ins.insert(names::VIDEO_LATENTS.into(), Tensor::new(&[v, n, c], lat_of(&xs[0]))?);
            ins.insert(names::VIDEO_TIMESTEP_PROJ.into(), Tensor::new(&[v, n, SINUSOID_DIM], sinusoid(&ts))?);
            ins.insert(names::TEXT_MASK.into(), text_mask.clone());
            ins.extend(action_inputs(&state, &Tensor::new(&[1, h, ad], xs[1].clone())?, &[taus[1] * 1000.0])?);
            Ok(ins)
        };
        let exec = self.step.as_mut().expect("compiled above");
        let before = exec.device_counters();
        let mut steps = 0usize;
        let out = sample_streams_batched(streams, SampleOptions { guidance_scale: w, record: x.record }, |_, taus, xs, want_u| {
            steps += 1;
            let out = exec.run(&step_in(taus, xs)?)?;
            let vs = out.get(names::VIDEO_SAMPLE).ok_or_else(|| Error::Device("joint graph returned no video sample".into()))?.f32()?;
            let av = out.get(names::ACTION_VELOCITY).ok_or_else(|| Error::Device("joint graph returned no velocity".into()))?.f32()?;
            // The future tokens' velocity of each view, from rows [branch·V + view].
            let future = |branch: usize| -> Vec<f32> {
                let mut f = Vec::with_capacity(v * nf * c);
                for vi in 0..v {
                    let r = (branch * v + vi) * n * c;
                    f.extend_from_slice(&vs[r + n0 * c..r + n * c]);
                }
                f
            };
            let per = h * ad;
            let cond = vec![future(0), av[..per].to_vec()];
            let uncond = want_u.then(|| vec![future(1), av[per..2 * per].to_vec()]);
            Ok(Guided { cond, uncond })
        })?;
        let per_step = DeviceCounters::per_step(before, exec.device_counters(), steps);
        let video_latents = Tensor::new(&[v, n, c], self.latents_of(cond, &out.x[0]))?;
        let chunk = c0.zip(backend.device_counters()).map(|(b, a)| a - b);
        Ok(JointOutput { streams: out, video_latents, per_step, chunk })
    }

    /// The chunk on the device: the context K/V, then all N steps as one graph (one upload of the
    /// chunk's inputs, one submission, one readback of the final latents and actions).
    pub fn sample_on_device(&mut self, backend: &dyn Backend, x: &JointInputs) -> Result<JointOutput> {
        let c0 = backend.device_counters();
        self.prepare(x)?;
        let steps = x.action_sigmas.len() - 1;
        let (v, n, nf) = (self.spec.views, self.spec.tokens(), self.future_tokens());
        let c = self.cfg.transformer.in_channels;
        let a = &self.cfg.action_expert;
        let (h, ad, sd) = (a.action_horizon, a.action_dim, a.state_dim);
        let mut ins = Tensors::new();
        ins.insert(names::VIDEO_COND.into(), x.cond.clone());
        ins.insert(names::VIDEO_NOISE.into(), Tensor::new(&[v, nf, c], x.video_noise.clone())?);
        ins.insert(names::VIDEO_SIGMAS.into(), Tensor::new(&[steps + 1], x.video_sigmas.to_vec())?);
        ins.insert(names::TEXT_MASK.into(), Self::text_mask(x)?);
        ins.insert(names::STATE.into(), Tensor::new(&[1, sd], x.state.to_vec())?);
        ins.insert(names::ACTIONS.into(), Tensor::new(&[1, h, ad], x.action_noise.clone())?);
        ins.insert(names::ACTION_SIGMAS.into(), Tensor::new(&[steps + 1], x.action_sigmas.to_vec())?);
        if self.cfg_on {
            ins.insert(names::CFG_SCALE.into(), Tensor::new(&[1], vec![x.guidance_scale])?);
        }
        let exec = self.loop_exec(backend, steps)?;
        let before = exec.device_counters();
        let mut out = exec.run(&ins)?;
        let after = exec.device_counters();
        let mut take = |name: &str| -> Result<Vec<f32>> {
            let t = out.remove(name).ok_or_else(|| Error::Device(format!("the joint loop returned no {name}")))?.into_f32()?;
            if let Some(i) = t.iter().position(|v| !v.is_finite()) {
                bail!(NonFinite, "joint mode: the denoised {name} is non-finite at index {i}");
            }
            Ok(t)
        };
        let (fut, act) = (take(names::VIDEO_FUTURE)?, take(names::ACTION_SAMPLE)?);
        let video_latents = Tensor::new(&[v, n, c], self.latents_of(x.cond.f32()?, &fut))?;
        let g = if self.cfg_on { 2 } else { 1 };
        let streams = StreamsOutput { x: vec![fut, act], passes: vec![1; steps], evaluations: vec![g; steps], ..Default::default() };
        let per_step = before.zip(after).map(|(b, a)| DeviceCounters::loop_step(a - b, steps));
        let chunk = c0.zip(backend.device_counters()).map(|(b, a)| a - b);
        Ok(JointOutput { streams, video_latents, per_step, chunk })
    }
}

/// Per view `[v, n0 + nf, c]`: the conditioning tokens, then the future ones.
fn join_latents(cond: &[f32], fut: &[f32], [v, n0, nf, c]: [usize; 4]) -> Vec<f32> {
    let mut lat = Vec::with_capacity(v * (n0 + nf) * c);
    for vi in 0..v {
        lat.extend_from_slice(&cond[vi * n0 * c..(vi + 1) * n0 * c]);
        lat.extend_from_slice(&fut[vi * nf * c..(vi + 1) * nf * c]);
    }
    lat
}
