//! 3-D convolution (one dispatch per weight chunk) and the space/depth
//! rearrangements of the LTX-Video VAE, over channels-last activations.

use super::linear::{dtype_code, push_weight_textures, LinearTexParams, XIn, TEX_ROW_PAD};
use super::params::{kernel_params, u};
use super::{Loc, LowerCx, Params};
use crate::backend::wgpu::pipelines::{Entry, KernelKey};
use crate::backend::wgpu::upload::{self, GpuWeight, Layout};
use crate::backend::wgpu::variants::Tiling;
use crate::error::Result;
use crate::graph::{Conv3dCfg, Node, Op};

kernel_params! {
    /// x [f, h, w, cin] to y [fo, ho, wo, cout] (m = fo·ho·wo pixels) with a
    /// kt × kh × kw kernel (taps of them), strides, front/top/left pads; one weight
    /// chunk [cin·taps, ldw] writes channels [n0, n0 + nc). Flags are 0 or 1.
    pub struct Conv3dParams {
        f: u32,
        h: u32,
        w: u32,
        cin: u32,
        fo: u32,
        ho: u32,
        wo: u32,
        cout: u32,
        kt: u32,
        kh: u32,
        kw: u32,
        stride_t: u32,
        stride_h: u32,
        stride_w: u32,
        pad_t: u32,
        pad_h: u32,
        pad_w: u32,
        n0: u32,
        nc: u32,
        ldw: u32,
        has_bias: u32,
        has_res: u32,
        m: u32,
        taps: u32,
        /// conv_im2col only: the chunk's first output pixel, texels per texture row.
        m0: u32,
        k4p: u32,
    }

    /// n output values [fo, ho, wo, co] from x [f, h, w, c]: each output channel
    /// averages `group` space-to-depth channels; pad_t replicated first frames.
    pub struct SpaceToDepthParams {
        n: u32,
        fo: u32,
        ho: u32,
        wo: u32,
        co: u32,
        f: u32,
        h: u32,
        w: u32,
        c: u32,
        stride_t: u32,
        stride_h: u32,
        stride_w: u32,
        group: u32,
        pad_t: u32,
    }

    /// n output values [fo, ho, wo, co] from x [f, h, w, c], dropping the first drop_t frames.
    pub struct DepthToSpaceParams {
        n: u32,
        fo: u32,
        ho: u32,
        wo: u32,
        co: u32,
        f: u32,
        h: u32,
        w: u32,
        c: u32,
        stride_t: u32,
        stride_h: u32,
        stride_w: u32,
        drop_t: u32,
    }
}

impl Conv3dParams {
    /// The shapes, kernel, strides, pads and flags of a conv of x `xs` to y `ys`, writing every
    /// output channel (n0 = 0, nc = cout; ldw, m0, k4p zero: each kernel sets its own).
    fn of(cfg: &Conv3dCfg, xs: &[usize], ys: &[usize]) -> Self {
        Conv3dParams {
            f: u(xs[0]),
            h: u(xs[1]),
            w: u(xs[2]),
            cin: u(xs[3]),
            fo: u(ys[0]),
            ho: u(ys[1]),
            wo: u(ys[2]),
            cout: u(ys[3]),
            kt: u(cfg.kernel[0]),
            kh: u(cfg.kernel[1]),
            kw: u(cfg.kernel[2]),
            stride_t: u(cfg.stride[0]),
            stride_h: u(cfg.stride[1]),
            stride_w: u(cfg.stride[2]),
            pad_t: u(cfg.pad_t[0]),
            pad_h: u(cfg.pad_h[0]),
            pad_w: u(cfg.pad_w[0]),
            n0: 0,
            nc: u(ys[3]),
            ldw: 0,
            has_bias: cfg.bias.into(),
            has_res: cfg.residual.into(),
            m: u(ys[0] * ys[1] * ys[2]),
            taps: u(cfg.kernel.iter().product::<usize>()),
            m0: 0,
            k4p: 0,
        }
    }
}

/// A grid of (gx, rows) workgroups with rows folded into z over the per-dimension limit.
fn fold(cx: &LowerCx, name: &str, gx: usize, rows: usize) -> Result<[u32; 3]> {
    let m = cx.max_groups as usize;
    let (gy, gz) = if rows <= m { (rows.max(1), 1) } else { (m, rows.div_ceil(m)) };
    if gx > m || gz > m {
        crate::bail!(Device, "{name}: conv3d grid {gx}×{rows} exceeds the device's workgroup limit");
    }
    Ok([gx.max(1) as u32, gy as u32, gz as u32])
}

pub fn lower_conv(cx: &mut LowerCx, node: &Node, cfg: &Conv3dCfg, shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> Result<()> {
    let w = match ins[1] {
        Loc::Weight(w) if w.layout == Layout::Linear => w,
        Loc::Weight(w) if w.layout == Layout::LinearTex => return lower_conv_tex(cx, node, cfg, shapes, ins, w, out),
        _ => crate::bail!(Unsupported, "{}: the wgpu conv3d needs its kernel as a checkpoint weight", node.name),
    };
    let xs = shapes[0];
    let m = node.shape[0] * node.shape[1] * node.shape[2];
    let b = if cfg.bias { ins[2].buf().clone() } else { cx.dummy.clone() };
    let r = if cfg.residual { ins[ins.len() - 1].buf().clone() } else { cx.dummy.clone() };
    for ch in &w.chunks {
        // conv_rb: 4 channels per lane, as many lanes across channels as there are groups (≤ 8).
        let wx = ch.count.div_ceil(4).next_power_of_two().min(8);
        let entry = match cx.variants.tiling {
            Tiling::Naive => Entry::ConvNaive,
            Tiling::Cpu => [Entry::ConvRb1, Entry::ConvRb2, Entry::ConvRb4, Entry::ConvRb8][wx.trailing_zeros() as usize],
            Tiling::Gpu => Entry::ConvTiled,
        };
        let key = KernelKey::new(entry).with("W_DTYPE", dtype_code(w.dtype));
        let p = Params::of(&Conv3dParams { n0: u(ch.start), nc: u(ch.count), ldw: u(ch.ldw), ..Conv3dParams::of(cfg, xs, &node.shape) });
        let groups = match cx.variants.tiling {
            Tiling::Naive => cx.grid((m * ch.count).div_ceil(64)),
            Tiling::Cpu => fold(cx, &node.name, ch.count.div_ceil(4).div_ceil(wx), m.div_ceil(4).div_ceil(64 / wx))?,
            Tiling::Gpu => fold(cx, &node.name, ch.count.div_ceil(64), m.div_ceil(64))?,
        };
        let binds = vec![(1, ins[0].buf().clone()), (2, ch.buf.clone()), (3, b.clone()), (4, r.clone()), (5, out.clone())];
        cx.push(key, binds, p, groups);
    }
    Ok(())
}

/// Largest im2col texture of one conv3d chunk: bounds the device memory a chunk of a
/// full-size VAE layer takes (at 512 channels × 27 taps, 1200 output pixels).
const IM2COL_BYTES: usize = 64 << 20;

/// Output pixels (with the row blocks' padding) up to which a conv3d on the texture linears is
/// an implicit GEMM: the kernel's f32 divisions are exact below 2^20 (`udiv` in
/// shaders/linear_cpu_tex.wgsl).
const IMPLICIT_MAX_PIXELS: usize = 1 << 20;

/// Conv3d on the texture linears (CPU adapters). Where x's channels are whole texels and x fits
/// a texture, x is packed once (texel (xw·Cin/4 + c/4, f·H + y)) and a texture linear per weight
/// texture gathers its im2col rows from it (`XIn::Conv`: implicit GEMM, no im2col matrix).
/// Otherwise, per chunk of output pixels, conv_im2col (`shaders/conv3d_tex.wgsl`) fills the x
/// texture and the linears write the chunk's rows of y (bias and residual in their store).
fn lower_conv_tex(
    cx: &mut LowerCx,
    node: &Node,
    cfg: &Conv3dCfg,
    shapes: &[&[usize]],
    ins: &[&Loc],
    w: &GpuWeight,
    out: &wgpu::Buffer,
) -> Result<()> {
    let xs = shapes[0];
    let (fo, ho, wo, cout) = (node.shape[0], node.shape[1], node.shape[2], node.shape[3]);
    let m = fo * ho * wo;
    let taps = cfg.kernel.iter().product::<usize>();
    let k = xs[3] * taps;
    let k4p = upload::tex_width(k, upload::tex_lanes(cx.gpu)) / 4;
    if k4p.div_ceil(64) > cx.max_groups as usize {
        crate::bail!(Device, "{}: conv3d over K = {k} values per pixel exceeds the device's grid limits", node.name);
    }
    let b = if cfg.bias { ins[2].buf().clone() } else { cx.dummy.clone() };
    let r = if cfg.residual { ins[ins.len() - 1].buf().clone() } else { cx.dummy.clone() };
    let bro = [b, r, out.clone(), cx.dummy.clone()];
    let base = Conv3dParams { k4p: u(k4p), ..Conv3dParams::of(cfg, xs, &node.shape) };
    let lp =
        LinearTexParams { k: u(k), n: u(cout), k4p: u(k4p), has_bias: cfg.bias.into(), has_res: cfg.residual.into(), ..Default::default() };
    // x itself as a texture (texel (xw·Cin/4 + c/4, f·H + y)) where it fits: each input value is
    // then loaded from the buffer once, not once per tap.
    let (f, h, wd, cin) = (xs[0], xs[1], xs[2], xs[3]);
    let x_tex = cin.is_multiple_of(4) && cx.fits_packed_texture(wd * cin / 4, f * h);
    let x_view = if x_tex { Some(cx.pack_texture(ins[0].buf().clone(), wd * cin, wd * cin / 4, f * h, 5)) } else { None };
    if let Some(xv) = x_view.as_ref().filter(|_| m.next_multiple_of(TEX_ROW_PAD) <= IMPLICIT_MAX_PIXELS) {
        let conv = LinearTexParams {
            cv_f: base.f,
            cv_h: base.h,
            cv_w: base.w,
            cv_c4: u(cin / 4),
            cv_ho: base.ho,
            cv_wo: base.wo,
            cv_kh: base.kh,
            cv_kw: base.kw,
            cv_st: base.stride_t,
            cv_sh: base.stride_h,
            cv_sw: base.stride_w,
            cv_pt: base.pad_t,
            cv_ph: base.pad_h,
            cv_pw: base.pad_w,
            ..lp
        };
        // Chunks of output pixels (from row0) keep a linear's grid of row blocks in the limit.
        let chunk = (cx.max_groups as usize / TEX_ROW_PAD * TEX_ROW_PAD).max(TEX_ROW_PAD);
        for m0 in (0..m).step_by(chunk) {
            let rows = chunk.min(m - m0);
            let p = LinearTexParams { m: u(rows), mp: u(rows.next_multiple_of(TEX_ROW_PAD)), row0: u(m0), ..conv };
            push_weight_textures(cx, &node.name, w, xv, XIn::Conv, p, bro.clone(), &[])?;
        }
        return Ok(());
    }
    let max_rows = (IM2COL_BYTES / (k4p * 16)).min(cx.gpu.limits.max_texture_dimension_2d as usize).min(cx.max_groups as usize);
    let chunk = m.next_multiple_of(TEX_ROW_PAD).min(max_rows / TEX_ROW_PAD * TEX_ROW_PAD);
    if chunk == 0 {
        crate::bail!(Device, "{}: conv3d over K = {k} values per pixel exceeds the device's texture limits", node.name);
    }
    let xt = cx.x_texture(k4p, chunk);
    // The texture now holds im2col columns, no linear's x.
    xt.holds = None;
    let view = xt.view.clone();
    let key = KernelKey::new(if x_tex { Entry::ConvIm2colTex } else { Entry::ConvIm2col })
        .with("IC_CIN", u(cin))
        .with("IC_KH", u(cfg.kernel[1]))
        .with("IC_KW", u(cfg.kernel[2]))
        .with("IC_HO", u(ho))
        .with("IC_WO", u(wo));
    for m0 in (0..m).step_by(chunk) {
        let p = Params::of(&Conv3dParams { m0: u(m0), ..base });
        let groups = [k4p.div_ceil(64) as u32, chunk as u32, 1];
        if let Some(xv) = &x_view {
            cx.push_tex(key.clone(), vec![], vec![(8, view.clone()), (10, xv.clone())], p, groups);
        } else {
            let x = ins[0].buf().clone();
            cx.push_tex(key.clone(), vec![(1, x.clone()), (9, x)], vec![(8, view.clone())], p, groups);
        }
        let p = LinearTexParams { m: u(chunk.min(m - m0)), mp: u(chunk), row0: u(m0), ..lp };
        push_weight_textures(cx, &node.name, w, &view, XIn::Packed, p, bro.clone(), &[])?;
    }
    Ok(())
}

pub fn lower_space(cx: &mut LowerCx, node: &Node, shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> Result<()> {
    // Both are rank 4 (checked by the graph builder).
    let (x, o) = (shapes[0], &node.shape);
    let n: usize = o.iter().product();
    let (entry, params) = match node.op {
        Op::SpaceToDepth { stride: s, group, pad_t } => {
            let p = SpaceToDepthParams {
                n: u(n),
                fo: u(o[0]),
                ho: u(o[1]),
                wo: u(o[2]),
                co: u(o[3]),
                f: u(x[0]),
                h: u(x[1]),
                w: u(x[2]),
                c: u(x[3]),
                stride_t: u(s[0]),
                stride_h: u(s[1]),
                stride_w: u(s[2]),
                group: u(group),
                pad_t: u(pad_t),
            };
            (Entry::SpaceToDepth, Params::of(&p))
        }
        Op::DepthToSpace { stride: s, drop_t } => {
            let p = DepthToSpaceParams {
                n: u(n),
                fo: u(o[0]),
                ho: u(o[1]),
                wo: u(o[2]),
                co: u(o[3]),
                f: u(x[0]),
                h: u(x[1]),
                w: u(x[2]),
                c: u(x[3]),
                stride_t: u(s[0]),
                stride_h: u(s[1]),
                stride_w: u(s[2]),
                drop_t: u(drop_t),
            };
            (Entry::DepthToSpace, Params::of(&p))
        }
        _ => unreachable!(),
    };
    let groups = cx.grid(n.div_ceil(256));
    cx.push(KernelKey::new(entry), vec![(1, ins[0].buf().clone()), (3, out.clone())], params, groups);
    Ok(())
}
