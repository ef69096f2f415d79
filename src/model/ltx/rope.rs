//! Host-built RoPE tables: LTX-Video's 3D video rope (diffusers
//! `LTXVideoRotaryPosEmbed`) and SG-WAM's 1D action rope, both in f32 in the
//! reference's op order (video angles reach ~1.6e4 rad, so never lower).
//!
//! Tables are in the `rope` op's format: one angle per (token, rotated pair),
//! `[B|1, L, rot_dims/2]`, applied with interleaved pairs (2i, 2i + 1).

use crate::bail;
use crate::error::Result;
use crate::graph::{GraphBuilder, RopeCfg, RopePairing, Var};

/// Latent grid of one video: F' frames × H' × W' tokens, flattened in (f, h, w) order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct VideoGrid {
    pub frames: usize,
    pub height: usize,
    pub width: usize,
}

impl VideoGrid {
    pub fn new(frames: usize, height: usize, width: usize) -> Self {
        VideoGrid { frames, height, width }
    }
    pub fn tokens(&self) -> usize {
        self.frames * self.height * self.width
    }
}

/// How token coordinates enter the video rope.
#[derive(Clone, Debug, PartialEq)]
pub enum VideoCoords {
    /// `rope_interpolation_scale = (s_f, s_h, s_w)` (LTXPipeline / LTXImageToVideoPipeline pass
    /// `(8/fps, 32, 32)`): `pos = (f·s_f/20, h·s_h/2048, w·s_w/2048)`.
    Scaled([f32; 3]),
    /// `rope_interpolation_scale=None`: raw indices `(f, h, w)`.
    Raw,
    /// Explicit `video_coords` `[B, 3, N]` (LTXConditionPipeline): `pos = (c₀/20, c₁/2048, c₂/2048)`.
    Explicit { batch: usize, coords: Vec<f32> },
}

/// Angle tables in the `rope` op's layout.
#[derive(Clone, Debug, PartialEq)]
pub struct RopeTables {
    /// 1 (shared by the batch) or B.
    pub batch: usize,
    pub tokens: usize,
    /// Rotated pairs per token (= rot_dims / 2).
    pub pairs: usize,
    pub cos: Vec<f32>,
    pub sin: Vec<f32>,
}

impl RopeTables {
    /// The tables as graph constants `[batch, tokens, pairs]`.
    pub fn constants(&self, b: &mut GraphBuilder, name: &str) -> Result<(Var, Var)> {
        let s = [self.batch, self.tokens, self.pairs];
        let c = b.constant(&format!("{name}.cos"), &s, self.cos.clone())?;
        let si = b.constant(&format!("{name}.sin"), &s, self.sin.clone())?;
        Ok((c, si))
    }

    /// diffusers' D-wide layout `[batch, tokens, lead + 2·pairs]`: `lead` leading
    /// unrotated channels (cos 1, sin 0), then each angle repeated for its pair.
    pub fn full_width(&self, lead: usize) -> (Vec<f32>, Vec<f32>) {
        let w = lead + 2 * self.pairs;
        let mut c = Vec::with_capacity(self.batch * self.tokens * w);
        let mut s = Vec::with_capacity(self.batch * self.tokens * w);
        for r in 0..self.batch * self.tokens {
            c.extend(std::iter::repeat_n(1.0, lead));
            s.extend(std::iter::repeat_n(0.0, lead));
            for p in 0..self.pairs {
                let (cv, sv) = (self.cos[r * self.pairs + p], self.sin[r * self.pairs + p]);
                c.extend([cv, cv]);
                s.extend([sv, sv]);
            }
        }
        (c, s)
    }
}

/// torch's f32 `linspace(start, end, steps)` on the CPU (ATen `linspace_kernel`, scalar loop):
/// the first half `start + step·i`, the second half `end − step·(steps − 1 − i)`, each as one
/// fused multiply-add (the compiler contracts them; plain multiply-then-add differs by one ulp
/// on some entries, e.g. entry 6 of `linspace(0, 1, 10)`, which moves rope angles near 1.6e4
/// rad by 2e-3). Checked against torch 2.15 for 5..2731 steps.
pub fn torch_linspace_f32(start: f32, end: f32, steps: usize) -> Vec<f32> {
    if steps == 1 {
        return vec![start];
    }
    let step = (end - start) / (steps - 1) as f32;
    let half = steps / 2;
    (0..steps).map(|i| if i < half { step.mul_add(i as f32, start) } else { (-step).mul_add((steps - i - 1) as f32, end) }).collect()
}

/// The video rope's `n = dim / 6` frequencies `ω_j = (10000^linspace(0, 1, n)·π)/2` (f32).
pub fn video_freqs(dim: usize) -> Vec<f32> {
    torch_linspace_f32(0.0, 1.0, dim / 6).into_iter().map(|l| (10000f32.powf(l) * std::f32::consts::PI) / 2.0).collect()
}

/// The `rope` op config for the video rope on D-wide q/k (before the head split): the
/// first `dim % 6` channels pass, the remaining ones rotate in interleaved pairs.
pub fn video_rope_cfg(dim: usize) -> RopeCfg {
    let lead = dim % 6;
    RopeCfg { pairing: RopePairing::Interleaved, n_heads: 1, head_dim: dim, rot_offset: lead, rot_dims: dim - lead }
}

/// LTX-Video's 3D rope for `dim`-wide q/k over `grid`: table column `3j + a` holds the angle
/// `ω_j·(2·pos_a − 1)` for axis a ∈ (f, h, w) (frequency-major).
pub fn video_rope(dim: usize, grid: VideoGrid, coords: &VideoCoords) -> Result<RopeTables> {
    let n = dim / 6;
    if n < 2 || !dim.is_multiple_of(2) {
        bail!(Shape, "video rope: dim {dim} must be even with at least 2 frequencies per axis");
    }
    let tokens = grid.tokens();
    if tokens == 0 {
        bail!(Shape, "video rope: empty grid {grid:?}");
    }
    let freqs = video_freqs(dim);
    let batch = match coords {
        VideoCoords::Explicit { batch, coords } => {
            if *batch == 0 || coords.len() != batch * 3 * tokens {
                bail!(Shape, "video_coords: {} values, expected [{batch}, 3, {tokens}] for grid {grid:?}", coords.len());
            }
            *batch
        }
        _ => 1,
    };
    let pairs = 3 * n;
    let mut cos = Vec::with_capacity(batch * tokens * pairs);
    let mut sin = Vec::with_capacity(batch * tokens * pairs);
    for bi in 0..batch {
        for tok in 0..tokens {
            let (f, h, w) = (tok / (grid.height * grid.width), (tok / grid.width) % grid.height, tok % grid.width);
            let raw = [f as f32, h as f32, w as f32];
            let pos: [f32; 3] = match coords {
                // ((grid · s) · patch) / base, left to right in f32 (patch = 1).
                VideoCoords::Scaled(s) => [raw[0] * s[0] * 1.0 / 20.0, raw[1] * s[1] * 1.0 / 2048.0, raw[2] * s[2] * 1.0 / 2048.0],
                VideoCoords::Raw => raw,
                VideoCoords::Explicit { coords, .. } => {
                    let c = |a: usize| coords[(bi * 3 + a) * tokens + tok];
                    [c(0) / 20.0, c(1) / 2048.0, c(2) / 2048.0]
                }
            };
            for &fj in &freqs {
                for p in pos {
                    let ang = fj * (p * 2.0 - 1.0);
                    cos.push((ang as f64).cos() as f32);
                    sin.push((ang as f64).sin() as f32);
                }
            }
        }
    }
    Ok(RopeTables { batch, tokens, pairs, cos, sin })
}

/// LTXConditionPipeline's `video_coords` for `batch` copies of `grid`: latent index scaled by the
/// VAE compression, frame coordinate `max(0, f·t_c + 1 − t_c)/fps` → `[batch, 3, N]`.
pub fn condition_video_coords(grid: VideoGrid, batch: usize, fps: f32, vae_temporal: usize, vae_spatial: usize) -> Vec<f32> {
    let n = grid.tokens();
    let mut out = vec![0f32; batch * 3 * n];
    for bi in 0..batch {
        for tok in 0..n {
            let (f, h, w) = (tok / (grid.height * grid.width), (tok / grid.width) % grid.height, tok % grid.width);
            let fr = (f * vae_temporal + 1).saturating_sub(vae_temporal) as f32;
            out[(bi * 3) * n + tok] = fr * (1.0 / fps);
            out[(bi * 3 + 1) * n + tok] = (h * vae_spatial) as f32;
            out[(bi * 3 + 2) * n + tok] = (w * vae_spatial) as f32;
        }
    }
    out
}

/// The `rope` op config for SG-WAM's action rope: standard per-head rope with adjacent pairs.
pub fn action_rope_cfg(heads: usize, head_dim: usize) -> RopeCfg {
    RopeCfg { pairing: RopePairing::Interleaved, n_heads: heads, head_dim, rot_offset: 0, rot_dims: head_dim }
}

/// SG-WAM's 1D action rope over `tokens` positions (state 0, actions 1..H): pair j of every
/// head turns by `pos · 1/θ^(2j/hd)` (f32, as the reference). Table `[1, tokens, hd/2]`.
pub fn action_rope(tokens: usize, head_dim: usize, theta: f32) -> Result<RopeTables> {
    if !head_dim.is_multiple_of(2) || head_dim == 0 || tokens == 0 {
        bail!(Shape, "action rope: head_dim {head_dim} must be even and positive, tokens {tokens} positive");
    }
    let pairs = head_dim / 2;
    let inv: Vec<f32> = (0..pairs).map(|j| 1.0 / theta.powf(2.0 * j as f32 / head_dim as f32)).collect();
    let mut cos = Vec::with_capacity(tokens * pairs);
    let mut sin = Vec::with_capacity(tokens * pairs);
    for p in 0..tokens {
        for &f in &inv {
            let a = p as f32 * f;
            cos.push((a as f64).cos() as f32);
            sin.push((a as f64).sin() as f32);
        }
    }
    Ok(RopeTables { batch: 1, tokens, pairs, cos, sin })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linspace_matches_endpoints_and_halves() {
        let l = torch_linspace_f32(0.0, 1.0, 5);
        assert_eq!(l, vec![0.0, 0.25, 0.5, 0.75, 1.0]);
        let l = torch_linspace_f32(0.0, 1.0, 341);
        assert_eq!(l[0], 0.0);
        assert_eq!(l[340], 1.0);
        // torch.linspace(0, 1, 10, dtype=float32)[6] = 0x3f2aaaab (fused: 1 − 3·step rounded once).
        assert_eq!(torch_linspace_f32(0.0, 1.0, 10)[6].to_bits(), 0x3f2a_aaab);
    }

    #[test]
    fn video_rope_layout() {
        // D = 32: n = 5 frequencies, 2 leading unrotated channels, 15 pairs.
        let t = video_rope(32, VideoGrid::new(2, 3, 5), &VideoCoords::Raw).unwrap();
        assert_eq!((t.batch, t.tokens, t.pairs), (1, 30, 15));
        // Token (f=1, h=2, w=3) = 1·15 + 2·5 + 3 = 28, frequency 0 = π/2: angles π/2·(2p − 1).
        let row = &t.cos[28 * 15..29 * 15];
        let w0 = std::f32::consts::PI / 2.0;
        for (a, p) in [1.0f32, 2.0, 3.0].iter().enumerate() {
            assert!((row[a] - ((w0 * (2.0 * p - 1.0)) as f64).cos() as f32).abs() < 1e-6);
        }
        let (c, s) = t.full_width(2);
        assert_eq!(c.len(), 30 * 32);
        assert_eq!((c[0], c[1], s[0], s[1]), (1.0, 1.0, 0.0, 0.0));
        assert_eq!(c[2], c[3]);
    }

    #[test]
    fn action_rope_position_zero_is_identity() {
        let t = action_rope(9, 16, 10000.0).unwrap();
        assert!(t.cos[..8].iter().all(|&c| c == 1.0) && t.sin[..8].iter().all(|&s| s == 0.0));
        assert!((t.cos[8] - 1f64.cos() as f32).abs() < 1e-7);
    }

    #[test]
    fn explicit_coords_are_checked() {
        let g = VideoGrid::new(1, 2, 2);
        assert!(video_rope(12, g, &VideoCoords::Explicit { batch: 1, coords: vec![0.0; 5] }).is_err());
        let vc = condition_video_coords(VideoGrid::new(2, 1, 1), 1, 25.0, 8, 32);
        assert_eq!(vc[0], 0.0);
        assert!((vc[1] - 1.0 / 25.0).abs() < 1e-7);
    }
}
