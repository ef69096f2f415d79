//! `LTXVideoDecoder3d`: latents (already de-normalized) → frames in ≈[−1, 1].

use super::blocks::{self, Act, ConvSpec, ResnetCtx};
use super::config::{DecoderLayout, LtxVaeConfig};
use crate::bail;
use crate::error::Result;
use crate::graph::{GraphBuilder, Var};

/// Builds the decoder on row bands of channels-last latents `[F', h_i, W', C]`.
/// `temb_proj` is the 256-channel sinusoid of `t · timestep_scale_multiplier` [1, 256]
/// (required iff the checkpoint is timestep-conditioned); `noise` adds the
/// `injected_noise.*` inputs to the resnets that inject noise. Returns the banded
/// video `[3, F, h_i·ratio, W]` (channels-first per band).
pub fn build(
    b: &mut GraphBuilder,
    cfg: &LtxVaeConfig,
    lay: &DecoderLayout,
    z: &Act,
    temb_proj: Option<Var>,
    noise: bool,
) -> Result<Vec<Var>> {
    let causal = cfg.decoder_causal;
    if cfg.timestep_conditioning != temb_proj.is_some() {
        bail!(
            Input,
            "decoder: timestep_conditioning is {} but a timestep was {}",
            cfg.timestep_conditioning,
            if temb_proj.is_some() { "given" } else { "not given" }
        );
    }
    let eps = cfg.resnet_norm_eps;
    let mut x = blocks::conv(b, z, "decoder.conv_in", lay.conv_in.1, &ConvSpec::k3(causal), None)?;
    let c = lay.mid_channels;
    let temb = match temb_proj {
        Some(t) => Some(blocks::temb_mlp(b, "decoder.mid_block.time_embedder", t, 4 * c)?),
        None => None,
    };
    let ctx = ResnetCtx { causal, eps, temb, noise: noise && lay.mid_noise };
    for j in 0..lay.mid_layers {
        x = blocks::resnet(b, &x, &format!("decoder.mid_block.resnets.{j}"), c, c, &ctx)?;
    }
    for (i, blk) in lay.blocks.iter().enumerate() {
        let m = format!("decoder.up_blocks.{i}");
        if blk.conv_in {
            let ctx_in = ResnetCtx { causal, eps, temb: None, noise: noise && blk.noise };
            x = blocks::resnet(b, &x, &format!("{m}.conv_in"), blk.cin, blk.cout, &ctx_in)?;
        }
        let temb = match temb_proj {
            Some(t) => Some(blocks::temb_mlp(b, &format!("{m}.time_embedder"), t, blk.temb_dim)?),
            None => None,
        };
        if blk.upsample {
            x = blocks::upsampler(b, &x, &format!("{m}.upsamplers.0"), blk.cout * blk.factor, blk.factor, blk.residual, causal)?;
        }
        let ctx = ResnetCtx { causal, eps, temb, noise: noise && blk.noise };
        for j in 0..blk.layers {
            x = blocks::resnet(b, &x, &format!("{m}.resnets.{j}"), blk.cout, blk.cout, &ctx)?;
        }
    }
    let c = lay.out_channels;
    let modulate = match temb_proj {
        Some(t) => {
            let e = blocks::temb_mlp(b, "decoder.time_embedder", t, 2 * c)?;
            let rows = blocks::table_rows(b, e, "decoder.scale_shift_table", 2, c)?;
            Some((rows[1], rows[0]))
        }
        None => None,
    };
    let h = blocks::pixnorm(b, &x, modulate)?;
    let h = blocks::silu(b, &h)?;
    let p = cfg.patch_size;
    let h = blocks::conv(b, &h, "decoder.conv_out", cfg.out_channels * p * p, &ConvSpec::k3(causal), None)?;
    h.parts.iter().map(|&v| blocks::unpatchify(b, v, cfg.out_channels, p)).collect()
}

/// `Timesteps(256, flip_sin_to_cos=True, downscale_freq_shift=0)` of one timestep,
/// computed in f32 as PyTorch does: [cos(t·f_k), sin(t·f_k)], f_k = exp(−ln(1e4)·k/128).
pub fn timestep_proj(t: f32) -> Vec<f32> {
    let half = 128;
    let mut out = vec![0f32; 2 * half];
    for k in 0..half {
        let e = -(10000f64.ln() as f32) * k as f32 / half as f32;
        let arg = t * e.exp();
        out[k] = (arg as f64).cos() as f32;
        out[half + k] = (arg as f64).sin() as f32;
    }
    out
}
