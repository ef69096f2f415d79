//! `joint` mode (SPEC §8): future video latents and the action chunk are denoised together.
//! The video stream is the conditioning frame's latents (kept clean, timestep 0) followed by the
//! future latent frames (noisy, timestep τ_video); both streams take the same number of steps,
//! each on its own schedule (LTX's resolution-shifted one for video, the action shift for
//! actions). The blocks' text and guidance K/V depend only on the instruction and Z: a context
//! graph computes them once per chunk and leaves them where the step graph reads them (device
//! memory on wgpu). With CFG one step graph runs the guided and the unguided pass over a shared
//! embedding.

use crate::backend::linked::Linked;
use crate::backend::Backend;
use crate::backend::DeviceCounters;
use crate::bail;
use crate::error::{Error, Result};
use crate::graph::Graph;
use crate::model::ltx::timestep::{sinusoid, SINUSOID_DIM};
use crate::model::wam::{action_inputs, build_context_kv_graph, build_joint_step_graph, context_kv_names, names, WamConfig, WamSpec};
use crate::sampler::{sample_streams_batched, Guided, SampleOptions, Stream, StreamsOutput};
use crate::tensor::Tensor;
use crate::tensor::Tensors;
use crate::weights::WeightStore;

/// Compiled `joint`-mode graph for one [`WamSpec`] (per-token timesteps) and CFG on/off.
pub struct JointMode {
    pub spec: WamSpec,
    pub cfg_on: bool,
    /// Tokens of the conditioning latent frame per view (the first F' = 1 frame of the grid).
    pub cond_tokens: usize,
    cfg: WamConfig,
    /// Producer: the context K/V graph; consumer: the step graph.
    graphs: Linked,
    /// The two graphs as built (for `sgwam graph`).
    pub context_graph: Graph,
    pub step_graph: Graph,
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
        let context = build_context_kv_graph(cfg, weights, spec)?;
        let step = build_joint_step_graph(cfg, weights, spec, cfg_on)?;
        let graphs = backend.compile_linked(&context, &step, &context_kv_names(cfg), weights)?;
        let cond_tokens = spec.grid.height * spec.grid.width;
        Ok(JointMode { spec: spec.clone(), cfg_on, cond_tokens, cfg: cfg.clone(), graphs, context_graph: context, step_graph: step })
    }

    /// Future latent tokens per view.
    pub fn future_tokens(&self) -> usize {
        self.spec.tokens() - self.cond_tokens
    }

    pub fn sample(&mut self, x: &JointInputs) -> Result<JointOutput> {
        let w = x.guidance_scale;
        if (w != 1.0) != self.cfg_on {
            bail!(Input, "joint mode compiled with CFG {} cannot sample at guidance scale {w}", if self.cfg_on { "on" } else { "off" });
        }
        let (v, n, n0, nf) = (self.spec.views, self.spec.tokens(), self.cond_tokens, self.future_tokens());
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
        let cond = x.cond.f32()?;
        let streams = vec![
            Stream { name: "video".into(), x: x.video_noise.clone(), sigmas: x.video_sigmas.to_vec() },
            Stream { name: "actions".into(), x: x.action_noise.clone(), sigmas: x.action_sigmas.to_vec() },
        ];
        let state = Tensor::new(&[1, sd], x.state.to_vec())?;
        // Once per chunk: the text and guidance K/V of every block.
        let mut ctx = Tensors::new();
        ctx.insert(names::TEXT_EMBEDS.into(), x.text_embeds.clone());
        ctx.insert(names::GUIDANCE.into(), x.guidance.clone());
        self.graphs.producer.run(&ctx)?;
        let text_mask = Tensor::new(&[1, x.text_mask.len()], x.text_mask.iter().map(|&m| if m != 0.0 { 1.0 } else { 0.0 }).collect())?;
        let exec = &mut self.graphs.consumer;
        let before = exec.device_counters();
        let mut steps = 0usize;
        let latents_of = |fut: &[f32]| -> Vec<f32> {
            let mut lat = Vec::with_capacity(v * n * c);
            for vi in 0..v {
                lat.extend_from_slice(&cond[vi * n0 * c..(vi + 1) * n0 * c]);
                lat.extend_from_slice(&fut[vi * nf * c..(vi + 1) * nf * c]);
            }
            lat
        };
        let out = sample_streams_batched(streams, SampleOptions { guidance_scale: w, record: x.record }, |_, taus, xs, want_u| {
            steps += 1;
            // Per token: 0 on the conditioning frame, τ_video·1000 on the future frames.
            let mut ts = Vec::with_capacity(v * n);
            for _ in 0..v {
                ts.extend(std::iter::repeat(0.0).take(n0));
                ts.extend(std::iter::repeat(taus[0] * 1000.0).take(nf));
            }
            let mut ins = Tensors::new();
            ins.insert(names::VIDEO_LATENTS.into(), Tensor::new(&[v, n, c], latents_of(&xs[0]))?);
            ins.insert(names::VIDEO_TIMESTEP_PROJ.into(), Tensor::new(&[v, n, SINUSOID_DIM], sinusoid(&ts))?);
            ins.insert(names::TEXT_MASK.into(), text_mask.clone());
            ins.extend(action_inputs(&state, &Tensor::new(&[1, h, ad], xs[1].clone())?, &[taus[1] * 1000.0])?);
            let out = exec.run(&ins)?;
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
        let video_latents = Tensor::new(&[v, n, c], latents_of(&out.x[0]))?;
        let per_step = DeviceCounters::per_step(before, exec.device_counters(), steps);
        Ok(JointOutput { streams: out, video_latents, per_step })
    }
}
