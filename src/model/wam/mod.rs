//! SG-WAM's world-action model: the LTX-Video DiT (video expert) with a guidance
//! cross-attention branch in every block, coupled to an action expert through
//! joint attention (`docs/sgwam_heads.md` §6–§9, SPEC §6–§8).
//!
//! Graphs (all built from one [`WamConfig`] and a [`WamSpec`]):
//! - [`build_video_kv_graph`] (`fast` mode): the video stream alone → each layer's video K/V;
//! - [`build_action_step_graph`] (`fast` mode): one action-expert forward against cached K/V;
//! - [`build_joint_graph`] (`joint` mode): both streams together → video and action velocities;
//! - [`build_fast_loop_graph`] / [`build_joint_loop_graph`]: a chunk's whole denoising loop.
//!
//! Graph tensor names are in [`names`]; [`video_inputs`], [`action_inputs`] and [`KvCache`]
//! build the input maps from user-level values. The product drivers of the two modes are
//! `policy::fast` and `policy::joint`; the Euler loop with CFG is `sampler`.

pub mod action_expert;
pub mod denoise;
pub mod joint;

use std::path::Path;

use serde::Deserialize;

pub use denoise::{build_fast_loop_graph, build_joint_loop_graph};
pub use joint::{
    build_action_step_graph, build_context_kv_graph, build_joint_graph, build_joint_step_graph, build_video_kv_cfg_graph,
    build_video_kv_graph, context_kv_names,
};

use crate::bail;
use crate::error::{Error, Result};
use crate::model::config::{parse, read_json};
use crate::model::ltx::rope::{VideoCoords, VideoGrid};
use crate::model::ltx::timestep::{sinusoid, SINUSOID_DIM};
use crate::model::ltx::LtxConfig;
use crate::tensor::Tensor;
use crate::tensor::Tensors;
use crate::weights::WeightStore;

/// `action_expert` section of the SG-WAM `config.json`.
#[derive(Clone, Debug, Deserialize, PartialEq)]
pub struct ActionExpertConfig {
    pub hidden_size: usize,
    pub num_layers: usize,
    pub state_dim: usize,
    pub action_dim: usize,
    pub action_horizon: usize,
    #[serde(default = "d_theta")]
    pub rope_theta: f64,
    #[serde(default = "d_mult")]
    pub ffn_mult: usize,
    #[serde(default = "d_eps")]
    pub norm_eps: f64,
}

/// `sampler` section (defaults as the SPEC: fast, 10 steps, shift 5, w = 1).
#[derive(Clone, Debug, Deserialize, PartialEq)]
pub struct SamplerConfig {
    #[serde(default = "d_mode")]
    pub mode: String,
    #[serde(default = "d_steps")]
    pub num_steps: usize,
    #[serde(default = "d_shift")]
    pub action_shift: f64,
    #[serde(default = "d_w")]
    pub guidance_scale: f64,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        SamplerConfig { mode: d_mode(), num_steps: d_steps(), action_shift: d_shift(), guidance_scale: d_w() }
    }
}

fn d_theta() -> f64 {
    10000.0
}
fn d_mult() -> usize {
    4
}
fn d_eps() -> f64 {
    1e-6
}
fn d_mode() -> String {
    "fast".into()
}
fn d_steps() -> usize {
    10
}
fn d_shift() -> f64 {
    5.0
}
fn d_w() -> f64 {
    1.0
}
fn d_true() -> bool {
    true
}
fn d_scale() -> [f64; 3] {
    [8.0 / 25.0, 32.0, 32.0]
}

#[derive(Deserialize)]
struct RawWam {
    #[serde(default)]
    model_type: Option<String>,
    #[serde(default = "d_true")]
    guidance_branch: bool,
    #[serde(default = "d_scale")]
    rope_interpolation_scale: [f64; 3],
    action_expert: ActionExpertConfig,
    #[serde(default)]
    sampler: SamplerConfig,
}

/// The parts of the SG-WAM `config.json` the world-action model reads.
#[derive(Clone, Debug, PartialEq)]
pub struct WamConfig {
    /// The `transformer` section (diffusers `LTXVideoTransformer3DModel` kwargs).
    pub transformer: LtxConfig,
    /// Blocks carry `attn_guid`.
    pub guidance_branch: bool,
    pub rope_interpolation_scale: [f32; 3],
    pub action_expert: ActionExpertConfig,
    pub sampler: SamplerConfig,
}

impl WamConfig {
    pub fn from_json(v: &serde_json::Value, what: &str) -> Result<Self> {
        let raw: RawWam = parse(v, what)?;
        if let Some(mt) = &raw.model_type {
            if mt != "sgwam" {
                bail!(Weights, "{what}: model_type {mt:?}, expected \"sgwam\"");
            }
        }
        let t = v.get("transformer").ok_or_else(|| Error::Weights(format!("{what}: no \"transformer\" section")))?;
        let transformer = LtxConfig::from_json(t, &format!("{what}: transformer"))?;
        let s = raw.rope_interpolation_scale;
        let c = WamConfig {
            transformer,
            guidance_branch: raw.guidance_branch,
            rope_interpolation_scale: [s[0] as f32, s[1] as f32, s[2] as f32],
            action_expert: raw.action_expert,
            sampler: raw.sampler,
        };
        c.validate(what)?;
        Ok(c)
    }

    /// Reads `config.json` (a file, or a folder holding one).
    pub fn load(path: &Path) -> Result<Self> {
        let p = if path.is_dir() { path.join("config.json") } else { path.to_path_buf() };
        Self::from_json(&read_json(&p)?, &p.display().to_string())
    }

    pub fn validate(&self, what: &str) -> Result<()> {
        let a = &self.action_expert;
        if a.num_layers != self.transformer.num_layers {
            bail!(
                Weights,
                "{what}: action_expert.num_layers {} must equal transformer.num_layers {} (one action block per video block)",
                a.num_layers,
                self.transformer.num_layers
            );
        }
        if a.hidden_size == 0 || a.state_dim == 0 || a.action_dim == 0 || a.action_horizon == 0 || a.ffn_mult == 0 {
            bail!(Weights, "{what}: action_expert sizes must be positive: {a:?}");
        }
        if !self.transformer.attention_head_dim.is_multiple_of(2) {
            bail!(Weights, "{what}: attention_head_dim {} must be even for the action rope", self.transformer.attention_head_dim);
        }
        if [a.rope_theta, a.norm_eps].iter().any(|x| x.is_nan() || *x <= 0.0) {
            bail!(Weights, "{what}: action_expert.rope_theta and norm_eps must be positive");
        }
        let s = &self.sampler;
        if s.mode != "fast" && s.mode != "joint" {
            bail!(Weights, "{what}: sampler.mode {:?} (\"fast\" or \"joint\")", s.mode);
        }
        if s.num_steps == 0 || s.action_shift.is_nan() || s.action_shift <= 0.0 || !s.guidance_scale.is_finite() {
            bail!(
                Weights,
                "{what}: sampler num_steps {} / action_shift {} / guidance_scale {} out of range",
                s.num_steps,
                s.action_shift,
                s.guidance_scale
            );
        }
        Ok(())
    }

    /// Video width D.
    pub fn dim(&self) -> usize {
        self.transformer.dim()
    }

    /// The `sgwam-2b` preset of docs/sgwam_heads.md §1: LTX-Video 2B (28 × 2048, 32 × 64) +
    /// guidance, action expert 28 × 1024, H × A = 36 × 7, state 8.
    pub fn sgwam_2b() -> Self {
        WamConfig {
            transformer: LtxConfig::ltx_2b(),
            guidance_branch: true,
            rope_interpolation_scale: [0.32, 32.0, 32.0],
            action_expert: ActionExpertConfig {
                hidden_size: 1024,
                num_layers: 28,
                state_dim: 8,
                action_dim: 7,
                action_horizon: 36,
                rope_theta: 10000.0,
                ffn_mult: 4,
                norm_eps: 1e-6,
            },
            sampler: SamplerConfig::default(),
        }
    }
}

/// Loads an SG-WAM bundle folder: `config.json` and the weights (`golden.weights` of a golden
/// case's config when present, else `model.safetensors` / its shards / every `*.safetensors`).
pub fn load_bundle(dir: &Path) -> Result<(WamConfig, WeightStore)> {
    let cfg_path = dir.join("config.json");
    let v = read_json(&cfg_path)?;
    let cfg = WamConfig::from_json(&v, &cfg_path.display().to_string())?;
    let mut w = WeightStore::new();
    if let Some(rel) = v.get("golden").and_then(|g| g.get("weights")).and_then(|s| s.as_str()) {
        w.load_safetensors(&dir.join(rel))?;
    } else if dir.join("model.safetensors").exists() {
        w.load_safetensors(&dir.join("model.safetensors"))?;
    } else {
        w.load_dir(dir)?;
    }
    Ok((cfg, w))
}

/// Shapes of the video side of a WAM graph.
#[derive(Clone, Debug, PartialEq)]
pub struct WamSpec {
    /// V camera views: the video expert's batch.
    pub views: usize,
    /// Latent grid of each view (fast mode: one frame).
    pub grid: VideoGrid,
    /// Text tokens L (T5 states, shared by all views).
    pub text_len: usize,
    /// Guidance tokens Nz (shared by all views), or `None`: guidance dropped (CFG's unguided pass).
    pub guidance_tokens: Option<usize>,
    /// Per-token video timesteps `[V, N]` (else one per view).
    pub per_token_timestep: bool,
}

/// Every tensor (name, shape) the world-action model's checkpoint holds (the `wam` component:
/// the SG-WAM heads, the video expert with its guidance branch, the action expert), learned from
/// the model code: the heads and every graph of both modes built once at the smallest sizes with
/// a recording builder.
pub fn checkpoint_params(cfg: &WamConfig, heads: &crate::model::heads::config::HeadsConfig) -> Result<Vec<(String, Vec<usize>)>> {
    let guidance_tokens = Some(1);
    let fast = WamSpec { views: 1, grid: VideoGrid::new(1, 1, 1), text_len: 1, guidance_tokens, per_token_timestep: false };
    let joint = WamSpec { grid: VideoGrid::new(2, 1, 1), per_token_timestep: true, ..fast.clone() };
    let empty = WeightStore::new();
    let mut b = crate::graph::GraphBuilder::recording(&empty);
    joint::build_joint_into(&mut b, cfg, &joint, false)?;
    joint::build_video_kv_into(&mut b, cfg, &fast)?;
    joint::build_action_step_into(&mut b, cfg, &fast, 1)?;
    let mut out = crate::model::heads::heads_weight_specs(heads)?;
    for (name, shape) in b.recorded() {
        if !out.iter().any(|(n, _)| n == name) {
            out.push((name.clone(), shape.clone()));
        }
    }
    Ok(out)
}

impl WamSpec {
    pub fn tokens(&self) -> usize {
        self.grid.tokens()
    }
    /// V·N, the video keys an action query sees.
    pub fn video_keys(&self) -> usize {
        self.views * self.grid.tokens()
    }
    pub(crate) fn coords(&self, cfg: &WamConfig) -> VideoCoords {
        VideoCoords::Scaled(cfg.rope_interpolation_scale)
    }
    pub(crate) fn check(&self, cfg: &WamConfig) -> Result<()> {
        if self.views == 0 || self.grid.tokens() == 0 || self.text_len == 0 {
            bail!(Shape, "wam graph: views {}, grid {:?}, text length {} must be positive", self.views, self.grid, self.text_len);
        }
        if let Some(nz) = self.guidance_tokens {
            if !cfg.guidance_branch {
                bail!(Weights, "wam graph: guidance given but the config has guidance_branch = false");
            }
            if nz == 0 {
                bail!(Shape, "wam graph: guidance with 0 tokens (use None to drop guidance)");
            }
        }
        Ok(())
    }
}

/// Graph tensor names.
pub mod names {
    /// [V, N, C_in] packed latents per view.
    pub const VIDEO_LATENTS: &str = "video_latents";
    /// [V, T, 256] sinusoid of the video timesteps (T = N per-token, else 1).
    pub const VIDEO_TIMESTEP_PROJ: &str = "video_timestep_proj";
    /// [1, L, caption_channels] T5 states.
    pub const TEXT_EMBEDS: &str = "text_embeds";
    /// [1, L] 1 keep / 0 pad (f32).
    pub const TEXT_MASK: &str = "text_mask";
    /// [1, Nz, D] guidance tokens Z (guided graphs only).
    pub const GUIDANCE: &str = "guidance";
    /// [B, S] robot state (normalized).
    pub const STATE: &str = "state";
    /// [B, H, A] noisy actions a_τ.
    pub const ACTIONS: &str = "actions";
    /// [B, 1, 256] sinusoid of the action timestep 1000·τ.
    pub const ACTION_TIMESTEP_PROJ: &str = "action_timestep_proj";
    /// [V, N, C_out] video velocity (joint graph).
    pub const VIDEO_SAMPLE: &str = "video_sample";
    /// [B, H, A] action velocity.
    pub const ACTION_VELOCITY: &str = "action_velocity";
    /// The denoising loops (`denoise`): the σ tables [N + 1] of the streams, the CFG scale [1],
    /// the conditioning latents [V, N_0, C] and the future latents' noise [V, N_f, C] in; the
    /// denoised future latents [V, N_f, C] and actions [1, H, A] out.
    pub const ACTION_SIGMAS: &str = "action_sigmas";
    pub const VIDEO_SIGMAS: &str = "video_sigmas";
    pub const CFG_SCALE: &str = "cfg_scale";
    pub const VIDEO_COND: &str = "video_cond";
    pub const VIDEO_NOISE: &str = "video_noise";
    pub const VIDEO_FUTURE: &str = "video_future";
    pub const ACTION_SAMPLE: &str = "action_sample";
    /// Layer i's video keys (post qk-norm, post rope) [B, V·N, D].
    pub fn video_k(i: usize) -> String {
        format!("video_k.{i}")
    }
    /// Layer i's text cross-attention keys (after `norm_k`) / values [1, L, D] (joint mode's context graph).
    pub fn text_k(i: usize) -> String {
        format!("text_k.{i}")
    }
    pub fn text_v(i: usize) -> String {
        format!("text_v.{i}")
    }
    /// Layer i's guidance cross-attention keys / values [1, Nz, D].
    pub fn guid_k(i: usize) -> String {
        format!("guid_k.{i}")
    }
    pub fn guid_v(i: usize) -> String {
        format!("guid_v.{i}")
    }
    /// Layer i's video values [B, V·N, D].
    pub fn video_v(i: usize) -> String {
        format!("video_v.{i}")
    }
}

/// User-level video-side inputs.
#[derive(Clone, Debug)]
pub struct VideoInputs {
    /// [V, N, C_in].
    pub latents: Tensor,
    /// σ·1000 per view (V values) or per token (V·N values, per `WamSpec::per_token_timestep`).
    pub timestep: Vec<f32>,
    /// [1, L, caption_channels].
    pub text_embeds: Tensor,
    /// L values, 1 keep / 0 pad.
    pub text_mask: Vec<f32>,
    /// [1, Nz, D], required iff the spec has guidance.
    pub guidance: Option<Tensor>,
}

/// The video-side input map of a WAM graph.
pub fn video_inputs(spec: &WamSpec, v: &VideoInputs) -> Result<Tensors> {
    let n = spec.tokens();
    let want_t = if spec.per_token_timestep { spec.views * n } else { spec.views };
    if v.timestep.len() != want_t {
        bail!(
            Input,
            "video timestep: {} values, expected {want_t} (views {}, per-token {})",
            v.timestep.len(),
            spec.views,
            spec.per_token_timestep
        );
    }
    if v.text_mask.len() != spec.text_len {
        bail!(Input, "text_mask: {} values, expected {}", v.text_mask.len(), spec.text_len);
    }
    let mut m = Tensors::new();
    m.insert(names::VIDEO_LATENTS.into(), v.latents.clone());
    let t = if spec.per_token_timestep { n } else { 1 };
    m.insert(names::VIDEO_TIMESTEP_PROJ.into(), Tensor::new(&[spec.views, t, SINUSOID_DIM], sinusoid(&v.timestep))?);
    m.insert(names::TEXT_EMBEDS.into(), v.text_embeds.clone());
    let mask: Vec<f32> = v.text_mask.iter().map(|&x| if x != 0.0 { 1.0 } else { 0.0 }).collect();
    m.insert(names::TEXT_MASK.into(), Tensor::new(&[1, spec.text_len], mask)?);
    match (&v.guidance, spec.guidance_tokens) {
        (Some(z), Some(_)) => {
            m.insert(names::GUIDANCE.into(), z.clone());
        }
        (None, None) => {}
        (Some(_), None) => bail!(Input, "guidance given to a graph built without guidance (unguided)"),
        (None, Some(nz)) => bail!(Input, "guidance [1, {nz}, D] missing for a guided graph"),
    }
    Ok(m)
}

/// The action-side inputs: `state` [B, S], `actions` [B, H, A], one timestep 1000·τ per batch row.
pub fn action_inputs(state: &Tensor, actions: &Tensor, timestep: &[f32]) -> Result<Tensors> {
    let b = actions.shape.first().copied().unwrap_or(0);
    if timestep.len() != b || state.shape.first() != Some(&b) {
        bail!(
            Input,
            "action inputs: state {:?}, actions {:?}, {} timesteps must share the batch",
            state.shape,
            actions.shape,
            timestep.len()
        );
    }
    let mut m = Tensors::new();
    m.insert(names::STATE.into(), state.clone());
    m.insert(names::ACTIONS.into(), actions.clone());
    m.insert(names::ACTION_TIMESTEP_PROJ.into(), Tensor::new(&[b, 1, SINUSOID_DIM], sinusoid(timestep))?);
    Ok(m)
}

/// Per-layer video K/V `[B, V·N, D]` (B caches stacked), as the video-KV graph outputs them and
/// the action-step graph reads them.
#[derive(Clone, Debug, PartialEq)]
pub struct KvCache {
    pub k: Vec<Tensor>,
    pub v: Vec<Tensor>,
}

impl KvCache {
    /// Takes `video_k.{i}` / `video_v.{i}` out of a graph's outputs.
    pub fn from_outputs(out: &mut Tensors, layers: usize) -> Result<Self> {
        let mut c = KvCache { k: vec![], v: vec![] };
        for i in 0..layers {
            let k = out.remove(&names::video_k(i)).ok_or_else(|| Error::Input(format!("outputs have no {}", names::video_k(i))))?;
            let v = out.remove(&names::video_v(i)).ok_or_else(|| Error::Input(format!("outputs have no {}", names::video_v(i))))?;
            c.k.push(k);
            c.v.push(v);
        }
        Ok(c)
    }

    pub fn layers(&self) -> usize {
        self.k.len()
    }

    /// Concatenates caches along the batch axis (e.g. `[guided; unguided]` for a CFG step).
    pub fn stack(caches: &[&KvCache]) -> Result<KvCache> {
        let Some(first) = caches.first() else { bail!(Input, "KvCache::stack of no caches") };
        let cat = |ts: Vec<&Tensor>| -> Result<Tensor> {
            let s = &ts[0].shape;
            if s.len() != 3 || ts.iter().any(|t| t.shape[1..] != s[1..]) {
                bail!(Shape, "KvCache::stack: caches of different shapes {:?}", ts.iter().map(|t| &t.shape).collect::<Vec<_>>());
            }
            let mut data = Vec::new();
            for t in &ts {
                data.extend_from_slice(t.f32()?);
            }
            Tensor::new(&[ts.iter().map(|t| t.shape[0]).sum(), s[1], s[2]], data)
        };
        let mut out = KvCache { k: vec![], v: vec![] };
        for i in 0..first.layers() {
            if caches.iter().any(|c| c.layers() != first.layers()) {
                bail!(Shape, "KvCache::stack: caches with different layer counts");
            }
            out.k.push(cat(caches.iter().map(|c| &c.k[i]).collect())?);
            out.v.push(cat(caches.iter().map(|c| &c.v[i]).collect())?);
        }
        Ok(out)
    }

    /// Adds `video_k.{i}` / `video_v.{i}` to an input map.
    pub fn insert_into(&self, m: &mut Tensors) {
        for (i, (k, v)) in self.k.iter().zip(&self.v).enumerate() {
            m.insert(names::video_k(i), k.clone());
            m.insert(names::video_v(i), v.clone());
        }
    }
}
