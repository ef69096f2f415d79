//! The VAE's building blocks over channels-last activations split into row
//! bands. A value is a list of parts `[F, h_i, W, C]` stacked along H (one part
//! when untiled). Every op of the VAE is per pixel except the convolutions and
//! the space/depth rearrangements, so a band needs its neighbours only for a
//! conv's halo rows, gathered here with slices; the result is exactly the
//! untiled one, while no single buffer exceeds the band size the planner chose.

use crate::bail;
use crate::error::Result;
use crate::graph::{Conv3dCfg, GraphBuilder, NormKind, Unary, Var};
use crate::tensor::DType;

/// Channel RMS norm epsilon (`RMSNorm(eps=1e-8, elementwise_affine=False)`).
pub const PIXNORM_EPS: f32 = 1e-8;

/// A channels-last activation as row bands `[F, h_i, W, C]`.
#[derive(Clone, Debug)]
pub struct Act {
    pub parts: Vec<Var>,
}

impl Act {
    pub fn one(v: Var) -> Act {
        Act { parts: vec![v] }
    }
    /// Rows of each band.
    pub fn rows(&self, b: &GraphBuilder) -> Vec<usize> {
        self.parts.iter().map(|&p| b.shape(p)[1]).collect()
    }
    /// (frames, total rows, columns, channels).
    pub fn dims(&self, b: &GraphBuilder) -> [usize; 4] {
        let s = b.shape(self.parts[0]);
        [s[0], self.rows(b).iter().sum(), s[2], s[3]]
    }
    /// Applies a per-pixel op to every band.
    pub fn map(&self, b: &mut GraphBuilder, mut f: impl FnMut(&mut GraphBuilder, Var) -> Result<Var>) -> Result<Act> {
        let parts = self.parts.iter().map(|&p| f(b, p)).collect::<Result<Vec<_>>>()?;
        Ok(Act { parts })
    }
    /// Band-wise binary op with an activation of the same banding.
    pub fn zip(&self, other: &Act, b: &mut GraphBuilder, mut f: impl FnMut(&mut GraphBuilder, Var, Var) -> Result<Var>) -> Result<Act> {
        if self.rows(b) != other.rows(b) {
            bail!(Shape, "{}: bands {:?} vs {:?}", b.graph.nodes[self.parts[0].0].name, self.rows(b), other.rows(b));
        }
        let parts = self.parts.iter().zip(&other.parts).map(|(&x, &y)| f(b, x, y)).collect::<Result<Vec<_>>>()?;
        Ok(Act { parts })
    }
    /// All bands as one tensor (concatenated along H).
    pub fn joined(&self, b: &mut GraphBuilder) -> Result<Var> {
        if self.parts.len() == 1 {
            return Ok(self.parts[0]);
        }
        b.concat(&self.parts, 1)
    }
}

/// Rows [lo, hi) of a banded value as one tensor (slices of the bands it spans).
pub fn gather_rows(b: &mut GraphBuilder, x: &Act, lo: usize, hi: usize) -> Result<Var> {
    let mut pieces = vec![];
    let mut off = 0;
    for (&p, r) in x.parts.iter().zip(x.rows(b)) {
        let (s, e) = (lo.max(off), hi.min(off + r));
        if s < e {
            pieces.push(if s == off && e == off + r { p } else { b.slice(p, 1, s - off, e - s)? });
        }
        off += r;
    }
    if pieces.is_empty() {
        bail!(Shape, "rows [{lo}, {hi}) are outside a value of {off} rows");
    }
    if pieces.len() == 1 {
        Ok(pieces[0])
    } else {
        b.concat(&pieces, 1)
    }
}

/// An `LTXVideoCausalConv3d` (cubic kernel k, stride `stride`) at module path
/// `module` (weights `{module}.conv.weight` / `.bias`), with `extra_pad_t` more
/// copies of frame 0 before the causal padding (the 0.9.5 downsampler's frame
/// duplication) and an optional fused residual of the output's banding.
pub struct ConvSpec {
    pub k: usize,
    pub stride: [usize; 3],
    pub causal: bool,
    pub extra_pad_t: usize,
}

impl ConvSpec {
    pub fn k3(causal: bool) -> Self {
        ConvSpec { k: 3, stride: [1, 1, 1], causal, extra_pad_t: 0 }
    }
    pub fn pointwise() -> Self {
        ConvSpec { k: 1, stride: [1, 1, 1], causal: true, extra_pad_t: 0 }
    }
}

pub fn conv(b: &mut GraphBuilder, x: &Act, module: &str, c_out: usize, spec: &ConvSpec, residual: Option<&Act>) -> Result<Act> {
    let k = spec.k;
    let pad_t = if spec.causal { [k - 1 + spec.extra_pad_t, 0] } else { [(k - 1) / 2 + spec.extra_pad_t, (k - 1) / 2] };
    let p = k / 2;
    let [_, h, _, _] = x.dims(b);
    let sh = spec.stride[1];
    let rows = x.rows(b);
    // Output band boundaries follow the input's, divided by the row stride.
    let ho = (h + 2 * p - k) / sh + 1;
    let mut starts = vec![];
    let mut off = 0;
    for &r in &rows {
        if off % sh != 0 {
            bail!(Shape, "{module}: band boundary at row {off} is not a multiple of the row stride {sh}");
        }
        starts.push(off / sh);
        off += r;
    }
    starts.push(ho);
    if let Some(r) = residual {
        let want: Vec<usize> = starts.windows(2).map(|w| w[1] - w[0]).collect();
        if r.rows(b) != want {
            bail!(Shape, "{module}: residual bands {:?} vs output bands {want:?}", r.rows(b));
        }
    }
    let mut parts = vec![];
    for i in 0..rows.len() {
        let (y0, y1) = (starts[i], starts[i + 1]);
        if y1 <= y0 {
            bail!(Shape, "{module}: band {i} of {} rows yields no output rows at stride {sh}", rows[i]);
        }
        let lo_u = (y0 * sh) as isize - p as isize;
        let hi_u = ((y1 - 1) * sh + k) as isize - p as isize;
        let (lo, hi) = (lo_u.max(0) as usize, (hi_u as usize).min(h));
        let pad_h = [(lo as isize - lo_u) as usize, (hi_u - hi as isize) as usize];
        let xin = gather_rows(b, x, lo, hi)?;
        let cfg =
            Conv3dCfg { kernel: [k, k, k], stride: spec.stride, pad_t, pad_h, pad_w: [p, p], bias: true, residual: residual.is_some() };
        let r = residual.map(|r| r.parts[i]);
        parts.push(b.conv3d(xin, &format!("{module}.conv"), c_out, cfg, r)?);
    }
    Ok(Act { parts })
}

/// x·rsqrt(mean_c(x²) + 1e-8), optionally `·(1 + scale) + shift` with [1, 1, C] rows.
pub fn pixnorm(b: &mut GraphBuilder, x: &Act, modulate: Option<(Var, Var)>) -> Result<Act> {
    x.map(b, |b, p| {
        let s = b.shape(p).to_vec();
        match modulate {
            None => b.rms_norm(p, None, s[3], PIXNORM_EPS, false),
            Some((scale, shift)) => {
                let v = b.reshape(p, &[1, s[0] * s[1] * s[2], s[3]])?;
                let m = b.modulate(v, scale, shift, NormKind::Rms, PIXNORM_EPS)?;
                b.reshape(m, &s)
            }
        }
    })
}

pub fn silu(b: &mut GraphBuilder, x: &Act) -> Result<Act> {
    x.map(b, |b, p| Ok(b.unary(p, Unary::Silu)))
}

/// `PixArtAlphaCombinedTimestepSizeEmbeddings` without extra conditions: the
/// timestep MLP on the 256-channel sinusoid `proj` [1, 256] → [1, dim].
pub fn temb_mlp(b: &mut GraphBuilder, module: &str, proj: Var, dim: usize) -> Result<Var> {
    let h = b.linear(proj, &format!("{module}.timestep_embedder.linear_1"), dim, true)?;
    let h = b.unary(h, Unary::Silu);
    b.linear(h, &format!("{module}.timestep_embedder.linear_2"), dim, true)
}

/// Rows of `temb` [1, n·c] + `table` [n, c] as [1, 1, c] operands.
pub fn table_rows(b: &mut GraphBuilder, temb: Var, table: &str, n: usize, c: usize) -> Result<Vec<Var>> {
    let t = b.weight(table, &[n, c])?;
    let e = b.reshape(temb, &[n, c])?;
    let s = b.add(e, t)?;
    (0..n)
        .map(|i| {
            let r = b.slice(s, 0, i, 1)?;
            b.reshape(r, &[1, 1, c])
        })
        .collect()
}

/// Per-resnet noise injection of the 0.9.1 decoder: graph inputs
/// `injected_noise.{module}.1` / `.2` of shape [H, W] (the torch.randn draws).
fn add_noise(b: &mut GraphBuilder, h: &Act, module: &str, which: usize, c: usize) -> Result<Act> {
    let [_, hh, w, _] = h.dims(b);
    let name = format!("injected_noise.{module}.{which}");
    let n = b.input(&name, &[hh, w], DType::F32);
    let scale = b.weight(&format!("{module}.per_channel_scale{which}"), &[c, 1, 1])?;
    // (The wgpu plan gives reshapes of weights no location: reshape a computed copy.)
    let scale = b.affine(scale, 1.0, 0.0);
    let scale = b.reshape(scale, &[1, 1, 1, c])?;
    let mut off = 0;
    let rows = h.rows(b);
    let mut parts = vec![];
    for (i, &p) in h.parts.iter().enumerate() {
        let nb = if rows.len() == 1 { n } else { b.slice(n, 0, off, rows[i])? };
        let nb = b.reshape(nb, &[1, rows[i], w, 1])?;
        let sn = b.mul(nb, scale)?;
        parts.push(b.add(p, sn)?);
        off += rows[i];
    }
    Ok(Act { parts })
}

/// What a resnet is conditioned on.
#[derive(Clone, Copy)]
pub struct ResnetCtx {
    pub causal: bool,
    pub eps: f32,
    /// The block's timestep embedding [1, 4·C] (with a `scale_shift_table` [4, C]).
    pub temb: Option<Var>,
    /// Inject the recorded/drawn spatial noise (a resnet with `per_channel_scale{1,2}`).
    pub noise: bool,
}

/// `LTXVideoResnetBlock3d`.
pub fn resnet(b: &mut GraphBuilder, x: &Act, module: &str, cin: usize, cout: usize, ctx: &ResnetCtx) -> Result<Act> {
    let [.., c] = x.dims(b);
    if c != cin {
        bail!(Shape, "{module}: input has {c} channels, the resnet expects {cin}");
    }
    if ctx.noise && cin != cout {
        bail!(Unsupported, "{module}: noise injection on a channel-changing resnet ({cin} → {cout})");
    }
    let mods = match ctx.temb {
        Some(t) => {
            if cin != cout {
                bail!(Unsupported, "{module}: a timestep-conditioned resnet must keep its channels ({cin} → {cout})");
            }
            Some(table_rows(b, t, &format!("{module}.scale_shift_table"), 4, cin)?)
        }
        None => None,
    };
    // mods rows: shift1, scale1, shift2, scale2.
    let h = pixnorm(b, x, mods.as_ref().map(|m| (m[1], m[0])))?;
    let h = silu(b, &h)?;
    let mut h = conv(b, &h, &format!("{module}.conv1"), cout, &ConvSpec::k3(ctx.causal), None)?;
    if ctx.noise {
        h = add_noise(b, &h, module, 1, cout)?;
    }
    let h = pixnorm(b, &h, mods.as_ref().map(|m| (m[3], m[2])))?;
    let h = silu(b, &h)?;
    let short = if cin != cout {
        let w = b.weight(&format!("{module}.norm3.weight"), &[cin])?;
        let bb = b.weight(&format!("{module}.norm3.bias"), &[cin])?;
        let n = x.map(b, |b, p| b.layer_norm(p, Some((w, bb)), ctx.eps))?;
        conv(b, &n, &format!("{module}.conv_shortcut"), cout, &ConvSpec::pointwise(), None)?
    } else {
        x.clone()
    };
    let mut out = conv(b, &h, &format!("{module}.conv2"), cout, &ConvSpec::k3(ctx.causal), Some(&short))?;
    if ctx.noise {
        out = add_noise(b, &out, module, 2, cout)?;
    }
    Ok(out)
}

/// `LTXVideoDownsampler3d` (0.9.5): conv + space-to-depth, plus the group-averaged
/// space-to-depth of the input; frame 0 duplicated `s0 − 1` times first.
pub fn downsampler(b: &mut GraphBuilder, x: &Act, module: &str, cin: usize, cout: usize, s: [usize; 3]) -> Result<Act> {
    let prod = s[0] * s[1] * s[2];
    let group = cin * prod / cout;
    let pad = s[0] - 1;
    let res = x.map(b, |b, p| b.space_to_depth(p, s, group, pad))?;
    let spec = ConvSpec { k: 3, stride: [1, 1, 1], causal: true, extra_pad_t: pad };
    let h = conv(b, x, &format!("{module}.conv"), cout / prod, &spec, None)?;
    let h = h.map(b, |b, p| b.space_to_depth(p, s, 1, 0))?;
    h.zip(&res, b, |b, p, r| b.add(p, r))
}

/// `LTXVideoUpsampler3d` with stride (2, 2, 2): conv `cin → 8·cin/factor`, depth-to-space,
/// first frame dropped; with `residual` plus the input's depth-to-space tiled 8/factor times
/// over channels.
pub fn upsampler(b: &mut GraphBuilder, x: &Act, module: &str, cin: usize, factor: usize, residual: bool, causal: bool) -> Result<Act> {
    let cy = 8 * cin / factor;
    let h = conv(b, x, &format!("{module}.conv"), cy, &ConvSpec::k3(causal), None)?;
    let h = h.map(b, |b, p| b.depth_to_space(p, [2, 2, 2], 1))?;
    if !residual {
        return Ok(h);
    }
    let r = x.map(b, |b, p| b.depth_to_space(p, [2, 2, 2], 1))?;
    let reps = 8 / factor;
    h.zip(&r, b, |b, p, r| {
        let s = b.shape(p).to_vec();
        let px = s[0] * s[1] * s[2];
        let pv = b.reshape(p, &[px, reps, cin / 8])?;
        let rv = b.reshape(r, &[px, 1, cin / 8])?;
        let o = b.add(pv, rv)?;
        b.reshape(o, &s)
    })
}

/// Patchify one band of frames [3, F, h, W] (channels-first, as PyTorch lays out one
/// video) into channels-last [F, h/p, W/p, 3·p²] with channel order (c, p_w, p_h).
pub fn patchify(b: &mut GraphBuilder, x: Var, p: usize) -> Result<Var> {
    let s = b.shape(x).to_vec();
    let (c, f, h, w) = (s[0], s[1], s[2], s[3]);
    let v = b.reshape(x, &[c, f, h / p, p, w / p, p])?;
    let v = b.permute(v, &[1, 2, 4, 0, 5, 3])?;
    b.reshape(v, &[f, h / p, w / p, c * p * p])
}

/// The inverse: channels-last [F, h, W, 3·p²] → [3, F, h·p, W·p] (channel ((c·p + a)·p + b)
/// goes to row h·p + b, column W·p + a).
pub fn unpatchify(b: &mut GraphBuilder, x: Var, c: usize, p: usize) -> Result<Var> {
    let s = b.shape(x).to_vec();
    let (f, h, w) = (s[0], s[1], s[2]);
    let v = b.reshape(x, &[f, h, w, c, p, p])?;
    let v = b.permute(v, &[3, 0, 1, 5, 2, 4])?;
    b.reshape(v, &[c, f, h * p, w * p])
}
