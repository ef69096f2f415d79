//! The flow-matching sampler's kernels (`shaders/sampler.wgsl`): the Euler step fused with the
//! CFG combine, and the timestep sinusoid from the σ table. Both are flat, one invocation per
//! output value (per cos/sin pair for the sinusoid), or per 4 where the sizes allow.

use super::params::{kernel_params, u};
use super::{Loc, LowerCx, Params};
use crate::backend::wgpu::pipelines::{Entry, KernelKey};
use crate::error::Result;
use crate::graph::{Node, Op};

kernel_params! {
    /// `x + (σ[step + 1] − σ[step])·v` over n values; with `cfg` = 1, v is the CFG combine
    /// of the guided and unguided halves of V. Value j of v is V[v_offset + (j / v_run)·v_stride
    /// + j % v_run] (`Views::runs`: a slice read in place).
    pub struct EulerStepParams {
        n: u32,
        step: u32,
        cfg: u32,
        v_offset: u32,
        v_run: u32,
        v_stride: u32,
    }
    /// [cos | sin] of σ[step]·scale·f over n = rows·tokens·h pairs; the first `clean`
    /// tokens of each row get t = 0.
    pub struct TimestepSinusoidParams {
        n: u32,
        step: u32,
        scale: f32,
        clean: u32,
        tokens: u32,
        h: u32,
        row_steps: u32,
    }
}

pub fn lower(cx: &mut LowerCx, node: &Node, shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> Result<()> {
    let buf = |i: usize| ins[i].buf().clone();
    match node.op {
        Op::EulerStep { step, cfg } => {
            let n: usize = node.shape.iter().product();
            let w = if cfg { buf(3) } else { cx.dummy.clone() };
            // v read in place where it is a slice (the head's action rows, joint mode's future
            // latents): its buffer is the sliced value's.
            let v = cx.views.runs(node.inputs[1], shapes[1]);
            let p = Params::of(&EulerStepParams {
                n: u(n),
                step: u(step),
                cfg: cfg.into(),
                v_offset: u(v.offset),
                v_run: u(v.run),
                v_stride: u(v.stride),
            });
            if [n, v.offset, v.run, v.stride].iter().all(|x| x.is_multiple_of(4)) {
                let binds = vec![(7, buf(0)), (8, buf(1)), (3, buf(2)), (4, w), (9, out.clone())];
                cx.push(KernelKey::new(Entry::EulerStep4), binds, p, cx.grid((n / 4).div_ceil(256)));
                return Ok(());
            }
            let binds = vec![(1, buf(0)), (2, buf(1)), (3, buf(2)), (4, w), (5, out.clone())];
            let groups = cx.grid(n.div_ceil(256));
            cx.push(KernelKey::new(Entry::EulerStep), binds, p, groups);
        }
        Op::TimestepSinusoid { step, scale, clean, row_steps } => {
            let (rows, tokens, h) = (node.shape[0], node.shape[1], shapes[1][0]);
            let n = rows * tokens * h;
            let p = Params::of(&TimestepSinusoidParams {
                n: u(n),
                step: u(step),
                scale,
                clean: u(clean),
                tokens: u(tokens),
                h: u(h),
                row_steps: row_steps.into(),
            });
            if h.is_multiple_of(4) {
                let binds = vec![(3, buf(0)), (10, buf(1)), (9, out.clone())];
                cx.push(KernelKey::new(Entry::TimestepSinusoid4), binds, p, cx.grid((n / 4).div_ceil(256)));
                return Ok(());
            }
            let binds = vec![(3, buf(0)), (6, buf(1)), (5, out.clone())];
            let groups = cx.grid(n.div_ceil(256));
            cx.push(KernelKey::new(Entry::TimestepSinusoid), binds, p, groups);
        }
        _ => unreachable!("sampler::lower called for {}", node.op.kind()),
    }
    Ok(())
}
