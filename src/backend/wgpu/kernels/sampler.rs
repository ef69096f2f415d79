//! The flow-matching sampler's kernels (`shaders/sampler.wgsl`): the Euler step fused with the
//! CFG combine, and the timestep sinusoid from the σ table. Both are flat, one invocation per
//! output value (per cos/sin pair for the sinusoid).

use super::{Loc, LowerCx, Params};
use crate::backend::wgpu::pipelines::{Family, KernelKey};
use crate::error::Result;
use crate::graph::{Node, Op};

pub fn lower(cx: &mut LowerCx, node: &Node, shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> Result<()> {
    let buf = |i: usize| ins[i].buf().clone();
    match node.op {
        Op::EulerStep { step, cfg } => {
            let n: usize = node.shape.iter().product();
            let w = if cfg { buf(3) } else { cx.dummy.clone() };
            let params = Params::new().u(n).u(step).u(cfg as usize);
            let binds = vec![(1, buf(0)), (2, buf(1)), (3, buf(2)), (4, w), (5, out.clone())];
            let groups = cx.grid(n.div_ceil(256));
            cx.push(KernelKey::new(Family::Sampler, "euler_step"), binds, params, groups);
        }
        Op::TimestepSinusoid { step, scale, clean } => {
            let (rows, tokens, h) = (node.shape[0], node.shape[1], shapes[1][0]);
            let n = rows * tokens * h;
            let params = Params::new().u(n).u(step).f(scale).u(clean).u(tokens).u(h);
            let binds = vec![(3, buf(0)), (6, buf(1)), (5, out.clone())];
            let groups = cx.grid(n.div_ceil(256));
            cx.push(KernelKey::new(Family::Sampler, "timestep_sinusoid"), binds, params, groups);
        }
        _ => unreachable!("sampler::lower called for {}", node.op.kind()),
    }
    Ok(())
}
