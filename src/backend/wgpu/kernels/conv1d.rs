//! Causal depthwise conv1d: one dispatch, one invocation per output value, or per 4 channels of a
//! time step where the channels allow it.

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
    let rows = n / c;
    if c.is_multiple_of(4) && rows <= cx.max_groups as usize && (c / 4).div_ceil(64) <= cx.max_groups as usize {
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
