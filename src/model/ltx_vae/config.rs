//! `AutoencoderKLLTXVideo`'s `config.json` (diffusers), and the block structure
//! it implies for the encoder and the decoder. Defaults are diffusers' class
//! defaults (the 0.9.0 layout); released checkpoints set every field.

use std::path::Path;

use serde::Deserialize;

use crate::bail;
use crate::error::Result;
use crate::model::config::{parse, read_json};

fn d3() -> usize {
    3
}
fn d128() -> usize {
    128
}
fn d4() -> usize {
    4
}
fn d1() -> usize {
    1
}
fn d_eps() -> f32 {
    1e-6
}
fn d_one() -> f32 {
    1.0
}
fn d_true() -> bool {
    true
}
fn d_blocks() -> Vec<usize> {
    vec![128, 256, 512, 512]
}
fn d_down_types() -> Vec<String> {
    vec!["LTXVideoDownBlock3D".into(); 4]
}
fn d_layers() -> Vec<usize> {
    vec![4, 3, 3, 3, 4]
}
fn d_scaling() -> Vec<bool> {
    vec![true, true, true, false]
}
fn d_noise() -> Vec<bool> {
    vec![false; 5]
}
fn d_conv4() -> Vec<String> {
    vec!["conv".into(); 4]
}
fn d_false4() -> Vec<bool> {
    vec![false; 4]
}
fn d_one4() -> Vec<usize> {
    vec![1; 4]
}

#[derive(Clone, Debug, Deserialize, serde::Serialize, PartialEq)]
pub struct LtxVaeConfig {
    #[serde(default = "d3")]
    pub in_channels: usize,
    #[serde(default = "d3")]
    pub out_channels: usize,
    #[serde(default = "d128")]
    pub latent_channels: usize,
    #[serde(default = "d_blocks")]
    pub block_out_channels: Vec<usize>,
    #[serde(default = "d_down_types")]
    pub down_block_types: Vec<String>,
    #[serde(default = "d_blocks")]
    pub decoder_block_out_channels: Vec<usize>,
    #[serde(default = "d_layers")]
    pub layers_per_block: Vec<usize>,
    #[serde(default = "d_layers")]
    pub decoder_layers_per_block: Vec<usize>,
    #[serde(default = "d_scaling")]
    pub spatio_temporal_scaling: Vec<bool>,
    #[serde(default = "d_scaling")]
    pub decoder_spatio_temporal_scaling: Vec<bool>,
    #[serde(default = "d_noise")]
    pub decoder_inject_noise: Vec<bool>,
    #[serde(default = "d_conv4")]
    pub downsample_type: Vec<String>,
    #[serde(default = "d_false4")]
    pub upsample_residual: Vec<bool>,
    #[serde(default = "d_one4")]
    pub upsample_factor: Vec<usize>,
    #[serde(default)]
    pub timestep_conditioning: bool,
    #[serde(default = "d4")]
    pub patch_size: usize,
    #[serde(default = "d1")]
    pub patch_size_t: usize,
    #[serde(default = "d_eps")]
    pub resnet_norm_eps: f32,
    #[serde(default = "d_one")]
    pub scaling_factor: f32,
    #[serde(default = "d_true")]
    pub encoder_causal: bool,
    #[serde(default)]
    pub decoder_causal: bool,
    #[serde(default)]
    pub spatial_compression_ratio: Option<usize>,
    #[serde(default)]
    pub temporal_compression_ratio: Option<usize>,
}

/// How a down block changes resolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Downsample {
    None,
    /// Causal conv with stride (2, 2, 2), channels kept (`LTXVideoDownBlock3D`, 0.9.0/0.9.1).
    Conv,
    /// `LTXVideoDownsampler3d` with this stride: conv + space-to-depth plus an averaged
    /// space-to-depth residual; changes channels (0.9.5+).
    SpaceToDepth([usize; 3]),
}

#[derive(Clone, Debug, PartialEq)]
pub struct DownBlock {
    pub cin: usize,
    pub cout: usize,
    /// Resnets at `cin`.
    pub layers: usize,
    pub down: Downsample,
    /// A channel-changing resnet `conv_out` after the downsampler (0.9.0/0.9.1 blocks).
    pub conv_out: bool,
}

#[derive(Clone, Debug, PartialEq)]
pub struct UpBlock {
    /// Channels entering the block and leaving it.
    pub cin: usize,
    pub cout: usize,
    /// A `conv_in` resnet cin → cout before the upsampler (0.9.0).
    pub conv_in: bool,
    /// Upsampler: conv `cout·factor → 8·cout`, depth-to-space (2, 2, 2), first frame dropped.
    pub upsample: bool,
    pub residual: bool,
    pub factor: usize,
    pub layers: usize,
    pub noise: bool,
    /// Width of the block's timestep MLP (4 × its diffusers `in_channels`).
    pub temb_dim: usize,
}

/// The encoder's structure as diffusers builds it from the config.
#[derive(Clone, Debug, PartialEq)]
pub struct EncoderLayout {
    pub conv_in: (usize, usize),
    pub blocks: Vec<DownBlock>,
    pub mid_channels: usize,
    pub mid_layers: usize,
    pub spatial_ratio: usize,
    pub temporal_ratio: usize,
}

#[derive(Clone, Debug, PartialEq)]
pub struct DecoderLayout {
    pub conv_in: (usize, usize),
    pub mid_channels: usize,
    pub mid_layers: usize,
    pub mid_noise: bool,
    pub blocks: Vec<UpBlock>,
    pub out_channels: usize,
    pub spatial_ratio: usize,
    pub temporal_ratio: usize,
}

impl LtxVaeConfig {
    pub fn load(path: &Path) -> Result<Self> {
        let v = read_json(path)?;
        let c: LtxVaeConfig = parse(&v, &path.display().to_string())?;
        c.encoder_layout().map_err(|e| prefix_err(path, e))?;
        c.decoder_layout().map_err(|e| prefix_err(path, e))?;
        Ok(c)
    }

    fn check_common(&self) -> Result<()> {
        if self.patch_size_t != 1 {
            bail!(Unsupported, "config: patch_size_t = {} (every released LTX-Video VAE uses 1)", self.patch_size_t);
        }
        if self.patch_size == 0 || self.in_channels == 0 || self.out_channels == 0 || self.latent_channels == 0 {
            bail!(Weights, "config: patch_size, in/out_channels and latent_channels must be positive");
        }
        if !(self.scaling_factor.is_finite() && self.scaling_factor != 0.0) {
            bail!(Weights, "config: scaling_factor = {} must be finite and non-zero", self.scaling_factor);
        }
        Ok(())
    }

    /// The encoder blocks, following `LTXVideoEncoder3d.__init__`.
    pub fn encoder_layout(&self) -> Result<EncoderLayout> {
        self.check_common()?;
        let boc = &self.block_out_channels;
        let is_095 = self.down_block_types.last().map(|s| s == "LTXVideo095DownBlock3D").unwrap_or(false);
        let n = boc.len().saturating_sub(is_095 as usize);
        if boc.is_empty() || boc.contains(&0) || n == 0 {
            bail!(Weights, "config: block_out_channels {boc:?} must be non-empty and positive");
        }
        if self.down_block_types.len() < n || self.spatio_temporal_scaling.len() < n || self.layers_per_block.len() < n + 1 {
            bail!(
                Weights,
                "config: {n} down blocks need down_block_types ({}), spatio_temporal_scaling ({}) and {} layers_per_block ({})",
                self.down_block_types.len(),
                self.spatio_temporal_scaling.len(),
                n + 1,
                self.layers_per_block.len()
            );
        }
        let cin0 = self.in_channels * self.patch_size * self.patch_size;
        let mut blocks = vec![];
        let mut out = boc[0];
        let (mut sr, mut tr) = (self.patch_size, self.patch_size_t);
        for i in 0..n {
            let cin = out;
            out = if !is_095 {
                if i + 1 < n {
                    boc[i + 1]
                } else {
                    boc[i]
                }
            } else {
                boc[i + 1]
            };
            let scale = self.spatio_temporal_scaling[i];
            let blk = match self.down_block_types[i].as_str() {
                "LTXVideoDownBlock3D" => DownBlock {
                    cin,
                    cout: out,
                    layers: self.layers_per_block[i],
                    down: if scale { Downsample::Conv } else { Downsample::None },
                    conv_out: cin != out,
                },
                "LTXVideo095DownBlock3D" => {
                    let ty = self.downsample_type.get(i).map(String::as_str).unwrap_or("conv");
                    let down = if !scale {
                        Downsample::None
                    } else {
                        match ty {
                            "conv" => Downsample::Conv,
                            "spatial" => Downsample::SpaceToDepth([1, 2, 2]),
                            "temporal" => Downsample::SpaceToDepth([2, 1, 1]),
                            "spatiotemporal" => Downsample::SpaceToDepth([2, 2, 2]),
                            other => {
                                bail!(Weights, "config: downsample_type[{i}] = {other:?} (conv | spatial | temporal | spatiotemporal)")
                            }
                        }
                    };
                    let changes = matches!(down, Downsample::SpaceToDepth(_));
                    if !changes && cin != out {
                        bail!(Weights, "config: down block {i} ({ty}, scaling {scale}) cannot change channels {cin} → {out}");
                    }
                    if let Downsample::SpaceToDepth(s) = down {
                        let prod = s[0] * s[1] * s[2];
                        if !out.is_multiple_of(prod) || !(cin * prod).is_multiple_of(out) {
                            bail!(Weights, "config: down block {i}: {cin} → {out} channels do not fit a {s:?} space-to-depth downsampler");
                        }
                    }
                    DownBlock { cin, cout: out, layers: self.layers_per_block[i], down, conv_out: false }
                }
                other => bail!(Weights, "config: down_block_types[{i}] = {other:?} (LTXVideoDownBlock3D | LTXVideo095DownBlock3D)"),
            };
            match blk.down {
                Downsample::Conv => {
                    sr *= 2;
                    tr *= 2;
                }
                Downsample::SpaceToDepth(s) => {
                    tr *= s[0];
                    sr *= s[1];
                    if s[1] != s[2] {
                        bail!(Unsupported, "config: down block {i} downsamples height and width differently ({s:?})");
                    }
                }
                Downsample::None => {}
            }
            blocks.push(blk);
        }
        if let Some(r) = self.spatial_compression_ratio {
            if r != sr {
                bail!(Weights, "config: spatial_compression_ratio = {r} but the blocks downsample {sr}×");
            }
        }
        if let Some(r) = self.temporal_compression_ratio {
            if r != tr {
                bail!(Weights, "config: temporal_compression_ratio = {r} but the blocks downsample {tr}×");
            }
        }
        Ok(EncoderLayout {
            conv_in: (cin0, boc[0]),
            blocks,
            mid_channels: out,
            mid_layers: self.layers_per_block[n],
            spatial_ratio: sr,
            temporal_ratio: tr,
        })
    }

    /// The decoder blocks, following `LTXVideoDecoder3d.__init__` (lists reversed there).
    pub fn decoder_layout(&self) -> Result<DecoderLayout> {
        self.check_common()?;
        let rev = |v: &[usize]| v.iter().rev().copied().collect::<Vec<_>>();
        let revb = |v: &[bool]| v.iter().rev().copied().collect::<Vec<_>>();
        let boc = rev(&self.decoder_block_out_channels);
        let n = boc.len();
        let layers = rev(&self.decoder_layers_per_block);
        let scaling = revb(&self.decoder_spatio_temporal_scaling);
        let noise = revb(&self.decoder_inject_noise);
        let residual = revb(&self.upsample_residual);
        let factor = rev(&self.upsample_factor);
        if n == 0 || boc.contains(&0) {
            bail!(Weights, "config: decoder_block_out_channels {:?} must be non-empty and positive", self.decoder_block_out_channels);
        }
        if layers.len() < n + 1 || scaling.len() < n || noise.len() < n + 1 || residual.len() < n || factor.len() < n {
            bail!(
                Weights,
                "config: {n} up blocks need {} decoder_layers_per_block ({}), decoder_spatio_temporal_scaling ({}), {} decoder_inject_noise ({}), upsample_residual ({}), upsample_factor ({})",
                n + 1,
                layers.len(),
                scaling.len(),
                n + 1,
                noise.len(),
                residual.len(),
                factor.len()
            );
        }
        // Reversed lists are read from the front (diffusers indexes them from 0 after reversing),
        // so trailing entries beyond n + 1 are the ones ignored: align to the reversed front.
        let mut c = boc[0];
        let mut blocks = vec![];
        let (mut sr, mut tr) = (self.patch_size, self.patch_size_t);
        for i in 0..n {
            let f = factor[i];
            if f == 0 || c % f != 0 || boc[i] % f != 0 {
                bail!(Weights, "config: up block {i}: upsample_factor {f} does not divide channels {c} / {}", boc[i]);
            }
            let (cin, cout) = (c / f, boc[i] / f);
            let conv_in = cin != cout;
            if conv_in && f != 1 {
                bail!(
                    Unsupported,
                    "config: up block {i} changes channels {cin} → {cout} with upsample_factor {f} (diffusers cannot run it)"
                );
            }
            if conv_in && self.timestep_conditioning {
                bail!(
                    Unsupported,
                    "config: up block {i} has a channel-changing conv_in under timestep conditioning (diffusers cannot run it)"
                );
            }
            // Channels entering the upsampler: the block input when f > 1, else cout.
            let up_in = cout * f;
            if !conv_in && up_in != c {
                bail!(Weights, "config: up block {i}: upsampler expects {up_in} channels, the block receives {c}");
            }
            if !scaling[i] && cout != if conv_in { cout } else { c } {
                bail!(Weights, "config: up block {i} has no upsampler but receives {c} channels for resnets at {cout}");
            }
            if scaling[i] {
                if residual[i] && (up_in % 8 != 0 || 8 % f != 0) {
                    bail!(
                        Weights,
                        "config: up block {i}: residual upsampler needs {up_in} channels divisible by 8 and factor {f} dividing 8"
                    );
                }
                if (8 * up_in) % f != 0 || (8 * up_in / f) % 8 != 0 {
                    bail!(Weights, "config: up block {i}: upsampler conv width 8·{up_in}/{f} is not a multiple of 8");
                }
                sr *= 2;
                tr *= 2;
            }
            blocks.push(UpBlock {
                cin: c,
                cout,
                conv_in,
                upsample: scaling[i],
                residual: residual[i],
                factor: f,
                layers: layers[i + 1],
                noise: noise[i + 1],
                temb_dim: 4 * cin,
            });
            c = cout;
        }
        Ok(DecoderLayout {
            conv_in: (self.latent_channels, boc[0]),
            mid_channels: boc[0],
            mid_layers: layers[0],
            mid_noise: noise[0],
            blocks,
            out_channels: c,
            spatial_ratio: sr,
            temporal_ratio: tr,
        })
    }

    /// The published LTX-Video 0.9.1 VAE layout (for planning; weights come from a checkpoint).
    pub fn ltx_091() -> Self {
        LtxVaeConfig {
            decoder_block_out_channels: vec![256, 512, 1024],
            decoder_layers_per_block: vec![5, 6, 7, 8],
            decoder_spatio_temporal_scaling: vec![true, true, true],
            decoder_inject_noise: vec![true, true, true, false],
            upsample_residual: vec![true, true, true],
            upsample_factor: vec![2, 2, 2],
            timestep_conditioning: true,
            ..Self::default()
        }
    }

    /// The published LTX-Video 0.9.5 / 0.9.7 VAE layout.
    pub fn ltx_095() -> Self {
        LtxVaeConfig {
            block_out_channels: vec![128, 256, 512, 1024, 2048],
            down_block_types: vec!["LTXVideo095DownBlock3D".into(); 4],
            layers_per_block: vec![4, 6, 6, 2, 2],
            spatio_temporal_scaling: vec![true; 4],
            downsample_type: ["spatial", "temporal", "spatiotemporal", "spatiotemporal"].map(String::from).to_vec(),
            decoder_layers_per_block: vec![5, 5, 5, 5],
            decoder_inject_noise: vec![false; 4],
            spatial_compression_ratio: Some(32),
            temporal_compression_ratio: Some(8),
            ..Self::ltx_091()
        }
    }

    /// A random-weight config of the 0.9.1 layout at reduced width, for benches and
    /// binding-limit tests: encoder 32, 64, 128, 128 (real depths 4, 3, 3, 3, 4),
    /// decoder 32, 64, 128 (real depths 5, 6, 7, 8), 128 latent channels.
    pub fn mid_091() -> Self {
        LtxVaeConfig {
            block_out_channels: vec![32, 64, 128, 128],
            decoder_block_out_channels: vec![32, 64, 128],
            decoder_layers_per_block: vec![5, 6, 7, 8],
            decoder_spatio_temporal_scaling: vec![true, true, true],
            decoder_inject_noise: vec![true, true, true, false],
            upsample_residual: vec![true, true, true],
            upsample_factor: vec![2, 2, 2],
            timestep_conditioning: true,
            ..Self::default()
        }
    }
}

impl Default for LtxVaeConfig {
    /// diffusers' class defaults (the 0.9.0 layout).
    fn default() -> Self {
        serde_json::from_str("{}").expect("every field has a default")
    }
}

fn prefix_err(path: &Path, e: crate::Error) -> crate::Error {
    match e {
        crate::Error::Weights(m) => crate::Error::Weights(format!("{}: {m}", path.display())),
        crate::Error::Unsupported(m) => crate::Error::Unsupported(format!("{}: {m}", path.display())),
        other => other,
    }
}
