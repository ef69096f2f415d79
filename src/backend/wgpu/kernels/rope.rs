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
        /// `rope_rows4`: log2 of the lanes per token row, a power of two up to 64.
        lanes_log2: u32,
    }
}

/// The rope of x [B, L, H·d]. In vec4s with the token rows on the grid (`rope_rows4`: no division
/// per value by a uniform) where every span it reads is whole vec4s (head_dim, rot_offset, the
/// view's offset and stride, and rot (interleaved) or rot/2 (rotate-half) multiples of 4) and
/// the grid fits; else value by value.
pub fn lower(cx: &mut LowerCx, x: usize, cfg: &RopeCfg, shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> Result<()> {
    let xs = shapes[0];
    let n: usize = xs.iter().product();
    let (x_offset, x_stride) = cx.views.rows(x, *xs.last().unwrap_or(&1));
    let half = cfg.rot_dims / 2;
    let mut p = RopeParams {
        n: u(n),
        len: u(xs[1]),
        n_heads: u(cfg.n_heads),
        head_dim: u(cfg.head_dim),
        rot_offset: u(cfg.rot_offset),
        half_rot: u(half),
        interleaved: (cfg.pairing == RopePairing::Interleaved).into(),
        batched: (shapes[1][0] > 1).into(),
        x_offset: u(x_offset),
        x_stride: u(x_stride),
        lanes_log2: 0,
    };
    let (w4, tokens) = (cfg.n_heads * cfg.head_dim / 4, n / (cfg.n_heads * cfg.head_dim).max(1));
    let lanes_log2 = super::copy::rows4_lanes_log2(w4);
    let grid = super::copy::rows4_grid(lanes_log2, w4, tokens, 1);
    // A vec4 is two interleaved pairs, or a rotate-half vec4 whose partner and angles are vec4s.
    let pairs = if cfg.pairing == RopePairing::Interleaved { cfg.rot_dims } else { half };
    let in_vec4s = [cfg.head_dim, cfg.rot_offset, pairs, x_offset, x_stride].iter().all(|v| v % 4 == 0);
    if in_vec4s && n > 0 && grid.iter().all(|&g| g <= cx.max_groups as usize) {
        (p.x_offset, p.x_stride, p.lanes_log2) = (u(x_offset / 4), u(x_stride / 4), lanes_log2);
        // The tables as scalars (interleaved) and as vec4s (rotate-half).
        let (c, s) = (ins[1].buf(), ins[2].buf());
        let binds = vec![(2, c.clone()), (3, s.clone()), (5, ins[0].buf().clone()), (6, c.clone()), (7, s.clone()), (8, out.clone())];
        let key = KernelKey::new(Entry::RopeRows4).with("ROPE_D4", u(cfg.head_dim / 4));
        cx.push(key, binds, Params::of(&p), grid.map(u));
        return Ok(());
    }
    let binds = vec![(1, ins[0].buf().clone()), (2, ins[1].buf().clone()), (3, ins[2].buf().clone()), (4, out.clone())];
    let groups = cx.grid(n.div_ceil(256));
    cx.push(KernelKey::new(Entry::Rope), binds, Params::of(&p), groups);
    Ok(())
}
