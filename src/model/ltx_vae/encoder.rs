//! `LTXVideoEncoder3d`: frames → posterior mean (the first `latent_channels` of
//! `conv_out`; the shared log-variance channel is dropped).

use super::blocks::{self, Act, ConvSpec, ResnetCtx};
use super::config::{Downsample, EncoderLayout, LtxVaeConfig};
use crate::error::Result;
use crate::graph::GraphBuilder;

/// Builds the encoder on row bands of frames `[3, F, h_i, W]`; returns the banded
/// channels-last posterior mean `[F', h_i/ratio, W', C]`.
pub fn build(b: &mut GraphBuilder, cfg: &LtxVaeConfig, lay: &EncoderLayout, frames: &Act) -> Result<Act> {
    let causal = cfg.encoder_causal;
    let ctx = ResnetCtx { causal, eps: cfg.resnet_norm_eps, temb: None, noise: false };
    let p = cfg.patch_size;
    let x = frames.map(b, |b, v| blocks::patchify(b, v, p))?;
    let mut x = blocks::conv(b, &x, "encoder.conv_in", lay.conv_in.1, &ConvSpec::k3(causal), None)?;
    for (i, blk) in lay.blocks.iter().enumerate() {
        let m = format!("encoder.down_blocks.{i}");
        for j in 0..blk.layers {
            x = blocks::resnet(b, &x, &format!("{m}.resnets.{j}"), blk.cin, blk.cin, &ctx)?;
        }
        match blk.down {
            Downsample::None => {}
            Downsample::Conv => {
                let spec = ConvSpec { k: 3, stride: [2, 2, 2], causal, extra_pad_t: 0 };
                x = blocks::conv(b, &x, &format!("{m}.downsamplers.0"), blk.cin, &spec, None)?;
            }
            Downsample::SpaceToDepth(s) => {
                x = blocks::downsampler(b, &x, &format!("{m}.downsamplers.0"), blk.cin, blk.cout, s)?;
            }
        }
        if blk.conv_out {
            x = blocks::resnet(b, &x, &format!("{m}.conv_out"), blk.cin, blk.cout, &ctx)?;
        }
    }
    for j in 0..lay.mid_layers {
        x = blocks::resnet(b, &x, &format!("encoder.mid_block.resnets.{j}"), lay.mid_channels, lay.mid_channels, &ctx)?;
    }
    let h = blocks::pixnorm(b, &x, None)?;
    let h = blocks::silu(b, &h)?;
    let c = cfg.latent_channels;
    let h = blocks::conv(b, &h, "encoder.conv_out", c + 1, &ConvSpec::k3(causal), None)?;
    h.map(b, |b, v| b.slice(v, 3, 0, c))
}
