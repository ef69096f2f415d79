//! The library's front door: `Policy::load(bundle, backend)` then `policy.infer(&Observation)`
//! → `ActionChunk` (SPEC §1, §8).
//!
//! One control step: the planner (Qwen3.5 over each view's image + instruction + query tokens,
//! views batched, then resamplers and gated fusion) makes the guidance tokens Z; T5 encodes the
//! instruction (cached per instruction); the VAE encodes each view's frame; then either
//! - `fast` ([`fast`]): the video expert runs once at t = 0 and keeps its per-layer K/V for the
//!   N flow-matching steps of the action expert, or
//! - `joint` ([`joint`]): future video latents and actions are denoised together, and the video
//!   can be decoded ([`video`]).
//!
//! CFG on Z batches the unguided branch into the same pass. Actions are un-normalized with the
//! bundle's statistics. Every graph is compiled on first use for its shapes and reused: the
//! planner per prompt layout, the VAE per frame size, the WAM graphs per (mode, views, latent
//! grid, CFG on/off), so a warm call allocates no device buffers.

pub mod bench;
pub mod builtin;
pub mod camera;
pub mod fast;
pub mod foresight;
pub mod guard;
pub mod joint;
pub mod memory;
pub mod params;
pub mod planner;
pub mod residency;
pub mod text_encoder;
pub mod vae;
pub mod video;

use std::collections::hash_map::Entry;
use std::collections::HashMap;
use std::hash::Hash;
use std::path::Path;
use std::time::Instant;

use crate::backend::DeviceCounters;
use crate::backend::{Backend, BackendKind};
use crate::bail;
use crate::bundle::{Bundle, Component, LoadOptions};
use crate::error::{Error, Result};
use crate::model::config::parse;
use crate::model::heads::config::HeadsConfig;
use crate::model::ltx::rope::VideoGrid;
use crate::model::ltx::{pack_latents, unpack_latents};
use crate::model::ltx_vae::{DecodeOptions, EncodeOptions, LtxVae, LtxVaeConfig};
use crate::model::qwen3_5::preprocess::{preprocess_image, PreprocessConfig};
use crate::model::qwen3_5::prompt::build_prompt_text;
use crate::model::qwen3_5::tokenizer::QwenTokenizer;
use crate::model::qwen3_5::{self, Qwen35Config};
use crate::model::t5::{T5Config, T5Tokenizer};
use crate::model::wam::{VideoInputs, WamConfig, WamSpec};
use crate::rgb_image::RgbImage;
use crate::sampler::{action_sigmas, Mode, Noise, SamplerLoop};
use crate::tensor::Tensor;
use crate::weights::WeightStore;

pub use foresight::Foresight;
pub use video::FutureVideo;

use fast::FastMode;
use joint::{JointInputs, JointMode};
use planner::{Planner, PlannerKey};
pub use residency::TextEncoderResidency;
use text_encoder::TextEncoder;
use vae::{VaeDecoder, VaeEncoder};

/// Frames `joint` mode imagines per view, the conditioning frame included (SPEC §8: 9 frames
/// → 2 latent frames with LTX's ×8 temporal compression).
pub const JOINT_FRAMES: usize = 9;

/// One observation: a frame per camera view (names as the bundle lists them), the
/// robot state (raw, un-normalized) and the instruction.
pub struct Observation {
    pub images: Vec<(String, RgbImage)>,
    pub state: Vec<f32>,
    pub instruction: String,
}

/// The result of one control step.
#[derive(Clone, Debug)]
pub struct ActionChunk {
    /// H × A actions, un-normalized, row-major.
    pub actions: Vec<f32>,
    pub horizon: usize,
    pub action_dim: usize,
    pub mode: Mode,
    /// Milliseconds per stage, in order.
    pub timings: Vec<(&'static str, f64)>,
    /// Device work per stage (same order), where counted; `gpu_ns` where device timing is on
    /// (`Backend::time_device`).
    pub stage_counters: Vec<(&'static str, DeviceCounters)>,
    /// The guidance tokens Z [1, V·K·P, D] (the semantic foresight in video-expert space).
    pub guidance: Tensor,
    /// F_tg / F_spa when asked for (`InferOptions::foresight`).
    pub foresight: Option<Foresight>,
    /// `joint` mode with `InferOptions::decode_video`: the decoded future frames.
    pub video: Option<FutureVideo>,
    /// `joint` mode: the denoised video latents `[V, N, C]` (normalized, packed in (f, h, w)
    /// order; the conditioning frame's tokens first, then the future frames').
    pub video_latents: Option<Tensor>,
    /// Model passes over the denoising steps (one per step: CFG's unguided branch is batched
    /// into the same pass).
    pub action_passes: usize,
    /// Velocity fields evaluated (1 per step, 2 with CFG).
    pub evaluations: usize,
    /// Where the denoising loop ran.
    pub sampler_loop: SamplerLoop,
    /// Device work per denoising step (dispatches, submits, bytes up / down), where counted (wgpu).
    /// The device loop uploads, submits and reads back once per chunk: its per-step work is its
    /// dispatches over N.
    pub per_step: Option<DeviceCounters>,
    /// Device work of the denoising stage (video pass or context K/V included), where counted.
    pub denoise: Option<DeviceCounters>,
    /// Device work of the whole control step, where counted.
    pub per_chunk: Option<DeviceCounters>,
}

/// Sampling overrides for one call (defaults from the bundle).
#[derive(Clone, Debug, Default)]
pub struct InferOptions {
    pub mode: Option<Mode>,
    pub num_steps: Option<usize>,
    pub guidance_scale: Option<f32>,
    pub seed: Option<u64>,
    /// The initial action noise (H × A, normalized space) instead of drawing it from the seed:
    /// for goldens and for callers that bring their own noise.
    pub noise: Option<Vec<f32>>,
    /// `joint` mode: the initial noise of the future video latents (`[V, N_future, C]`, packed in
    /// (f, h, w) order, normalized space) instead of drawing it from the seed.
    pub video_noise: Option<Vec<f32>>,
    /// Return F_tg / F_spa.
    pub foresight: bool,
    /// `joint` mode: decode the future latents to frames with the VAE.
    pub decode_video: bool,
    /// Where the denoising loop runs (default: on the device on wgpu, the host sampler on the
    /// CPU reference).
    pub sampler_loop: Option<SamplerLoop>,
}

/// What the WAM graphs are compiled for.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
struct WamKey {
    views: usize,
    /// Latent (F', H', W') of each view.
    grid: [usize; 3],
    cfg_on: bool,
}

pub struct Policy {
    backend: Box<dyn Backend>,
    pub bundle: Bundle,
    qwen: Qwen35Config,
    planner_weights: WeightStore,
    preprocess: PreprocessConfig,
    tokenizer: QwenTokenizer,
    heads: HeadsConfig,
    wam: WamConfig,
    t5: TextEncoder,
    vae: LtxVae,
    planners: HashMap<PlannerKey, Planner>,
    encoders: HashMap<[usize; 3], VaeEncoder>,
    decoders: HashMap<[usize; 3], VaeDecoder>,
    fast: HashMap<WamKey, FastMode>,
    joint: HashMap<WamKey, JointMode>,
    /// Whether the text encoder's device copy goes after each new instruction (`residency`).
    evict_text_encoder: bool,
    on_stage: Option<StageHook>,
}

/// The compiled value of `key`, built by `make` on first use.
fn cached<K: Eq + Hash, V>(map: &mut HashMap<K, V>, key: K, make: impl FnOnce() -> Result<V>) -> Result<&mut V> {
    Ok(match map.entry(key) {
        Entry::Occupied(e) => e.into_mut(),
        Entry::Vacant(e) => e.insert(make()?),
    })
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// The start of a stage: the time and the device's counters.
struct Mark {
    t: Instant,
    counters: Option<DeviceCounters>,
}

impl Mark {
    fn now(be: &dyn Backend) -> Mark {
        Mark { t: Instant::now(), counters: be.device_counters() }
    }
}

/// Called with each stage's name as it starts (`Policy::on_stage`).
pub type StageHook = std::sync::Arc<dyn Fn(&str) + Send + Sync>;

/// Each stage's wall time and device work, in order.
#[derive(Default)]
struct Stages {
    timings: Vec<(&'static str, f64)>,
    counters: Vec<(&'static str, DeviceCounters)>,
    on_stage: Option<StageHook>,
}

impl Stages {
    /// The start of stage `name`, announced to the hook.
    fn begin(&self, be: &dyn Backend, name: &str) -> Mark {
        if let Some(f) = &self.on_stage {
            f(name);
        }
        Mark::now(be)
    }
    fn end(&mut self, be: &dyn Backend, name: &'static str, start: Mark) {
        self.timings.push((name, ms(start.t)));
        if let (Some(b), Some(a)) = (start.counters, be.device_counters()) {
            self.counters.push((name, a - b));
        }
    }
}

impl Policy {
    /// Loads and validates a bundle (tensor names and shapes against each component's
    /// parameter list, NaN/Inf, statistics) and prepares the components.
    pub fn load(dir: &Path, backend: Box<dyn Backend>) -> Result<Policy> {
        let expected = |c: Component, v: &serde_json::Value| crate::policy::params::component_params(c, v);
        let bundle = Bundle::load(dir, &LoadOptions { check_finite: true, expected: Some(&expected), ..LoadOptions::default() })?;
        let qwen = Qwen35Config::from_json(bundle.config(Component::Planner), "bundle planner config")?;
        let mut planner_weights = bundle.store(Component::Planner).clone();
        qwen3_5::prepare_weights(&mut planner_weights, &qwen)?;
        // The planner-side SG-WAM heads (query tokens, resamplers, fusion) live with the WAM.
        planner_weights.merge_from(bundle.store(Component::Wam));
        let preprocess = PreprocessConfig::from_json(bundle.preprocessor(), "bundle preprocessor config")?;
        let tok_path =
            bundle.tokenizer_path(Component::Planner).ok_or_else(|| Error::Weights("bundle: planner has no tokenizer".into()))?;
        let tokenizer = QwenTokenizer::from_file(&tok_path)?;
        let wam_json = bundle.config(Component::Wam);
        let heads = HeadsConfig::from_json(wam_json, "bundle wam config")?;
        let wam = WamConfig::from_json(wam_json, "bundle wam config")?;
        let t5_cfg: T5Config = parse(bundle.config(Component::TextEncoder), "bundle text_encoder config")?;
        t5_cfg.validate()?;
        let t5_tok_path =
            bundle.tokenizer_path(Component::TextEncoder).ok_or_else(|| Error::Weights("bundle: text encoder has no tokenizer".into()))?;
        let t5_tok = T5Tokenizer::from_file(&t5_tok_path, &t5_cfg)?;
        let t5 = TextEncoder::from_parts(t5_cfg, bundle.store(Component::TextEncoder).clone(), t5_tok)?;
        let vae_cfg: LtxVaeConfig = parse(bundle.config(Component::Vae), "bundle vae config")?;
        let vae = LtxVae::from_store(vae_cfg, bundle.store(Component::Vae).clone())?;
        camera::check_fits(&bundle.vae_frame, &vae)?;
        if bundle.dims.action_dim != wam.action_expert.action_dim || bundle.dims.state_dim != wam.action_expert.state_dim {
            bail!(Weights, "bundle: dims {:?} disagree with the wam config", bundle.dims);
        }
        if vae.latent_channels() != wam.transformer.in_channels {
            bail!(
                Weights,
                "bundle: the VAE makes {} latent channels, the video expert reads {}",
                vae.latent_channels(),
                wam.transformer.in_channels
            );
        }
        Ok(Policy {
            backend,
            bundle,
            qwen,
            planner_weights,
            preprocess,
            tokenizer,
            heads,
            wam,
            t5,
            vae,
            planners: HashMap::new(),
            encoders: HashMap::new(),
            decoders: HashMap::new(),
            fast: HashMap::new(),
            joint: HashMap::new(),
            evict_text_encoder: false,
            on_stage: None,
        }
        .with_text_encoder_residency(TextEncoderResidency::Auto))
    }

    /// Sets when the text encoder's device weights are evicted (see `residency`); `Auto` decides
    /// from the bundle's weight bytes, the device and the host's memory.
    pub fn with_text_encoder_residency(mut self, r: TextEncoderResidency) -> Policy {
        self.evict_text_encoder = r.evicts(self.weight_bytes(), self.backend.shares_host_memory(), memory::host_memory_bytes());
        self
    }

    /// The bundle's weights as stored, all components.
    pub fn weight_bytes(&self) -> u64 {
        Component::ALL.iter().map(|&c| self.bundle.store(c).nbytes()).sum()
    }

    /// Calls `f` with each stage's name (planner, text, vae, video, actions, joint, decode) as it
    /// starts: a full-size stage on a CPU adapter runs for minutes, and a CLI should say which.
    pub fn on_stage(&mut self, f: impl Fn(&str) + Send + Sync + 'static) {
        self.on_stage = Some(std::sync::Arc::new(f));
    }

    /// Removes the `on_stage` hook.
    pub fn clear_on_stage(&mut self) {
        self.on_stage = None;
    }

    /// Whether the text encoder is evicted after each new instruction.
    pub fn evicts_text_encoder(&self) -> bool {
        self.evict_text_encoder
    }

    /// Compiles (and runs once) every graph a call with `opts` makes for observations shaped
    /// like `obs` (its views, frame size and instruction length; the instruction's T5 states are
    /// cached too), so the next such `infer` is as fast as the tenth. The compiled pipelines go
    /// to the on-disk pipeline cache where the adapter has one.
    pub fn warm_up(&mut self, obs: &Observation, opts: &InferOptions) -> Result<ActionChunk> {
        self.infer(obs, opts)
    }

    /// The planner graphs compiled so far (one per prompt layout).
    pub fn planner_graphs(&self) -> Vec<&crate::graph::Graph> {
        self.planners.values().map(|p| &p.graph).collect()
    }

    /// Every model graph compiled so far, named (planner, fast-mode video-KV and action-step,
    /// joint-mode context and step), for `sgwam graph`. The VAE's graphs are not listed.
    pub fn graphs(&self) -> Vec<(String, &crate::graph::Graph)> {
        let mut out: Vec<(String, &crate::graph::Graph)> = self.planners.values().map(|p| ("planner".to_string(), &p.graph)).collect();
        let cfg = |on: bool| if on { " (cfg)" } else { "" };
        for f in self.fast.values() {
            out.push((format!("fast.video_kv{}", cfg(f.cfg_on)), &f.video_graph));
            out.push((format!("fast.action_step{}", cfg(f.cfg_on)), &f.step_graph));
            out.extend(f.loop_graphs.iter().map(|(n, g)| (format!("fast.loop{} ({n} steps)", cfg(f.cfg_on)), g)));
        }
        for j in self.joint.values() {
            out.push((format!("joint.context_kv{}", cfg(j.cfg_on)), &j.context_graph));
            out.push((format!("joint.step{}", cfg(j.cfg_on)), &j.step_graph));
            out.extend(j.loop_graphs.iter().map(|(n, g)| (format!("joint.loop{} ({n} steps)", cfg(j.cfg_on)), g)));
        }
        out
    }

    pub fn backend_name(&self) -> String {
        self.backend.name()
    }

    fn check(&self, obs: &Observation, opts: &InferOptions) -> Result<()> {
        let cams = self.bundle.cameras();
        if obs.images.len() != cams.len() {
            bail!(Input, "observation has {} images, the bundle expects {} views: {}", obs.images.len(), cams.len(), cams.join(", "));
        }
        for (i, (name, _)) in obs.images.iter().enumerate() {
            if !cams.contains(name) {
                bail!(Input, "unknown camera view {name:?}; the bundle's views: {}", cams.join(", "));
            }
            if obs.images[..i].iter().any(|(n, _)| n == name) {
                bail!(Input, "camera view {name:?} given twice");
            }
        }
        let s = self.wam.action_expert.state_dim;
        if obs.state.len() != s {
            bail!(Input, "state has {} values, the bundle expects {s}", obs.state.len());
        }
        if let Some(i) = obs.state.iter().position(|x| !x.is_finite()) {
            bail!(NonFinite, "state value {i} is {}", obs.state[i]);
        }
        if obs.instruction.trim().is_empty() {
            bail!(Input, "empty instruction");
        }
        let first = &obs.images[0].1;
        for (name, im) in &obs.images {
            if im.h == 0 || im.w == 0 || im.data.len() != im.h * im.w * 3 {
                bail!(Input, "view {name}: image of {}×{} with {} bytes", im.h, im.w, im.data.len());
            }
            if (im.h, im.w) != (first.h, first.w) {
                bail!(Input, "view {name}: {}×{}; all views must share one size ({}×{})", im.h, im.w, first.h, first.w);
            }
        }
        if let Some(w) = opts.guidance_scale {
            if !w.is_finite() {
                bail!(Input, "guidance scale {w} is not finite");
            }
        }
        if opts.num_steps == Some(0) {
            bail!(Input, "num_steps must be at least 1");
        }
        Ok(())
    }

    /// One control step: planner → text → VAE → fast or joint denoising → un-normalized actions.
    pub fn infer(&mut self, obs: &Observation, opts: &InferOptions) -> Result<ActionChunk> {
        self.check(obs, opts)?;
        guard::check_request(self, obs, opts)?;
        let c0 = self.backend.device_counters();
        let run = self.resolve(opts)?;
        let state = self.bundle.normalize_state(&obs.state)?;
        let images = self.views_in_bundle_order(obs);
        let mut stages = Stages { on_stage: self.on_stage.clone(), ..Stages::default() };

        let t = stages.begin(self.backend.as_ref(), "planner");
        let pl = self.plan(&images, &obs.instruction)?;
        stages.end(self.backend.as_ref(), "planner", t);

        let t = stages.begin(self.backend.as_ref(), "text");
        let (text, mask) = self.t5.encode(self.backend.as_ref(), &obs.instruction)?;
        let text = TextContext { mask: mask.f32()?.to_vec(), embeds: text };
        if self.evict_text_encoder {
            self.t5.evict(self.backend.as_ref());
        }
        stages.end(self.backend.as_ref(), "text", t);

        let t = stages.begin(self.backend.as_ref(), "vae");
        let (cond, frame) = self.encode_frames(&images)?;
        stages.end(self.backend.as_ref(), "vae", t);

        let ctx = StepContext { guidance: &pl.guidance, text, cond, frame, state };
        let out = match run.mode {
            Mode::Fast => self.run_fast(&ctx, &run, &mut stages)?,
            Mode::Joint => self.run_joint(&ctx, &run, opts, &mut stages)?,
        };
        guard::check_actions(&out.actions, self.wam.action_expert.action_dim, run.guidance_scale)?;
        let actions = self.bundle.unnormalize_actions(&out.actions)?;
        if let Some(i) = actions.iter().position(|x| !x.is_finite()) {
            bail!(NonFinite, "the model produced a non-finite action at {i}: check the bundle's weights");
        }
        let a = &self.wam.action_expert;
        let foresight = opts.foresight.then_some(Foresight { f_tg: pl.f_tg, f_spa: pl.f_spa, grid: self.heads.grid });
        Ok(ActionChunk {
            actions,
            horizon: a.action_horizon,
            action_dim: a.action_dim,
            mode: run.mode,
            timings: stages.timings,
            stage_counters: stages.counters,
            guidance: pl.guidance,
            foresight,
            video: out.video,
            video_latents: out.video_latents,
            action_passes: out.passes,
            evaluations: out.evaluations,
            sampler_loop: run.sampler_loop,
            per_step: out.per_step,
            denoise: out.denoise,
            per_chunk: c0.zip(self.backend.device_counters()).map(|(b, a)| a - b),
        })
    }

    /// The call's sampling settings (options over the bundle's defaults) and its action noise.
    fn resolve(&self, opts: &InferOptions) -> Result<RunSettings> {
        let mode = opts.mode.unwrap_or(self.bundle.sampler.mode);
        if opts.decode_video && mode != Mode::Joint {
            bail!(Input, "decode_video needs joint mode (fast mode does not denoise the video)");
        }
        if opts.video_noise.is_some() && mode != Mode::Joint {
            bail!(Input, "video_noise needs joint mode (fast mode does not denoise the video)");
        }
        let steps = opts.num_steps.unwrap_or(self.bundle.sampler.num_steps);
        let seed = opts.seed.unwrap_or(self.bundle.sampler.seed);
        let a = &self.wam.action_expert;
        let ha = a.action_horizon * a.action_dim;
        let action_noise = match &opts.noise {
            Some(n) if n.len() != ha => bail!(Input, "noise has {} values, the action chunk has H × A = {ha}", n.len()),
            Some(n) if n.iter().any(|x| !x.is_finite()) => bail!(NonFinite, "the given noise has a non-finite value"),
            Some(n) => n.clone(),
            None => Noise::stream(seed, 0).normal_vec(ha),
        };
        Ok(RunSettings {
            mode,
            steps,
            guidance_scale: opts.guidance_scale.unwrap_or(self.bundle.sampler.guidance_scale),
            seed,
            action_noise,
            action_sigmas: action_sigmas(steps, self.bundle.sampler.action_shift)?,
            sampler_loop: opts.sampler_loop.unwrap_or(match self.backend.kind() {
                BackendKind::Cpu => SamplerLoop::Host,
                BackendKind::Wgpu => SamplerLoop::Device,
            }),
        })
    }

    /// The observation's frames in the bundle's camera order (`check` made sure each is there).
    fn views_in_bundle_order<'o>(&self, obs: &'o Observation) -> Vec<&'o RgbImage> {
        self.bundle.cameras().iter().filter_map(|c| obs.images.iter().find(|(n, _)| n == c).map(|(_, im)| im)).collect()
    }

    /// Planner stage: each view's pixels + the prompt with query tokens → Z, F_tg, F_spa.
    fn plan(&mut self, images: &[&RgbImage], instruction: &str) -> Result<planner::PlannerOut> {
        let cams = self.bundle.cameras();
        let mut pixels = vec![];
        let mut grid0 = None;
        for (im, cam) in images.iter().zip(cams) {
            let pv = preprocess_image(im, &self.preprocess).map_err(|e| Error::Input(format!("view {cam}: {e}")))?;
            grid0.get_or_insert(pv.grids[0]);
            pixels.extend(pv.data);
        }
        let grid0 = grid0.ok_or_else(|| Error::Input("observation has no images".into()))?;
        let prompt = build_prompt_text(&self.tokenizer, &[grid0], self.preprocess.merge_size, instruction)?
            .with_queries(self.heads.query_layout())?;
        let key = PlannerKey::new(images.len(), grid0, &prompt);
        let planner = cached(&mut self.planners, key.clone(), || {
            Planner::new(self.backend.as_ref(), &self.qwen, &self.heads, &self.planner_weights, &key, &prompt)
        })?;
        guard::check_graph_memory(&planner.graph, "planner")?;
        let rows = pixels.len() / self.qwen.vision.patch_dim();
        planner.run(&prompt.input_ids_i32(), Tensor::new(&[rows, self.qwen.vision.patch_dim()], pixels)?)
    }

    /// VAE stage: each view's frame → normalized conditioning latents packed [V, N0, C], and the
    /// frame size they were encoded at.
    fn encode_frames(&mut self, images: &[&RgbImage]) -> Result<(Tensor, [usize; 2])> {
        let (vh, vw) = (self.bundle.vae_frame.height, self.bundle.vae_frame.width);
        let fdims = [1, vh, vw];
        let enc =
            cached(&mut self.encoders, fdims, || VaeEncoder::new(&self.vae, self.backend.as_ref(), fdims, &EncodeOptions::default()))?;
        let mut packed = vec![];
        for im in images {
            let z = enc.encode(&Tensor::new(&[1, 3, 1, vh, vw], camera::vae_input(im, &self.bundle.vae_frame)?)?)?;
            packed.extend_from_slice(pack_latents(&z)?.f32()?);
        }
        let (v, c) = (images.len(), self.vae.latent_channels());
        Ok((Tensor::new(&[v, packed.len() / (v * c), c], packed)?, [vh, vw]))
    }

    /// What the WAM graphs of `lat` are built for.
    fn wam_spec(&self, ctx: &StepContext, lat: [usize; 3], per_token_timestep: bool) -> WamSpec {
        let d = ctx.guidance.shape.last().copied().unwrap_or(1);
        WamSpec {
            views: ctx.cond.shape[0],
            grid: VideoGrid::new(lat[0], lat[1], lat[2]),
            text_len: ctx.text.embeds.shape[1],
            guidance_tokens: Some(ctx.guidance.numel() / d),
            per_token_timestep,
        }
    }

    /// `fast` mode: the video pass at t = 0 (K/V kept for the steps), then the action steps.
    fn run_fast(&mut self, ctx: &StepContext, run: &RunSettings, stages: &mut Stages) -> Result<Denoised> {
        let [vh, vw] = ctx.frame;
        let lat = self.vae.latent_dims([1, vh, vw])?;
        let cfg_on = run.guidance_scale != 1.0;
        let spec = self.wam_spec(ctx, lat, false);
        let t = stages.begin(self.backend.as_ref(), "video");
        let c0 = self.backend.device_counters();
        let f = cached(&mut self.fast, WamKey { views: spec.views, grid: lat, cfg_on }, || {
            FastMode::new(self.backend.as_ref(), &self.wam, self.bundle.store(Component::Wam), &spec, cfg_on)
        })?;
        guard::check_graph_memory(&f.video_graph, "fast video pass")?;
        f.video_pass(&VideoInputs {
            latents: ctx.cond.clone(),
            timestep: vec![0.0; spec.views],
            text_embeds: ctx.text.embeds.clone(),
            text_mask: ctx.text.mask.clone(),
            guidance: Some(ctx.guidance.clone()),
        })?;
        let be = self.backend.as_ref();
        stages.end(be, "video", t);
        let t = stages.begin(be, "actions");
        let (noise, sigmas, w) = (run.action_noise.clone(), &run.action_sigmas, run.guidance_scale);
        let out = match run.sampler_loop {
            SamplerLoop::Host => f.sample(be, &ctx.state, noise, sigmas, w, false)?,
            SamplerLoop::Device => f.sample_on_device(be, &ctx.state, noise, sigmas, w)?,
        };
        stages.end(be, "actions", t);
        let s = out.sample;
        Ok(Denoised {
            actions: s.x,
            passes: s.passes.iter().sum(),
            evaluations: s.evaluations.iter().sum(),
            per_step: out.per_step,
            denoise: c0.zip(be.device_counters()).map(|(b, a)| a - b),
            video: None,
            video_latents: None,
        })
    }

    /// `joint` mode: future video latents and actions denoised together; optionally decoded.
    fn run_joint(&mut self, ctx: &StepContext, run: &RunSettings, opts: &InferOptions, stages: &mut Stages) -> Result<Denoised> {
        let [vh, vw] = ctx.frame;
        let lat = self.vae.latent_dims([JOINT_FRAMES, vh, vw])?;
        let cfg_on = run.guidance_scale != 1.0;
        let spec = self.wam_spec(ctx, lat, true);
        let c_lat = self.vae.latent_channels();
        let t = stages.begin(self.backend.as_ref(), "joint");
        let j = cached(&mut self.joint, WamKey { views: spec.views, grid: lat, cfg_on }, || {
            JointMode::new(self.backend.as_ref(), &self.wam, self.bundle.store(Component::Wam), &spec, cfg_on)
        })?;
        guard::check_graph_memory(&j.step_graph, "joint step")?;
        let nf = j.future_tokens();
        let vsig = self.bundle.scheduler.sigmas(run.steps, lat.iter().product())?;
        let nv = spec.views * nf * c_lat;
        let video_noise = match &opts.video_noise {
            Some(n) if n.len() != nv => {
                bail!(Input, "video_noise has {} values, the future latents have V × N_future × C = {nv}", n.len())
            }
            Some(n) if n.iter().any(|x| !x.is_finite()) => bail!(NonFinite, "the given video noise has a non-finite value"),
            Some(n) => n.clone(),
            None => Noise::stream(run.seed, 1).normal_vec(nv),
        };
        let inputs = JointInputs {
            cond: &ctx.cond,
            text_embeds: &ctx.text.embeds,
            text_mask: &ctx.text.mask,
            guidance: ctx.guidance,
            state: &ctx.state,
            action_noise: run.action_noise.clone(),
            video_noise,
            action_sigmas: &run.action_sigmas,
            video_sigmas: &vsig,
            guidance_scale: run.guidance_scale,
            record: false,
        };
        let be = self.backend.as_ref();
        let out = match run.sampler_loop {
            SamplerLoop::Host => j.sample(be, &inputs)?,
            SamplerLoop::Device => j.sample_on_device(be, &inputs)?,
        };
        stages.end(be, "joint", t);
        let video = if opts.decode_video {
            let t = stages.begin(self.backend.as_ref(), "decode");
            let v = self.decode_future(&out.video_latents, lat)?;
            stages.end(self.backend.as_ref(), "decode", t);
            Some(v)
        } else {
            None
        };
        let s = out.streams;
        let actions = s.x.into_iter().nth(1).unwrap_or_default();
        Ok(Denoised {
            actions,
            passes: s.passes.iter().sum(),
            evaluations: s.evaluations.iter().sum(),
            per_step: out.per_step,
            denoise: out.chunk,
            video,
            video_latents: Some(out.video_latents),
        })
    }

    /// Decodes each view's denoised future latents (packed [V, N, C]) to frames.
    fn decode_future(&mut self, latents: &Tensor, lat: [usize; 3]) -> Result<FutureVideo> {
        let c_lat = self.vae.latent_channels();
        let dec = cached(&mut self.decoders, lat, || VaeDecoder::new(&self.vae, self.backend.as_ref(), lat, &DecodeOptions::default()))?;
        let per_view = lat.iter().product::<usize>() * c_lat;
        let all = unpack_latents(latents, lat)?;
        let (mut views, mut decoded) = (vec![], vec![]);
        for (vi, cam) in self.bundle.cameras().iter().enumerate() {
            let z = Tensor::new(&[1, c_lat, lat[0], lat[1], lat[2]], all.f32()?[vi * per_view..(vi + 1) * per_view].to_vec())?;
            let d = dec.decode(&z)?;
            views.push((cam.clone(), video::frames_of(&d)?));
            decoded.push(d);
        }
        Ok(FutureVideo { views, decoded })
    }
}

/// One call's resolved sampling settings.
struct RunSettings {
    mode: Mode,
    steps: usize,
    guidance_scale: f32,
    seed: u64,
    /// H × A initial action noise (normalized space).
    action_noise: Vec<f32>,
    action_sigmas: Vec<f32>,
    sampler_loop: SamplerLoop,
}

/// The instruction's T5 states [1, L, d] and their 0/1 mask.
struct TextContext {
    embeds: Tensor,
    mask: Vec<f32>,
}

/// What the denoising stage conditions on.
struct StepContext<'a> {
    guidance: &'a Tensor,
    text: TextContext,
    /// Normalized conditioning latents [V, N0, C].
    cond: Tensor,
    /// (H, W) the frames were encoded at.
    frame: [usize; 2],
    /// Normalized robot state.
    state: Vec<f32>,
}

/// What a denoising stage returns.
struct Denoised {
    /// H × A, normalized space.
    actions: Vec<f32>,
    passes: usize,
    evaluations: usize,
    per_step: Option<DeviceCounters>,
    denoise: Option<DeviceCounters>,
    video: Option<FutureVideo>,
    video_latents: Option<Tensor>,
}
