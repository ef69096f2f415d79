//! LTX-Video's DiT (diffusers `LTXVideoTransformer3DModel`), the video expert of SG-WAM.
//!
//! - `config`: the diffusers `config.json`;
//! - `timestep`: host sinusoid + AdaLN-single graph ops;
//! - `rope`: host-built 3D video rope and 1D action rope tables (f32);
//! - `transformer`: the graph (and the block halves SG-WAM's `wam` reuses).

pub mod config;
pub mod rope;
pub mod timestep;
pub mod transformer;

use std::path::Path;

pub use config::LtxConfig;
pub use rope::{VideoCoords, VideoGrid};
pub use transformer::{build_ltx_graph, LtxSpec};

use crate::bail;
use crate::error::Result;
use crate::tensor::Tensor;
use crate::tensor::Tensors;
use crate::weights::WeightStore;

/// Loads an LTX transformer checkpoint: a diffusers `transformer/` folder (`config.json` +
/// `diffusion_pytorch_model.safetensors`, or its sharded index), a pipeline folder holding
/// `transformer/`, or a folder with any other `*.safetensors` weights next to `config.json`.
pub fn load_checkpoint(path: &Path) -> Result<(LtxConfig, WeightStore)> {
    let dir = if path.join("transformer").join("config.json").exists() { path.join("transformer") } else { path.to_path_buf() };
    let cfg = LtxConfig::load(&dir)?;
    let mut w = WeightStore::new();
    let single = dir.join("diffusion_pytorch_model.safetensors");
    let index = dir.join("diffusion_pytorch_model.safetensors.index.json");
    if single.exists() && !index.exists() {
        w.load_safetensors(&single)?;
    } else {
        w.load_dir(&dir)?;
    }
    Ok((cfg, w))
}

/// The input map of [`build_ltx_graph`] from user-level values: `hidden_states` [B, N, C_in],
/// `timestep` σ·1000 (B values, or B·N when `spec.per_token_timestep`), `text` [Bt, L, C_cap],
/// `mask` Bt·L values (1 keep / 0 pad; any nonzero counts as keep).
pub fn ltx_inputs(spec: &LtxSpec, hidden_states: Tensor, timestep: &[f32], text: Tensor, mask: &[f32]) -> Result<Tensors> {
    let n = spec.grid.tokens();
    let want_t = if spec.per_token_timestep { spec.batch * n } else { spec.batch };
    if timestep.len() != want_t {
        bail!(
            Input,
            "timestep: {} values, expected {want_t} (batch {}, per-token {})",
            timestep.len(),
            spec.batch,
            spec.per_token_timestep
        );
    }
    if mask.len() != spec.text_batch * spec.text_len {
        bail!(Input, "encoder_attention_mask: {} values, expected {}", mask.len(), spec.text_batch * spec.text_len);
    }
    let t = if spec.per_token_timestep { n } else { 1 };
    let mut m = Tensors::new();
    m.insert(transformer::names::HIDDEN_STATES.into(), hidden_states);
    m.insert(
        transformer::names::TIMESTEP_PROJ.into(),
        Tensor::new(&[spec.batch, t, timestep::SINUSOID_DIM], timestep::sinusoid(timestep))?,
    );
    m.insert(transformer::names::ENCODER_HIDDEN_STATES.into(), text);
    let mk: Vec<f32> = mask.iter().map(|&v| if v != 0.0 { 1.0 } else { 0.0 }).collect();
    m.insert(transformer::names::ENCODER_ATTENTION_MASK.into(), Tensor::new(&[spec.text_batch, spec.text_len], mk)?);
    Ok(m)
}

/// Packs latents `[B, C, F, H, W]` into tokens `[B, F·H·W, C]` in (f, h, w) order (diffusers
/// `_pack_latents` with patch 1).
pub fn pack_latents(lat: &Tensor) -> Result<Tensor> {
    let s = &lat.shape;
    if s.len() != 5 {
        bail!(Shape, "pack_latents: expected [B, C, F, H, W], got {s:?}");
    }
    let (b, c, n) = (s[0], s[1], s[2] * s[3] * s[4]);
    let src = lat.f32()?;
    let mut out = vec![0f32; b * n * c];
    for bi in 0..b {
        for ci in 0..c {
            for t in 0..n {
                out[(bi * n + t) * c + ci] = src[(bi * c + ci) * n + t];
            }
        }
    }
    Tensor::new(&[b, n, c], out)
}

/// The inverse of [`pack_latents`]: tokens `[B, F·H·W, C]` → `[B, C, F, H, W]` for `grid` (F, H, W).
pub fn unpack_latents(tokens: &Tensor, grid: [usize; 3]) -> Result<Tensor> {
    let s = &tokens.shape;
    let n = grid.iter().product::<usize>();
    if s.len() != 3 || s[1] != n {
        bail!(Shape, "unpack_latents: tokens {s:?} do not hold {n} = {}×{}×{} tokens per sample", grid[0], grid[1], grid[2]);
    }
    let (b, c) = (s[0], s[2]);
    let src = tokens.f32()?;
    let mut out = vec![0f32; b * n * c];
    for bi in 0..b {
        for t in 0..n {
            for ci in 0..c {
                out[(bi * c + ci) * n + t] = src[(bi * n + t) * c + ci];
            }
        }
    }
    Tensor::new(&[b, c, grid[0], grid[1], grid[2]], out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unpack_inverts_pack() {
        let lat = Tensor::new(&[2, 3, 2, 2, 5], (0..120).map(|i| i as f32 * 0.5 - 7.0).collect()).unwrap();
        let tokens = pack_latents(&lat).unwrap();
        assert_eq!(tokens.shape, [2, 20, 3]);
        assert_eq!(unpack_latents(&tokens, [2, 2, 5]).unwrap(), lat);
        assert!(unpack_latents(&tokens, [2, 2, 4]).is_err());
    }
}
