//! Flat elementwise ops.

use super::params::{axes, kernel_params, u};
use super::{Loc, LowerCx, Params};
use crate::backend::wgpu::pipelines::{Entry, KernelKey};
use crate::error::Result;
use crate::graph::{Binary, Node, Op, Unary};

kernel_params! {
    /// `unary` and `glu` over n values; op is `unary_code`.
    pub struct UnaryParams {
        n: u32,
        op: u32,
    }

    /// a · mul + add over n values.
    pub struct AffineParams {
        n: u32,
        mul: f32,
        add: f32,
    }

    /// Broadcast binary of rank ≤ 6 (op 0 add, 1 sub, 2 mul, 3 div): the out
    /// shape, and each operand's element offset and strides per axis (views read in place).
    pub struct BinaryParams {
        n: u32,
        op: u32,
        rank: u32,
        a_offset: u32,
        shape: [[u32; 4]; 2],
        a_strides: [[u32; 4]; 2],
        b_strides: [[u32; 4]; 2],
        b_offset: u32,
        _pad0: u32,
        _pad1: u32,
        _pad2: u32,
    }

    /// x + g ⊙ y over x [B, len, d], g read at an offset by batch/row strides (`Views::row`).
    pub struct GatedResidualParams {
        n: u32,
        len: u32,
        d: u32,
        gate_stride_b: u32,
        gate_stride_r: u32,
        /// Element offset of g in its buffer (a row view).
        gate_offset: u32,
    }
}

pub fn unary_code(op: Unary) -> u32 {
    match op {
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
        Op::Unary(op) => (Entry::Unary, Params::of(&UnaryParams { n: u(n), op: unary_code(*op) }), vec![(1, a), (3, o)]),
        Op::Glu(op) => {
            (Entry::Glu, Params::of(&UnaryParams { n: u(n), op: unary_code(*op) }), vec![(1, a), (2, ins[1].buf().clone()), (3, o)])
        }
        Op::Affine { mul, add } => (Entry::Affine, Params::of(&AffineParams { n: u(n), mul: *mul, add: *add }), vec![(1, a), (3, o)]),
        Op::Binary(b) => {
            let rank = node.shape.len();
            if rank > 6 {
                crate::bail!(Unsupported, "{}: broadcast binary of rank {rank} > 6", node.name);
            }
            let op = match b {
                Binary::Add => 0,
                Binary::Sub => 1,
                Binary::Mul => 2,
                Binary::Div => 3,
            };
            let (a_offset, a_strides) = cx.views.broadcast(node.inputs[0], shapes[0], &node.shape);
            let (b_offset, b_strides) = cx.views.broadcast(node.inputs[1], shapes[1], &node.shape);
            let p = BinaryParams {
                n: u(n),
                op,
                rank: u(rank),
                a_offset: u(a_offset),
                shape: axes(&node.shape, 1),
                a_strides: axes(&a_strides, 0),
                b_strides: axes(&b_strides, 0),
                b_offset: u(b_offset),
                ..Default::default()
            };
            (Entry::Binary, Params::of(&p), vec![(1, a), (2, ins[1].buf().clone()), (3, o)])
        }
        Op::GatedResidual => {
            let xs = shapes[0];
            let g = cx.views.row(node.inputs[1], shapes[1]);
            let p = GatedResidualParams {
                n: u(n),
                len: u(xs[1]),
                d: u(xs[2]),
                gate_stride_b: u(g.stride_b),
                gate_stride_r: u(g.stride_r),
                gate_offset: u(g.offset),
            };
            (Entry::GatedResidual, Params::of(&p), vec![(1, a), (4, ins[1].buf().clone()), (2, ins[2].buf().clone()), (3, o)])
        }
        _ => unreachable!(),
    };
    cx.push(KernelKey::new(entry), binds, params, groups);
    Ok(())
}
