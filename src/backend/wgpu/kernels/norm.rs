//! Row reductions: RMSNorm, LayerNorm, softmax, fused AdaLN modulate.

use super::{Loc, LowerCx, Params};
use crate::backend::wgpu::pipelines::{Family, KernelKey};
use crate::backend::wgpu::variants::Tiling;
use crate::error::Result;
use crate::graph::{Node, NormKind, Op};

/// Strides (batch, row) of a [B|1, R|1, D] operand; 0 where broadcast.
pub fn row_strides(s: &[usize]) -> (usize, usize) {
    let (b, r, d) = (s[0], s[1], s[2]);
    (if b == 1 { 0 } else { r * d }, if r == 1 { 0 } else { d })
}

pub fn lower(cx: &mut LowerCx, node: &Node, shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> Result<()> {
    let x = ins[0].buf().clone();
    let d = *shapes[0].last().unwrap();
    let n: usize = shapes[0].iter().product();
    let dummy = cx.dummy.clone();
    let (name, params, rows, binds): (&str, Params, usize, Vec<(u32, wgpu::Buffer)>) = match &node.op {
        Op::RmsNorm { eps, plus_one, group, affine } => {
            let w = if *affine { ins[1].buf().clone() } else { dummy };
            let rows = n / group;
            (
                "rms",
                Params::new().u(rows).u(*group).f(*eps).u(*plus_one as usize).u(*affine as usize),
                rows,
                vec![(1, x), (2, w), (3, out.clone())],
            )
        }
        Op::LayerNorm { eps, affine } => {
            let (w, b) = if *affine { (ins[1].buf().clone(), ins[2].buf().clone()) } else { (dummy.clone(), dummy) };
            let rows = n / d;
            ("ln", Params::new().u(rows).u(d).f(*eps).u(*affine as usize), rows, vec![(1, x), (2, w), (4, b), (3, out.clone())])
        }
        Op::Softmax => {
            let rows = n / d;
            ("softmax", Params::new().u(rows).u(d), rows, vec![(1, x), (3, out.clone())])
        }
        Op::Modulate { norm, eps } => {
            let xs = shapes[0];
            let (sb, sr) = row_strides(shapes[1]);
            let (hb, hr) = row_strides(shapes[2]);
            let kind = match norm {
                NormKind::Rms => 0,
                NormKind::Layer => 1,
            };
            let p = Params::new().u(xs[0]).u(xs[1]).u(xs[2]).f(*eps).u(kind).u(sb).u(sr).u(hb).u(hr);
            let binds = vec![(1, x), (5, ins[1].buf().clone()), (6, ins[2].buf().clone()), (3, out.clone())];
            ("modulate", p, xs[0] * xs[1], binds)
        }
        _ => unreachable!(),
    };
    let (key, groups) = match cx.variants.tiling {
        Tiling::Gpu => {
            let entry = match name {
                "rms" => "rms_wg",
                "ln" => "ln_wg",
                "softmax" => "softmax_wg",
                _ => "modulate_wg",
            };
            (KernelKey::new(Family::Norm, entry).subgroups(cx.variants.use_subgroups()), cx.grid(rows))
        }
        Tiling::Cpu | Tiling::Naive => {
            let entry = match name {
                "rms" => "rms_row",
                "ln" => "ln_row",
                "softmax" => "softmax_row",
                _ => "modulate_row",
            };
            (KernelKey::new(Family::Norm, entry), cx.grid(rows.div_ceil(64)))
        }
    };
    cx.push(key, binds, params, groups);
    Ok(())
}
