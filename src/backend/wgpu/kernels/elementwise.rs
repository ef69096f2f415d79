//! Flat elementwise ops.

use super::norm::row_strides;
use super::{Loc, LowerCx, Params};
use crate::backend::wgpu::pipelines::{Family, KernelKey};
use crate::error::Result;
use crate::graph::builder::broadcast_strides;
use crate::graph::{Binary, Node, Op, Unary};

pub fn unary_code(u: Unary) -> usize {
    match u {
        Unary::Silu => 0,
        Unary::GeluTanh => 1,
        Unary::GeluErf => 2,
        Unary::Sigmoid => 3,
        Unary::Exp => 4,
        Unary::Softplus => 5,
        Unary::Relu => 6,
        Unary::Neg => 7,
    }
}

pub fn lower(cx: &mut LowerCx, node: &Node, shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> Result<()> {
    let n: usize = node.shape.iter().product();
    let groups = cx.grid(n.div_ceil(256));
    let a = ins[0].buf().clone();
    let o = out.clone();
    let (entry, params, binds) = match &node.op {
        Op::Unary(u) => ("unary", Params::new().u(n).u(unary_code(*u)), vec![(1, a), (3, o)]),
        Op::Glu(u) => ("glu", Params::new().u(n).u(unary_code(*u)), vec![(1, a), (2, ins[1].buf().clone()), (3, o)]),
        Op::Affine { mul, add } => ("affine", Params::new().u(n).f(*mul).f(*add), vec![(1, a), (3, o)]),
        Op::Binary(b) => {
            let rank = node.shape.len();
            if rank > 6 {
                crate::bail!(Unsupported, "{}: broadcast binary of rank {rank} > 6", node.name);
            }
            let code = match b {
                Binary::Add => 0,
                Binary::Sub => 1,
                Binary::Mul => 2,
                Binary::Div => 3,
            };
            let sa = broadcast_strides(shapes[0], &node.shape);
            let sb = broadcast_strides(shapes[1], &node.shape);
            let mut p = Params::new().u(n).u(code).u(rank);
            for i in 0..6 {
                p = p.u(*node.shape.get(i).unwrap_or(&1));
            }
            for i in 0..6 {
                p = p.u(*sa.get(i).unwrap_or(&0));
            }
            for i in 0..6 {
                p = p.u(*sb.get(i).unwrap_or(&0));
            }
            ("binary", p, vec![(1, a), (2, ins[1].buf().clone()), (3, o)])
        }
        Op::GatedResidual => {
            let xs = shapes[0];
            let (gb, gr) = row_strides(shapes[1]);
            let p = Params::new().u(n).u(xs[1]).u(xs[2]).u(gb).u(gr);
            ("gated_residual", p, vec![(1, a), (4, ins[1].buf().clone()), (2, ins[2].buf().clone()), (3, o)])
        }
        _ => unreachable!(),
    };
    cx.push(KernelKey::new(Family::Elementwise, entry), binds, params, groups);
    Ok(())
}
