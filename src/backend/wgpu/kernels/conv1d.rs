//! Causal depthwise conv1d: one dispatch, one invocation per output value.

use super::{Loc, LowerCx, Params};
use crate::backend::wgpu::pipelines::{Family, KernelKey};
use crate::error::Result;

pub fn lower(cx: &mut LowerCx, silu: bool, shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> Result<()> {
    let xs = shapes[0];
    let (l, c) = (xs[1], xs[2]);
    let k = *shapes[1].last().unwrap();
    let n: usize = xs.iter().product();
    let params = Params::new().u(n).u(l).u(c).u(k).u(silu as usize);
    let binds = vec![(1, ins[0].buf().clone()), (2, ins[1].buf().clone()), (3, out.clone())];
    let groups = cx.grid(n.div_ceil(256));
    cx.push(KernelKey::new(Family::Conv1d, "conv1d_causal"), binds, params, groups);
    Ok(())
}
