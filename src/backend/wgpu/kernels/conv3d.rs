//! 3-D convolution (one dispatch per weight chunk) and the space/depth
//! rearrangements of the LTX-Video VAE, over channels-last activations.

use super::linear::dtype_code;
use super::{Loc, LowerCx, Params};
use crate::backend::wgpu::pipelines::{Family, KernelKey};
use crate::backend::wgpu::upload::Layout;
use crate::backend::wgpu::variants::Tiling;
use crate::error::Result;
use crate::graph::{Conv3dCfg, Node, Op};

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
        _ => crate::bail!(Unsupported, "{}: the wgpu conv3d needs its kernel as a checkpoint weight", node.name),
    };
    let xs = shapes[0];
    let (fo, ho, wo, cout) = (node.shape[0], node.shape[1], node.shape[2], node.shape[3]);
    let m = fo * ho * wo;
    let taps = cfg.kernel.iter().product::<usize>();
    let b = if cfg.bias { ins[2].buf().clone() } else { cx.dummy.clone() };
    let r = if cfg.residual { ins[ins.len() - 1].buf().clone() } else { cx.dummy.clone() };
    for ch in &w.chunks {
        // conv_rb: 4 channels per lane, as many lanes across channels as there are groups (≤ 8).
        let wx = ch.count.div_ceil(4).next_power_of_two().min(8);
        let entry = match cx.variants.tiling {
            Tiling::Naive => "conv_naive",
            Tiling::Cpu => ["conv_rb1", "conv_rb2", "conv_rb4", "conv_rb8"][wx.trailing_zeros() as usize],
            Tiling::Gpu => "conv_tiled",
        };
        let key = KernelKey::new(Family::Conv3d, entry).with("W_DTYPE", dtype_code(w.dtype));
        let mut p = Params::new();
        for v in [xs[0], xs[1], xs[2], xs[3], fo, ho, wo, cout] {
            p = p.u(v);
        }
        for v in cfg.kernel.iter().chain(&cfg.stride) {
            p = p.u(*v);
        }
        p = p.u(cfg.pad_t[0]).u(cfg.pad_h[0]).u(cfg.pad_w[0]);
        p = p.u(ch.start).u(ch.count).u(ch.ldw).u(cfg.bias as usize).u(cfg.residual as usize).u(m).u(taps);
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

pub fn lower_space(cx: &mut LowerCx, node: &Node, shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> Result<()> {
    let xs = shapes[0];
    let os = &node.shape;
    let n: usize = os.iter().product();
    let (entry, stride, a, pad) = match &node.op {
        Op::SpaceToDepth { stride, group, pad_t } => ("s2d", stride, *group, *pad_t),
        Op::DepthToSpace { stride, drop_t } => ("d2s", stride, *drop_t, 0),
        _ => unreachable!(),
    };
    let mut p = Params::new().u(n);
    for v in os.iter().chain(xs.iter()).chain(stride.iter()) {
        p = p.u(*v);
    }
    p = p.u(a).u(pad);
    let groups = cx.grid(n.div_ceil(256));
    cx.push(KernelKey::new(Family::Space, entry), vec![(1, ins[0].buf().clone()), (3, out.clone())], p, groups);
    Ok(())
}
