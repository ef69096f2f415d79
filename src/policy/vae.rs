//! The VAE at run time: the encoder and decoder graphs `model::ltx_vae` builds, compiled on a
//! backend for one frame (or latent) size and tiled to its binding limit, with the host-side
//! layout conversions, band splitting and latent (de)normalization around each run.

use crate::backend::{Backend, Executable};
use crate::bail;
use crate::error::{Error, Result};
use crate::model::ltx_vae::decoder::timestep_proj;
use crate::model::ltx_vae::{
    rows_of, tiling, to_channels_first, to_channels_last, video_dims, BandPlan, DecodeOptions, EncodeOptions, LtxVae, NormParams,
};
use crate::tensor::{Rng, Tensor, Tensors};

/// A compiled encoder for one frame size.
pub struct VaeEncoder {
    exec: Box<dyn Executable>,
    frames: [usize; 3],
    latent: [usize; 4],
    in_channels: usize,
    inputs: Vec<String>,
    input_rows: Vec<usize>,
    pub plan: BandPlan,
    norm: NormParams,
    /// Activation memory of the compiled graph at its peak (`guard::activation_peak_bytes`).
    pub activation_bytes: u64,
}

impl VaeEncoder {
    /// Compiles `vae`'s encoder for frames (F, H, W) on `backend`, tiled to its binding limit.
    pub fn new(vae: &LtxVae, backend: &dyn Backend, frames: [usize; 3], opts: &EncodeOptions) -> Result<VaeEncoder> {
        let limit = tiling::effective_limit(backend.max_binding_bytes(), opts.max_binding)?;
        let g = vae.encoder_graph(frames, limit)?;
        let exec = backend.compile(&g.graph, &vae.weights)?;
        let [fl, hl, wl] = vae.latent_dims(frames)?;
        Ok(VaeEncoder {
            activation_bytes: crate::policy::guard::activation_peak_bytes(&g.graph),
            exec,
            frames,
            latent: [fl, hl, wl, vae.config.latent_channels],
            in_channels: vae.config.in_channels,
            inputs: g.inputs,
            input_rows: g.input_rows,
            plan: g.plan,
            norm: vae.norm_params(),
        })
    }

    /// Latent `[F', H', W', C]`.
    pub fn latent_shape(&self) -> [usize; 4] {
        self.latent
    }

    /// Frames `[1, 3, F, H, W]` (or `[3, F, H, W]`) → raw posterior mean channels-last `[F', H', W', C]`.
    pub fn run_channels_last(&mut self, frames: &Tensor) -> Result<Tensor> {
        let dims = video_dims(frames, self.in_channels, "frames")?;
        if dims != self.frames {
            bail!(Input, "frames of {dims:?} (F, H, W) given to an encoder compiled for {:?}", self.frames);
        }
        let [f, h, w] = dims;
        let x = frames.f32()?;
        let mut ins = Tensors::new();
        let mut r0 = 0;
        for (name, &n) in self.inputs.iter().zip(&self.input_rows) {
            let data = if self.inputs.len() == 1 { x.to_vec() } else { rows_of(x, self.in_channels * f, h, w, r0, n) };
            ins.insert(name.clone(), Tensor::new(&[self.in_channels, f, n, w], data)?);
            r0 += n;
        }
        let mut out = self.exec.run(&ins)?;
        out.remove("latent").ok_or_else(|| Error::Device("encoder graph returned no latent".into()))
    }

    /// Frames → raw posterior mean `[1, C, F', H', W']`.
    pub fn run(&mut self, frames: &Tensor) -> Result<Tensor> {
        to_channels_first(&self.run_channels_last(frames)?)
    }

    /// Frames → normalized latents `[1, C, F', H', W']` (what the DiT conditions on).
    pub fn encode(&mut self, frames: &Tensor) -> Result<Tensor> {
        let z = self.run(frames)?;
        self.norm.apply(&z, false)
    }
}

/// A compiled decoder for one latent size.
pub struct VaeDecoder {
    exec: Box<dyn Executable>,
    latent: [usize; 4],
    frames: [usize; 3],
    out_channels: usize,
    inputs: Vec<String>,
    input_rows: Vec<usize>,
    outputs: Vec<String>,
    noise_inputs: Vec<(String, [usize; 2])>,
    multiplier: Option<f32>,
    timestep_proj: Option<Vec<f32>>,
    /// Activation memory of the compiled graph at its peak (`guard::activation_peak_bytes`).
    pub activation_bytes: u64,
    noise_scale: f32,
    rng: Rng,
    pub plan: BandPlan,
    norm: NormParams,
}

impl VaeDecoder {
    /// Compiles `vae`'s decoder for latents (F', H', W') on `backend`.
    pub fn new(vae: &LtxVae, backend: &dyn Backend, latent: [usize; 3], opts: &DecodeOptions) -> Result<VaeDecoder> {
        let limit = tiling::effective_limit(backend.max_binding_bytes(), opts.max_binding)?;
        let g = vae.decoder_graph(latent, opts.inject_noise, limit)?;
        let exec = backend.compile(&g.graph, &vae.weights)?;
        let noise_inputs = g
            .graph
            .inputs()
            .filter(|(n, _)| n.starts_with("injected_noise."))
            .map(|(n, node)| (n.to_string(), [node.shape[0], node.shape[1]]))
            .collect();
        let frames = vae.frame_dims(latent)?;
        let multiplier = vae.timestep_scale_multiplier;
        Ok(VaeDecoder {
            activation_bytes: crate::policy::guard::activation_peak_bytes(&g.graph),
            exec,
            latent: [latent[0], latent[1], latent[2], vae.config.latent_channels],
            frames,
            out_channels: vae.config.out_channels,
            inputs: g.inputs,
            input_rows: g.input_rows,
            outputs: g.outputs,
            noise_inputs,
            multiplier,
            timestep_proj: multiplier.map(|m| timestep_proj(opts.timestep * m)),
            noise_scale: opts.noise_scale,
            rng: Rng::new(opts.seed),
            plan: g.plan,
            norm: vae.norm_params(),
        })
    }

    /// Output video (F, H, W).
    pub fn frame_dims(&self) -> [usize; 3] {
        self.frames
    }

    /// The injected-noise inputs (`injected_noise.<module>.<1|2>`, [H, W]) in module order;
    /// empty unless compiled with `inject_noise`.
    pub fn noise_inputs(&self) -> &[(String, [usize; 2])] {
        &self.noise_inputs
    }

    /// Sets the decode timestep (before `timestep_scale_multiplier`) for the next runs.
    pub fn set_timestep(&mut self, t: f32) {
        self.timestep_proj = self.multiplier.map(|m| timestep_proj(t * m));
    }

    /// De-normalized latents `[1, C, F', H', W']` → video `[1, 3, F, H, W]`, drawing the
    /// injected noise (if compiled with it) from the decoder's own RNG.
    pub fn run_raw(&mut self, z: &Tensor) -> Result<Tensor> {
        let mut noise = Tensors::new();
        for (name, [h, w]) in self.noise_inputs.clone() {
            noise.insert(name, Tensor::new(&[h, w], self.rng.normal_vec(h * w, 1.0))?);
        }
        self.run_raw_with_noise(z, &noise)
    }

    /// As `run_raw` with given injected-noise tensors (e.g. a golden's recorded draws).
    pub fn run_raw_with_noise(&mut self, z: &Tensor, noise: &Tensors) -> Result<Tensor> {
        let dims = video_dims(z, self.latent[3], "latents")?;
        if dims != [self.latent[0], self.latent[1], self.latent[2]] {
            bail!(Input, "latents of {dims:?} (F', H', W') given to a decoder compiled for {:?}", &self.latent[..3]);
        }
        let zl = to_channels_last(z)?;
        let x = zl.f32()?;
        let [f, _, w, c] = self.latent;
        let mut ins = Tensors::new();
        let mut r0 = 0;
        for (name, &n) in self.inputs.iter().zip(&self.input_rows) {
            let data = if self.inputs.len() == 1 { x.to_vec() } else { rows_of(x, f, self.latent[1], w * c, r0, n) };
            ins.insert(name.clone(), Tensor::new(&[f, n, w, c], data)?);
            r0 += n;
        }
        if let Some(t) = &self.timestep_proj {
            ins.insert("timestep_proj".into(), Tensor::new(&[1, 256], t.clone())?);
        }
        for (name, _) in &self.noise_inputs {
            let t = noise.get(name).ok_or_else(|| Error::Input(format!("injected noise {name} not given")))?;
            ins.insert(name.clone(), t.clone());
        }
        let mut out = self.exec.run(&ins)?;
        // Stack the bands' [3, F, h_i, W] along H.
        let [ff, hh, ww] = self.frames;
        let co = self.out_channels;
        let mut video = vec![0f32; co * ff * hh * ww];
        let mut r0 = 0;
        for name in &self.outputs {
            let t = out.remove(name).ok_or_else(|| Error::Device(format!("decoder graph returned no {name}")))?;
            let n = t.shape[2];
            let v = t.f32()?;
            for cf in 0..co * ff {
                video[(cf * hh + r0) * ww..(cf * hh + r0 + n) * ww].copy_from_slice(&v[cf * n * ww..(cf + 1) * n * ww]);
            }
            r0 += n;
        }
        Tensor::new(&[1, co, ff, hh, ww], video)
    }

    /// Normalized latents (from the DiT) → video: de-normalize, mix `noise_scale` of fresh
    /// noise (`z ← (1 − s)·z + s·ε`), decode.
    pub fn decode(&mut self, z: &Tensor) -> Result<Tensor> {
        let mut z = self.norm.apply(z, true)?;
        if self.noise_scale != 0.0 {
            let s = self.noise_scale;
            let eps = self.rng.normal_vec(z.numel(), 1.0);
            let v = z.f32()?.iter().zip(&eps).map(|(&a, &e)| (1.0 - s) * a + s * e).collect();
            z = Tensor::new(&z.shape, v)?;
        }
        self.run_raw(&z)
    }
}

/// One-shot encode: frames `[1, 3, F, H, W]` (or `[3, F, H, W]`) in [−1, 1] → raw posterior
/// mean `[1, C, F', H', W']`.
pub fn encode(vae: &LtxVae, backend: &dyn Backend, frames: &Tensor) -> Result<Tensor> {
    let dims = video_dims(frames, vae.config.in_channels, "frames")?;
    VaeEncoder::new(vae, backend, dims, &EncodeOptions::default())?.run(frames)
}

/// One-shot decode of normalized latents `[1, C, F', H', W']` (what the DiT produces) →
/// video `[1, 3, F, H, W]`.
pub fn decode(vae: &LtxVae, backend: &dyn Backend, latents: &Tensor, opts: &DecodeOptions) -> Result<Tensor> {
    let dims = video_dims(latents, vae.config.latent_channels, "latents")?;
    VaeDecoder::new(vae, backend, dims, opts)?.decode(latents)
}
