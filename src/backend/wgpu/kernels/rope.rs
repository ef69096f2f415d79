//! Rotary embedding.

use super::params::{kernel_params, u};
use super::{Loc, LowerCx, Params};
use crate::backend::wgpu::pipelines::{Entry, KernelKey};
use crate::error::Result;
use crate::graph::{RopeCfg, RopePairing};

kernel_params! {
    /// x [B, len, n_heads·head_dim], rotating dims [rot_offset, rot_offset + 2·half_rot)
    /// of each head; batched: cos/sin per batch row. Flags are 0 or 1.
    pub struct RopeParams {
        n: u32,
        len: u32,
        n_heads: u32,
        head_dim: u32,
        rot_offset: u32,
        half_rot: u32,
        interleaved: u32,
        batched: u32,
        /// Token row r of x starts at x_offset + r·x_stride: a view read in place (`views.rs`,
        /// `Views::rows`: the vision tower's q and k in its qkv projection), else 0 and
        /// n_heads·head_dim. y is plain.
        x_offset: u32,
        x_stride: u32,
    }
}

pub fn lower(cx: &mut LowerCx, x: usize, cfg: &RopeCfg, shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> Result<()> {
    let xs = shapes[0];
    let n: usize = xs.iter().product();
    let (x_offset, x_stride) = cx.views.rows(x, *xs.last().unwrap_or(&1));
    let p = Params::of(&RopeParams {
        n: u(n),
        len: u(xs[1]),
        n_heads: u(cfg.n_heads),
        head_dim: u(cfg.head_dim),
        rot_offset: u(cfg.rot_offset),
        half_rot: u(cfg.rot_dims / 2),
        interleaved: (cfg.pairing == RopePairing::Interleaved).into(),
        batched: (shapes[1][0] > 1).into(),
        x_offset: u(x_offset),
        x_stride: u(x_stride),
    });
    let binds = vec![(1, ins[0].buf().clone()), (2, ins[1].buf().clone()), (3, ins[2].buf().clone()), (4, out.clone())];
    let groups = cx.grid(n.div_ceil(256));
    cx.push(KernelKey::new(Entry::Rope), binds, p, groups);
    Ok(())
}
