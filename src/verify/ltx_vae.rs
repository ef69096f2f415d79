//! `sgwam verify --component ltx_vae_encoder | ltx_vae_decoder`: the LTX-Video VAE
//! against goldens from `weights_tool/python/gen_ltx_vae.py` (docs/golden/ltx_vae.md).

use std::path::Path;

use crate::backend::Backend;
use crate::error::Result;
use crate::golden::{Golden, Report};
use crate::model::ltx_vae::{DecodeOptions, EncodeOptions, LtxVae};
use crate::policy::vae::{VaeDecoder, VaeEncoder};
use crate::tensor::Tensors;

fn dims(shape: &[usize]) -> [usize; 3] {
    let n = shape.len();
    [shape[n - 3], shape[n - 2], shape[n - 1]]
}

/// Encoder: `sample` → `latent_mean` (raw posterior mean) and `latent_normalized`.
pub fn verify_encoder(checkpoint: &Path, golden: &Path, backend: &dyn Backend, tol: f64) -> Result<Report> {
    let vae = LtxVae::load(checkpoint)?;
    let g = Golden::open(golden)?;
    let sample = g.f32("sample")?;
    let mut enc = VaeEncoder::new(&vae, backend, dims(&sample.shape), &EncodeOptions::default())?;
    let mean = enc.run(&sample)?;
    let mut r = Report::new("ltx_vae_encoder", &backend.name(), tol);
    r.compare("latent_mean", &mean, &g.f32("latent_mean")?)?;
    if g.has("latent_normalized") {
        r.compare("latent_normalized", &vae.normalize(&mean)?, &g.f32("latent_normalized")?)?;
    }
    Ok(r)
}

/// Decoder: `latents` (+ `timestep`) → `decoded_nonoise` (no injected noise, the engine's
/// default) where the golden has it, else `decoded`; with recorded `injected_noise.*`
/// tensors also `decoded` with that noise fed in.
pub fn verify_decoder(checkpoint: &Path, golden: &Path, backend: &dyn Backend, tol: f64) -> Result<Report> {
    let vae = LtxVae::load(checkpoint)?;
    let g = Golden::open(golden)?;
    let z = g.f32("latents")?;
    let timestep = if g.has("timestep") { g.f32("timestep")?.f32()?[0] } else { 0.0 };
    let opts = DecodeOptions { timestep, ..Default::default() };
    let mut r = Report::new("ltx_vae_decoder", &backend.name(), tol);
    let out = VaeDecoder::new(&vae, backend, dims(&z.shape), &opts)?.run_raw(&z)?;
    let plain = if g.has("decoded_nonoise") { "decoded_nonoise" } else { "decoded" };
    r.compare(plain, &out, &g.f32(plain)?)?;
    let recorded: Vec<String> = g.names().filter(|n| n.starts_with("injected_noise.")).cloned().collect();
    if !recorded.is_empty() {
        let mut dec = VaeDecoder::new(&vae, backend, dims(&z.shape), &DecodeOptions { inject_noise: true, ..opts })?;
        let mut noise = Tensors::new();
        for n in &recorded {
            noise.insert(n.clone(), g.f32(n)?);
        }
        if dec.noise_inputs().len() != recorded.len() {
            crate::bail!(
                Input,
                "{}: {} recorded noise tensors, the decoder injects {}",
                golden.display(),
                recorded.len(),
                dec.noise_inputs().len()
            );
        }
        let out = dec.run_raw_with_noise(&z, &noise)?;
        r.compare("decoded (recorded noise)", &out, &g.f32("decoded")?)?;
    }
    Ok(r)
}
