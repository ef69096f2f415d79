//! The library's front door: `Policy::load(bundle, backend)` then
//! `policy.infer(&Observation)` → `ActionChunk` (SPEC §1, fast mode, §8).
//!
//! One control step: per view, the planner (Qwen3.5 over image + instruction +
//! query tokens, then resamplers and gated fusion) makes the guidance tokens Z;
//! T5 encodes the instruction (cached per instruction); the VAE encodes each
//! view's frame; the video expert runs once at t = 0 and caches its per-layer
//! K/V; N flow-matching steps denoise the action chunk with CFG on Z; actions are
//! un-normalized with the bundle's statistics. Graphs are compiled on the first
//! call for a given image size and reused after.

use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

use crate::backend::{Backend, Executable, Tensors};
use crate::bail;
use crate::bundle::{Bundle, Component, LoadOptions};
use crate::error::{Error, Result};
use crate::graph::GraphBuilder;
use crate::model::config::parse;
use crate::model::ltx::rope::VideoGrid;
use crate::model::ltx_vae::{LtxVae, LtxVaeConfig};
use crate::model::qwen3_5::preprocess::{preprocess_images, PreprocessConfig, RgbImage};
use crate::model::qwen3_5::prompt::build_prompt_text;
use crate::model::qwen3_5::tokenizer::QwenTokenizer;
use crate::model::qwen3_5::{self, decoder, embed_tokens, splice_images, token_types, vision_tower, Positions, Qwen35Config};
use crate::model::sgwam::config::HeadsConfig;
use crate::model::sgwam::heads;
use crate::model::sgwam::queries::{planner_states, query_block};
use crate::model::t5::{T5Config, T5Encoder, T5Tokenizer};
use crate::model::wam::sampler_ref::FastSampler;
use crate::model::wam::{VideoInputs, WamConfig, WamSpec};
use crate::tensor::{DType, Rng, Tensor};
use crate::weights::WeightStore;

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
    /// Milliseconds per stage, in order.
    pub timings: Vec<(&'static str, f64)>,
    /// The guidance tokens Z [V·K·P, D] (the semantic foresight in video-expert space).
    pub guidance: Tensor,
    /// Model passes of the action expert (steps × 1; CFG runs both branches in one batched pass).
    pub action_passes: usize,
}

/// Sampling overrides for one call (defaults from the bundle).
#[derive(Clone, Debug, Default)]
pub struct InferOptions {
    pub num_steps: Option<usize>,
    pub guidance_scale: Option<f32>,
    pub seed: Option<u64>,
    /// The initial action noise (H × A, normalized space) instead of drawing it from the seed:
    /// for goldens and for callers that bring their own noise.
    pub noise: Option<Vec<f32>>,
}

/// Graphs compiled for one planner image size.
struct Compiled {
    planner: Box<dyn Executable>,
    planner_graph: crate::graph::Graph,
    sampler: FastSampler,
    vae_dims: [usize; 3],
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
    t5: T5Encoder,
    vae: LtxVae,
    compiled: HashMap<(Vec<[usize; 2]>, String, u32), Compiled>,
}

/// Frames go to the VAE at the nearest multiple of 32 per side, at most 256.
fn vae_side(n: usize) -> usize {
    (((n as f64 / 32.0).round() as usize).max(1) * 32).min(256)
}

fn resize(img: &RgbImage, h: usize, w: usize) -> Result<RgbImage> {
    if img.h == h && img.w == w {
        return Ok(img.clone());
    }
    let buf = image::RgbImage::from_raw(img.w as u32, img.h as u32, img.data.clone())
        .ok_or_else(|| Error::Input(format!("image of {}×{} has {} bytes", img.h, img.w, img.data.len())))?;
    let r = image::imageops::resize(&buf, w as u32, h as u32, image::imageops::FilterType::Triangle);
    RgbImage::new(h, w, r.into_raw())
}

impl Policy {
    /// Loads and validates a bundle (tensor names and shapes against each component's
    /// parameter list, NaN/Inf, statistics) and prepares the components.
    pub fn load(dir: &Path, backend: Box<dyn Backend>) -> Result<Policy> {
        let expected = |c: Component, v: &serde_json::Value| crate::bundle::presets::component_params(c, v);
        let bundle = Bundle::load(dir, &LoadOptions { check_finite: true, expected: Some(&expected) })?;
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
        let t5 = T5Encoder::from_parts(t5_cfg, bundle.store(Component::TextEncoder).clone(), t5_tok)?;
        let vae_cfg: LtxVaeConfig = parse(bundle.config(Component::Vae), "bundle vae config")?;
        let vae = LtxVae::from_store(vae_cfg, bundle.store(Component::Vae).clone())?;
        if bundle.dims.action_dim != wam.action_expert.action_dim || bundle.dims.state_dim != wam.action_expert.state_dim {
            bail!(Weights, "bundle: dims {:?} disagree with the wam config", bundle.dims);
        }
        Ok(Policy { backend, bundle, qwen, planner_weights, preprocess, tokenizer, heads, wam, t5, vae, compiled: HashMap::new() })
    }

    /// The planner graphs compiled so far (one per image size), for `sgwam graph`.
    pub fn planner_graphs(&self) -> Vec<&crate::graph::Graph> {
        self.compiled.values().map(|c| &c.planner_graph).collect()
    }

    pub fn backend_name(&self) -> String {
        self.backend.name()
    }

    fn check(&self, obs: &Observation) -> Result<()> {
        let cams = self.bundle.cameras();
        if obs.images.len() != cams.len() {
            bail!(Input, "observation has {} images, the bundle expects {} views: {}", obs.images.len(), cams.len(), cams.join(", "));
        }
        for (name, _) in &obs.images {
            if !cams.contains(name) {
                bail!(Input, "unknown camera view {name:?}; the bundle's views: {}", cams.join(", "));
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
        Ok(())
    }

    /// One control step.
    pub fn infer(&mut self, obs: &Observation, opts: &InferOptions) -> Result<ActionChunk> {
        self.check(obs)?;
        let mut timings = vec![];
        let t0 = Instant::now();
        // Views in the bundle's camera order.
        let cams = self.bundle.cameras().to_vec();
        let images: Vec<&RgbImage> = cams.iter().map(|c| &obs.images.iter().find(|(n, _)| n == c).unwrap().1).collect();
        let v = images.len();
        let px = preprocess_images(&images.iter().map(|i| (*i).clone()).collect::<Vec<_>>(), &self.preprocess)?;
        let grid0 = px.grids[0];
        let prompt = build_prompt_text(&self.tokenizer, &[grid0], self.preprocess.merge_size, &obs.instruction)?
            .with_queries(self.heads.query_layout())?;
        let guidance_scale = opts.guidance_scale.unwrap_or(self.bundle.sampler.guidance_scale);
        let key = (vec![[grid0.h, grid0.w]], obs.instruction.clone(), guidance_scale.to_bits());
        if !self.compiled.contains_key(&key) {
            let c = self.compile(v, &prompt, [grid0.t, grid0.h, grid0.w], images[0], guidance_scale)?;
            self.compiled.insert(key.clone(), c);
        }
        timings.push(("prepare", t0.elapsed().as_secs_f64() * 1e3));

        // Planner → Z.
        let t = Instant::now();
        let ids = prompt.input_ids_i32();
        let mut ins = Tensors::new();
        ins.insert("input_ids".into(), Tensor::new_i32(&[v, ids.len()], ids.repeat(v))?);
        ins.insert("pixel_values".into(), Tensor::new(&[px.rows, px.cols], px.data)?);
        let c = self.compiled.get_mut(&key).unwrap();
        let z = c.planner.run(&ins)?.remove("guidance").ok_or_else(|| Error::Unsupported("planner graph lost its output".into()))?;
        timings.push(("planner", t.elapsed().as_secs_f64() * 1e3));

        // Text.
        let t = Instant::now();
        let (text, mask) = self.t5.encode(self.backend.as_ref(), &obs.instruction)?;
        timings.push(("text", t.elapsed().as_secs_f64() * 1e3));

        // VAE: each view's frame → normalized latents, packed [V, N, C].
        let t = Instant::now();
        let [_, vh, vw] = c.vae_dims;
        let mut packed = vec![];
        let mut n_tok = 0;
        let mut c_lat = 0;
        for im in &images {
            let r = resize(im, vh, vw)?;
            let mut frame = vec![0f32; 3 * vh * vw];
            for (i, px) in r.data.chunks_exact(3).enumerate() {
                for ch in 0..3 {
                    frame[ch * vh * vw + i] = px[ch] as f32 / 127.5 - 1.0;
                }
            }
            let z = self.vae.normalize(&self.vae.encode(self.backend.as_ref(), &Tensor::new(&[1, 3, 1, vh, vw], frame)?)?)?;
            let p = crate::model::ltx::pack_latents(&z)?;
            n_tok = p.shape[1];
            c_lat = p.shape[2];
            packed.extend_from_slice(p.f32()?);
        }
        let latents = Tensor::new(&[v, n_tok, c_lat], packed)?;
        timings.push(("vae", t.elapsed().as_secs_f64() * 1e3));

        // Video pass at t = 0 → cached K/V; then the action steps.
        let t = Instant::now();
        let d = *z.shape.last().unwrap();
        let zt = z.clone().reshape(&[1, z.numel() / d, d])?;
        let video = VideoInputs { latents, timestep: vec![0.0; v], text_embeds: text, text_mask: mask.f32()?.to_vec(), guidance: Some(zt) };
        let cache = c.sampler.caches(&video)?;
        timings.push(("video", t.elapsed().as_secs_f64() * 1e3));
        let t = Instant::now();
        let a = &self.wam.action_expert;
        let state = Tensor::new(&[1, a.state_dim], self.bundle.normalize_state(&obs.state)?)?;
        let ha = a.action_horizon * a.action_dim;
        let noise = match &opts.noise {
            Some(n) if n.len() != ha => bail!(Input, "noise has {} values, the action chunk has H × A = {ha}", n.len()),
            Some(n) if n.iter().any(|x| !x.is_finite()) => bail!(NonFinite, "the given noise has a non-finite value"),
            Some(n) => n.clone(),
            None => Rng::new(opts.seed.unwrap_or(self.bundle.sampler.seed)).normal_vec(ha, 1.0),
        };
        let noise = Tensor::new(&[1, a.action_horizon, a.action_dim], noise)?;
        let steps = opts.num_steps.unwrap_or(self.bundle.sampler.num_steps);
        let out = c.sampler.sample(&cache, &state, &noise, steps, self.bundle.sampler.action_shift)?;
        timings.push(("actions", t.elapsed().as_secs_f64() * 1e3));
        let actions = self.bundle.unnormalize_actions(out.actions.f32()?)?;
        if let Some(i) = actions.iter().position(|x| !x.is_finite()) {
            bail!(NonFinite, "the model produced a non-finite action at {i}: check the bundle's weights");
        }
        Ok(ActionChunk {
            actions,
            horizon: a.action_horizon,
            action_dim: a.action_dim,
            timings,
            guidance: z,
            action_passes: out.velocity.len(),
        })
    }

    /// Builds and compiles the graphs of one image size.
    fn compile(
        &mut self,
        v: usize,
        prompt: &crate::model::qwen3_5::prompt::Prompt,
        grid: [usize; 3],
        img: &RgbImage,
        w: f32,
    ) -> Result<Compiled> {
        let cfg = &self.qwen;
        let graph = {
            let mut b = GraphBuilder::new(&self.planner_weights);
            let l = prompt.input_ids.len();
            let idv = b.input("input_ids", &[v, l], DType::I32);
            let emb = embed_tokens(&mut b, &cfg.text, idv)?;
            let n = crate::model::qwen3_5::vision::check_grids(&cfg.vision, &vec![grid; v])?;
            let pxv = b.input("pixel_values", &[n, cfg.vision.patch_dim()], DType::F32);
            let img_e = vision_tower(&mut b, &cfg.vision, pxv, &vec![grid; v])?;
            let ids = prompt.input_ids_i32();
            let pad: Vec<bool> = ids.iter().map(|&t| t == cfg.image_token_id).collect();
            let x = splice_images(&mut b, emb, img_e, &vec![pad; v])?;
            let q = query_block(&mut b, &self.heads)?;
            let qs = b.shape(q).to_vec();
            let q = b.reshape(q, &[1, qs[0], qs[1]])?;
            let qv = if v == 1 { q } else { b.concat(&vec![q; v], 0)? };
            let x = b.concat(&[x, qv], 1)?;
            let types = token_types(&ids, cfg.image_token_id, cfg.video_token_id);
            let mut pos = Positions::from_token_types(&types, &[grid], &[], cfg.vision.spatial_merge_size)?;
            pos.extend_text(qs[0]);
            let hidden = decoder(&mut b, &cfg.text, x, &pos)?;
            let (e, qst) = planner_states(&mut b, &self.heads, hidden, prompt)?;
            let h = heads(&mut b, &self.heads, e, qst)?;
            b.output("guidance", h.z);
            b.finish()
        };
        let planner = self.backend.compile(&graph, &self.planner_weights)?;
        let vae_dims = [1, vae_side(img.h), vae_side(img.w)];
        let lat = self.vae.latent_dims(vae_dims)?;
        let zshape = graph.nodes[graph.outputs[0].1].shape.clone();
        let nz = zshape.iter().product::<usize>() / zshape.last().unwrap();
        let text_len = self.t5.cfg.max_length;
        let spec = WamSpec {
            views: v,
            grid: VideoGrid::new(lat[0], lat[1], lat[2]),
            text_len,
            guidance_tokens: Some(nz),
            per_token_timestep: false,
        };
        let sampler = FastSampler::new(self.backend.as_ref(), &self.wam, self.bundle.store(Component::Wam), &spec, w)?;
        Ok(Compiled { planner, planner_graph: graph, sampler, vae_dims })
    }
}
