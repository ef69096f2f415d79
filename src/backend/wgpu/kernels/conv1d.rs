//! Causal depthwise conv1d: one dispatch, one invocation per output value, or per 4 channels of a
//! time step where the channels allow it (reading x and w from textures on CPU adapters, where
//! device copies can fill them).

use super::params::{kernel_params, u};
use super::{Loc, LowerCx, Params};
use crate::backend::wgpu::pipelines::{Entry, KernelKey};
use crate::error::Result;
use crate::graph::Node;

kernel_params! {
    /// x [B, len, channels] (n = B·len·channels values), k taps; silu 0 or 1; x's row r at
    /// x_offset + r·x_stride (a view read in place, `Views::rows`; else 0 and channels).
    pub struct CausalConv1dParams {
        n: u32,
        len: u32,
        channels: u32,
        k: u32,
        silu: u32,
        x_offset: u32,
        x_stride: u32,
    }
}

/// The `LowerCx::packed_textures` slot of the conv's x texture.
const X_SLOT: u8 = 7;

pub fn lower(cx: &mut LowerCx, node: &Node, silu: bool, shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> Result<()> {
    let xs = shapes[0];
    let (l, c) = (xs[1], xs[2]);
    let k = *shapes[1].last().unwrap();
    let n: usize = xs.iter().product();
    let (x_offset, x_stride) = cx.views.rows(node.inputs[0], c);
    let plain = (x_offset, x_stride) == (0, c);
    let p =
        CausalConv1dParams { n: u(n), len: u(l), channels: u(c), k: u(k), silu: silu.into(), x_offset: u(x_offset), x_stride: u(x_stride) };
    let params = Params::of(&p);
    let rows = n / c;
    let grid_fits = rows <= cx.max_groups as usize && (c / 4).div_ceil(64) <= cx.max_groups as usize;
    // x [rows, C] as C/4 texels a row, w [C, 4] as one texel a channel.
    // (A view stays in its buffer: `LowerCx::conv1d_reads_views` keeps a copy where this holds.)
    let tex = k == 4
        && plain
        && cx.copies_rows(c, c / 4)
        && cx.worth_copying(rows * c)
        && cx.copies_rows(4 * c, c)
        && cx.fits_packed_texture(c / 4, rows)
        && cx.fits_packed_texture(c, 1);
    if c.is_multiple_of(4) && grid_fits && tex {
        let xt = cx.pack_texture(ins[0].buf().clone(), c, c / 4, rows, X_SLOT);
        let wt = cx.operand_texture(node.inputs[1], ins[1].buf().clone(), 4 * c, c, 1, super::OPERAND_SLOT);
        let groups = [(c / 4).div_ceil(64) as u32, rows as u32, 1];
        cx.push_tex(KernelKey::new(Entry::Conv1dCausal4Tex), vec![(5, out.clone())], vec![(7, xt), (8, wt)], params, groups);
        return Ok(());
    }
    if [c, x_offset, x_stride].iter().all(|v| v.is_multiple_of(4)) && grid_fits {
        let w = ins[1].buf().clone();
        // w as f32s (binding 2) and as vec4s for 4 taps (binding 6; C % 4 == 0 keeps it whole).
        let binds = vec![(4, ins[0].buf().clone()), (2, w.clone()), (6, w), (5, out.clone())];
        cx.push(KernelKey::new(Entry::Conv1dCausal4), binds, params, [(c / 4).div_ceil(64) as u32, rows as u32, 1]);
        return Ok(());
    }
    let binds = vec![(1, ins[0].buf().clone()), (2, ins[1].buf().clone()), (3, out.clone())];
    let groups = cx.grid(n.div_ceil(256));
    cx.push(KernelKey::new(Entry::Conv1dCausal), binds, params, groups);
    Ok(())
}
