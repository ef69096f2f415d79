//! Causal depthwise conv1d: one dispatch, one invocation per output value.

use super::params::{kernel_params, u};
use super::{Loc, LowerCx, Params};
use crate::backend::wgpu::pipelines::{Entry, KernelKey};
use crate::error::Result;

kernel_params! {
    /// x [B, len, channels] (n = B·len·channels values), k taps; silu 0 or 1.
    pub struct CausalConv1dParams {
        n: u32,
        len: u32,
        channels: u32,
        k: u32,
        silu: u32,
    }
}

pub fn lower(cx: &mut LowerCx, silu: bool, shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> Result<()> {
    let xs = shapes[0];
    let (l, c) = (xs[1], xs[2]);
    let k = *shapes[1].last().unwrap();
    let n: usize = xs.iter().product();
    let params = Params::of(&CausalConv1dParams { n: u(n), len: u(l), channels: u(c), k: u(k), silu: silu.into() });
    let binds = vec![(1, ins[0].buf().clone()), (2, ins[1].buf().clone()), (3, out.clone())];
    let groups = cx.grid(n.div_ceil(256));
    cx.push(KernelKey::new(Entry::Conv1dCausal), binds, params, groups);
    Ok(())
}
