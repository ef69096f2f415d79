//! Rotary embedding.

use super::{Loc, LowerCx, Params};
use crate::backend::wgpu::pipelines::{Family, KernelKey};
use crate::error::Result;
use crate::graph::{RopeCfg, RopePairing};

pub fn lower(cx: &mut LowerCx, cfg: &RopeCfg, shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> Result<()> {
    let xs = shapes[0];
    let n: usize = xs.iter().product();
    let p = Params::new()
        .u(n)
        .u(xs[1])
        .u(cfg.n_heads)
        .u(cfg.head_dim)
        .u(cfg.rot_offset)
        .u(cfg.rot_dims / 2)
        .u((cfg.pairing == RopePairing::Interleaved) as usize)
        .u((shapes[1][0] > 1) as usize);
    let binds = vec![(1, ins[0].buf().clone()), (2, ins[1].buf().clone()), (3, ins[2].buf().clone()), (4, out.clone())];
    let groups = cx.grid(n.div_ceil(256));
    cx.push(KernelKey::new(Family::Rope, "rope"), binds, p, groups);
    Ok(())
}
