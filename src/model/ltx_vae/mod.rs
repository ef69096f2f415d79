//! The LTX-Video causal VAE (diffusers `AutoencoderKLLTXVideo`, layouts 0.9.0,
//! 0.9.1 and 0.9.5+): encoder (frames → posterior mean), the latent
//! normalization the DiT sees, and the timestep-conditioned decoder.
//! See docs/golden/ltx_vae.md for the reference walkthrough.
//!
//! Activations are channels-last `[F, H, W, C]` inside the graphs, so channel
//! norms are row ops and convolutions read contiguous channels; the public
//! tensors keep PyTorch's layout (`[1, 3, F, H, W]` frames, `[1, C, F', H', W']`
//! latents) and are converted at the boundary. Graphs are split into row bands
//! when an activation would exceed the device's binding limit (`tiling.rs`).

pub mod blocks;
pub mod config;
pub mod decoder;
pub mod encoder;
pub mod tiling;

use std::path::Path;

use crate::bail;
use crate::error::{Error, Result};
use crate::graph::{Binary, Graph, GraphBuilder, Var};
use crate::tensor::{DType, Rng, Tensor};
use crate::weights::WeightStore;
pub use blocks::Act;
pub use config::{DecoderLayout, EncoderLayout, LtxVaeConfig};
pub use tiling::BandPlan;

/// A loaded VAE: config, weights and the host-side scalars.
pub struct LtxVae {
    pub config: LtxVaeConfig,
    pub weights: WeightStore,
    pub encoder_layout: EncoderLayout,
    pub decoder_layout: DecoderLayout,
    /// Buffers `latents_mean`, `latents_std` [C].
    pub latents_mean: Vec<f32>,
    pub latents_std: Vec<f32>,
    /// `decoder.timestep_scale_multiplier` (timestep-conditioned decoders).
    pub timestep_scale_multiplier: Option<f32>,
}

/// Options of a compiled encoder.
#[derive(Clone, Debug, Default)]
pub struct EncodeOptions {
    /// Caps the per-buffer bytes below the device's binding limit (forces tiling).
    pub max_binding: Option<u64>,
}

/// Options of a compiled decoder.
#[derive(Clone, Debug)]
pub struct DecodeOptions {
    /// `decode_timestep` (before `timestep_scale_multiplier`); diffusers' pipeline default 0.
    pub timestep: f32,
    /// The pipeline's `z ← (1 − s)·z + s·ε` before decoding (`decode_noise_scale`), applied
    /// by `VaeDecoder::decode` only; default 0 (SPEC §5).
    pub noise_scale: f32,
    /// Add the 0.9.1 decoder's per-call spatial noise in the resnets that have
    /// `per_channel_scale*` (diffusers draws it from the global RNG); off by default.
    pub inject_noise: bool,
    /// Seed of the engine's own draws (injected noise, `noise_scale` mixing).
    pub seed: u64,
    /// Caps the per-buffer bytes below the device's binding limit (forces tiling).
    pub max_binding: Option<u64>,
}

impl Default for DecodeOptions {
    fn default() -> Self {
        DecodeOptions { timestep: 0.0, noise_scale: 0.0, inject_noise: false, seed: 0, max_binding: None }
    }
}

/// A built VAE graph and how it is banded.
pub struct VaeGraph {
    pub graph: Graph,
    pub plan: BandPlan,
    /// Graph input names of the row bands, top to bottom.
    pub inputs: Vec<String>,
    /// Rows of each input band (pixel rows for the encoder, latent rows for the decoder).
    pub input_rows: Vec<usize>,
    /// Graph output names of the row bands, top to bottom.
    pub outputs: Vec<String>,
}

fn band_names(base: &str, n: usize) -> Vec<String> {
    if n == 1 {
        vec![base.to_string()]
    } else {
        (0..n).map(|i| format!("{base}.{i}")).collect()
    }
}

impl LtxVae {
    /// Loads a diffusers VAE folder: `config.json` + `diffusion_pytorch_model.safetensors`
    /// (or its sharded index, or every `*.safetensors` of the folder).
    pub fn load(dir: &Path) -> Result<Self> {
        let config = LtxVaeConfig::load(&dir.join("config.json"))?;
        let mut weights = WeightStore::new();
        let single = dir.join("diffusion_pytorch_model.safetensors");
        if single.exists() {
            weights.load_safetensors(&single)?;
        } else {
            weights.load_dir(dir)?;
        }
        Self::from_store(config, weights).map_err(|e| match e {
            Error::Weights(m) => Error::Weights(format!("{}: {m}", dir.display())),
            other => other,
        })
    }

    /// Checks the store against the config (every tensor the graphs read, by name and shape).
    pub fn from_store(config: LtxVaeConfig, weights: WeightStore) -> Result<Self> {
        let encoder_layout = config.encoder_layout()?;
        let decoder_layout = config.decoder_layout()?;
        let c = config.latent_channels;
        let vec_of = |name: &str| -> Result<Vec<f32>> { weights.get_shaped(name, &[c])?.to_f32() };
        let latents_mean = vec_of("latents_mean")?;
        let latents_std = vec_of("latents_std")?;
        if let Some(i) = latents_std.iter().position(|&s| !(s.is_finite() && s != 0.0)) {
            bail!(Weights, "latents_std[{i}] = {} (must be finite and non-zero)", latents_std[i]);
        }
        let timestep_scale_multiplier = if config.timestep_conditioning {
            let w = weights.get("decoder.timestep_scale_multiplier")?;
            if w.numel() != 1 {
                bail!(Weights, "decoder.timestep_scale_multiplier has shape {:?}, expected a scalar", w.shape);
            }
            Some(w.to_f32()?[0])
        } else {
            None
        };
        let vae = LtxVae { config, weights, encoder_layout, decoder_layout, latents_mean, latents_std, timestep_scale_multiplier };
        // Build both graphs once at the smallest size: every weight name and shape is checked here.
        let r = vae.encoder_layout.spatial_ratio;
        vae.encoder_graph([1, r, r], u64::MAX)?;
        vae.decoder_graph([1, 1, 1], true, u64::MAX)?;
        Ok(vae)
    }

    /// Every parameter (name, shape) the encoder and decoder graphs of `config` read, in
    /// request order (learned from the model code with a recording builder), without the
    /// buffers `latents_mean`, `latents_std` and `decoder.timestep_scale_multiplier`.
    pub fn param_shapes(config: &LtxVaeConfig) -> Result<Vec<(String, Vec<usize>)>> {
        let enc = config.encoder_layout()?;
        let dec = config.decoder_layout()?;
        let empty = WeightStore::new();
        let mut b = GraphBuilder::recording(&empty);
        let r = enc.spatial_ratio;
        let frames = b.input("frames", &[config.in_channels, 1, r, r], DType::F32);
        encoder::build(&mut b, config, &enc, &Act::one(frames))?;
        let z = b.input("latents", &[1, 1, 1, config.latent_channels], DType::F32);
        let t = if config.timestep_conditioning { Some(b.input("timestep_proj", &[1, 256], DType::F32)) } else { None };
        decoder::build(&mut b, config, &dec, &Act::one(z), t, true)?;
        Ok(b.recorded().to_vec())
    }

    /// Every tensor (name, shape) a checkpoint of `config` holds: `param_shapes` plus the
    /// buffers `latents_mean`, `latents_std` and (timestep-conditioned decoders)
    /// `decoder.timestep_scale_multiplier`.
    pub fn checkpoint_params(config: &LtxVaeConfig) -> Result<Vec<(String, Vec<usize>)>> {
        let mut p = Self::param_shapes(config)?;
        if config.timestep_conditioning {
            p.push(("decoder.timestep_scale_multiplier".into(), vec![]));
        }
        let c = config.latent_channels;
        p.push(("latents_mean".into(), vec![c]));
        p.push(("latents_std".into(), vec![c]));
        Ok(p)
    }

    fn with_buffers(config: LtxVaeConfig, mut ws: WeightStore, rng: &mut Rng, dtype: DType) -> Result<Self> {
        let c = config.latent_channels;
        let mean = rng.normal_vec(c, 0.5);
        let std: Vec<f32> = (0..c).map(|_| 0.5 + 1.5 * rng.uniform()).collect();
        ws.insert_as("latents_mean", dtype, &[c], &mean);
        ws.insert_as("latents_std", dtype, &[c], &std);
        if config.timestep_conditioning {
            ws.insert_as("decoder.timestep_scale_multiplier", dtype, &[], &[500.0 + 1000.0 * rng.uniform()]);
        }
        Self::from_store(config, ws)
    }

    /// A VAE with random weights (initialized as the golden generator does), for benches and
    /// tests of configs that have no checkpoint. Weights are stored in `dtype`.
    pub fn random(config: LtxVaeConfig, seed: u64, dtype: DType) -> Result<Self> {
        let mut rng = Rng::new(seed);
        let mut ws = WeightStore::new();
        for (name, shape) in Self::param_shapes(&config)? {
            let n: usize = shape.iter().product();
            let data: Vec<f32> = if name.ends_with("scale_shift_table") {
                rng.normal_vec(n, 0.3)
            } else if name.contains("per_channel_scale") {
                rng.normal_vec(n, 0.5)
            } else if name.contains(".norm3.") && name.ends_with(".weight") {
                (0..n).map(|_| 0.5 + rng.uniform()).collect()
            } else if name.ends_with(".bias") {
                rng.normal_vec(n, 0.1)
            } else {
                let fan_in = n / shape[0].max(1);
                rng.normal_vec(n, (fan_in as f32).powf(-0.5))
            };
            ws.insert_as(&name, dtype, &shape, &data);
        }
        Self::with_buffers(config, ws, &mut rng, dtype)
    }

    /// A VAE whose weights are shapes only (`dtype` recorded): its graphs can be built and
    /// memory-planned (e.g. for full-size checkpoints not on this machine), not run.
    pub fn shapes_only(config: LtxVaeConfig, dtype: DType) -> Result<Self> {
        let mut ws = WeightStore::new();
        for (name, shape) in Self::param_shapes(&config)? {
            ws.insert_meta(&name, dtype, &shape);
        }
        Self::with_buffers(config, ws, &mut Rng::new(0), dtype)
    }

    pub fn latent_channels(&self) -> usize {
        self.config.latent_channels
    }

    /// Latent (F', H', W') of frames (F, H, W); F = 1 + k·temporal_ratio, H and W
    /// multiples of the spatial ratio.
    pub fn latent_dims(&self, frames: [usize; 3]) -> Result<[usize; 3]> {
        let (sr, tr) = (self.encoder_layout.spatial_ratio, self.encoder_layout.temporal_ratio);
        let [f, h, w] = frames;
        if f == 0 || (f - 1) % tr != 0 || h == 0 || w == 0 || h % sr != 0 || w % sr != 0 {
            bail!(Input, "VAE encoder input of {f} frames of {h}×{w}: needs 1 + k·{tr} frames and sides that are multiples of {sr}");
        }
        Ok([1 + (f - 1) / tr, h / sr, w / sr])
    }

    /// Frames (F, H, W) the decoder makes from latents (F', H', W').
    pub fn frame_dims(&self, latent: [usize; 3]) -> Result<[usize; 3]> {
        let (sr, tr) = (self.decoder_layout.spatial_ratio, self.decoder_layout.temporal_ratio);
        let [f, h, w] = latent;
        if f == 0 || h == 0 || w == 0 {
            bail!(Input, "VAE decoder input of {f}×{h}×{w} latents");
        }
        Ok([1 + (f - 1) * tr, h * sr, w * sr])
    }

    /// The encoder graph for frames (F, H, W): inputs `frames` (or `frames.{i}` per row band)
    /// `[3, F, h_i, W]`, output `latent` `[F', H', W', C]` (raw posterior mean, channels-last).
    pub fn encoder_graph(&self, frames: [usize; 3], limit: u64) -> Result<VaeGraph> {
        let [f, _, w] = frames;
        let [_, hl, _] = self.latent_dims(frames)?;
        let sr = self.encoder_layout.spatial_ratio;
        let cin = self.config.in_channels;
        let (plan, graph) = tiling::plan(hl, limit, |rows| {
            let mut b = GraphBuilder::new(&self.weights);
            let names = band_names("frames", rows.len());
            let parts = names.iter().zip(rows).map(|(n, r)| b.input(n, &[cin, f, r * sr, w], DType::F32)).collect();
            let z = encoder::build(&mut b, &self.config, &self.encoder_layout, &Act { parts })?;
            let z = z.joined(&mut b)?;
            b.output("latent", z);
            Ok(b.finish())
        })?;
        let n = plan.bands();
        Ok(VaeGraph { graph, inputs: band_names("frames", n), input_rows: plan.rows_at(sr), outputs: vec!["latent".into()], plan })
    }

    /// The decoder graph for latents (F', H', W'): inputs `latents` (or `latents.{i}`)
    /// `[F', h_i, W', C]` channels-last and de-normalized, `timestep_proj` [1, 256] if
    /// conditioned, `injected_noise.*` [H, W] if `noise`; outputs `video` (or `video.{i}`)
    /// `[3, F, h_i·ratio, W]`.
    pub fn decoder_graph(&self, latent: [usize; 3], noise: bool, limit: u64) -> Result<VaeGraph> {
        let [f, h, w] = latent;
        self.frame_dims(latent)?;
        let c = self.config.latent_channels;
        let (plan, graph) = tiling::plan(h, limit, |rows| {
            let mut b = GraphBuilder::new(&self.weights);
            let names = band_names("latents", rows.len());
            let parts = names.iter().zip(rows).map(|(n, &r)| b.input(n, &[f, r, w, c], DType::F32)).collect();
            let t = if self.config.timestep_conditioning { Some(b.input("timestep_proj", &[1, 256], DType::F32)) } else { None };
            let video = decoder::build(&mut b, &self.config, &self.decoder_layout, &Act { parts }, t, noise)?;
            for (name, v) in band_names("video", video.len()).iter().zip(video) {
                b.output(name, v);
            }
            Ok(b.finish())
        })?;
        let n = plan.bands();
        Ok(VaeGraph {
            graph,
            inputs: band_names("latents", n),
            input_rows: plan.latent_rows.clone(),
            outputs: band_names("video", n),
            plan,
        })
    }

    /// The untiled encoder inside a caller's graph: frames `[3, F, H, W]` → raw posterior
    /// mean `[F', H', W', C]` channels-last (= DiT tokens in (f, h, w) order).
    pub fn encode_graph(&self, b: &mut GraphBuilder, frames: Var) -> Result<Var> {
        let z = encoder::build(b, &self.config, &self.encoder_layout, &Act::one(frames))?;
        z.joined(b)
    }

    /// `(z − latents_mean)·scaling_factor / latents_std` on channels-last `[.., C]` latents.
    pub fn normalize_graph(&self, b: &mut GraphBuilder, z: Var) -> Result<Var> {
        let c = self.config.latent_channels;
        let m = b.weight("latents_mean", &[c])?;
        let s = b.weight("latents_std", &[c])?;
        let d = b.binary(z, m, Binary::Sub)?;
        let d = b.binary(d, s, Binary::Div)?;
        Ok(if self.config.scaling_factor != 1.0 { b.affine(d, self.config.scaling_factor, 0.0) } else { d })
    }

    /// The latent normalization (`latents_mean`, `latents_std`, `scaling_factor`).
    pub fn norm_params(&self) -> NormParams {
        NormParams { mean: self.latents_mean.clone(), std: self.latents_std.clone(), scaling: self.config.scaling_factor }
    }

    /// `(z − latents_mean)·scaling_factor / latents_std` of `[1, C, F', H', W']` latents.
    pub fn normalize(&self, z: &Tensor) -> Result<Tensor> {
        self.norm_params().apply(z, false)
    }

    /// The inverse: `z·latents_std / scaling_factor + latents_mean`.
    pub fn denormalize(&self, z: &Tensor) -> Result<Tensor> {
        self.norm_params().apply(z, true)
    }
}

/// `(z − mean)·scaling / std` per channel, and its inverse, on host latents.
#[derive(Clone, Debug)]
pub struct NormParams {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    pub scaling: f32,
}

impl NormParams {
    pub fn apply(&self, z: &Tensor, inverse: bool) -> Result<Tensor> {
        let c = self.mean.len();
        video_dims(z, c, "latents")?;
        let per = z.numel() / c;
        let mut out = z.f32()?.to_vec();
        for (i, v) in out.iter_mut().enumerate() {
            let ch = i / per;
            *v =
                if inverse { *v * self.std[ch] / self.scaling + self.mean[ch] } else { (*v - self.mean[ch]) * self.scaling / self.std[ch] };
        }
        Tensor::new(&z.shape, out)
    }
}

/// (F, H, W) of a `[1, C, F, H, W]` or `[C, F, H, W]` tensor with `c` channels.
pub fn video_dims(t: &Tensor, c: usize, what: &str) -> Result<[usize; 3]> {
    let s = &t.shape;
    let s4: &[usize] = match s.len() {
        5 if s[0] == 1 => &s[1..],
        4 => s,
        _ => bail!(Shape, "{what}: shape {s:?}, expected [1, {c}, F, H, W] or [{c}, F, H, W]"),
    };
    if s4[0] != c {
        bail!(Shape, "{what}: shape {s:?} has {} channels, expected {c}", s4[0]);
    }
    Ok([s4[1], s4[2], s4[3]])
}

/// Channels-first `[1, C, F, H, W]` / `[C, F, H, W]` → channels-last `[F, H, W, C]`.
pub fn to_channels_last(t: &Tensor) -> Result<Tensor> {
    let c = if t.shape.len() == 5 { t.shape[1] } else { *t.shape.first().unwrap_or(&0) };
    let [f, h, w] = video_dims(t, c, "tensor")?;
    let x = t.f32()?;
    let p = f * h * w;
    let mut out = vec![0f32; x.len()];
    for ch in 0..c {
        for i in 0..p {
            out[i * c + ch] = x[ch * p + i];
        }
    }
    Tensor::new(&[f, h, w, c], out)
}

/// Channels-last `[F, H, W, C]` → channels-first `[1, C, F, H, W]`.
pub fn to_channels_first(t: &Tensor) -> Result<Tensor> {
    if t.shape.len() != 4 {
        bail!(Shape, "expected a channels-last [F, H, W, C] tensor, got {:?}", t.shape);
    }
    let (f, h, w, c) = (t.shape[0], t.shape[1], t.shape[2], t.shape[3]);
    let x = t.f32()?;
    let p = f * h * w;
    let mut out = vec![0f32; x.len()];
    for i in 0..p {
        for ch in 0..c {
            out[ch * p + i] = x[i * c + ch];
        }
    }
    Tensor::new(&[1, c, f, h, w], out)
}

/// Rows [r0, r0 + n) of a channels-first `[C, F, H, W]` block (as one flat slice of data).
pub fn rows_of(x: &[f32], c_f: usize, h: usize, w: usize, r0: usize, n: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(c_f * n * w);
    for cf in 0..c_f {
        out.extend_from_slice(&x[(cf * h + r0) * w..(cf * h + r0 + n) * w]);
    }
    out
}
