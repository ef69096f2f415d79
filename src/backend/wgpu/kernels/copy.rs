//! Data movement: strided copies (permute, slice, concat) and gather.

use super::linear::dtype_code;
use super::{Loc, LowerCx, Params};
use crate::backend::wgpu::pipelines::{Family, KernelKey};
use crate::backend::wgpu::upload::Layout;
use crate::error::Result;
use crate::graph::builder::contiguous_strides;
use crate::graph::{Node, Op};

/// One strided copy: `shape` elements from src (strides, offset) to dst (strides, offset).
fn strided(
    cx: &mut LowerCx,
    src: &wgpu::Buffer,
    dst: &wgpu::Buffer,
    shape: &[usize],
    ss: &[usize],
    so: usize,
    ds: &[usize],
    dof: usize,
) -> Result<()> {
    if shape.len() > 6 {
        crate::bail!(Unsupported, "copy of rank {} > 6", shape.len());
    }
    let n: usize = shape.iter().product();
    let mut p = Params::new().u(n).u(shape.len());
    for i in 0..6 {
        p = p.u(*shape.get(i).unwrap_or(&1));
    }
    for i in 0..6 {
        p = p.u(*ss.get(i).unwrap_or(&0));
    }
    p = p.u(so);
    for i in 0..6 {
        p = p.u(*ds.get(i).unwrap_or(&0));
    }
    p = p.u(dof);
    let groups = cx.grid(n.div_ceil(256));
    cx.push(KernelKey::new(Family::Copy, "copy_strided"), vec![(1, src.clone()), (3, dst.clone())], p, groups);
    Ok(())
}

pub fn lower(cx: &mut LowerCx, node: &Node, shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> Result<()> {
    match &node.op {
        Op::Gather => {
            let t = match ins[0] {
                Loc::Weight(t) if t.layout != Layout::Linear => t,
                _ => crate::bail!(Unsupported, "{}: gather reads a weight table", node.name),
            };
            let n_ids: usize = shapes[1].iter().product();
            let d = t.shape[1];
            for ch in &t.chunks {
                let p = Params::new().u(n_ids).u(d).u(ch.start).u(ch.count).u(dtype_code(t.dtype) as usize);
                let groups = cx.grid((n_ids * d).div_ceil(256));
                cx.push(
                    KernelKey::new(Family::Copy, "gather"),
                    vec![(1, ch.buf.clone()), (2, ins[1].buf().clone()), (3, out.clone())],
                    p,
                    groups,
                );
            }
            Ok(())
        }
        Op::Permute { perm } => {
            let st = contiguous_strides(shapes[0]);
            let ss: Vec<usize> = perm.iter().map(|&p| st[p]).collect();
            strided(cx, ins[0].buf(), out, &node.shape, &ss, 0, &contiguous_strides(&node.shape), 0)
        }
        Op::Slice { axis, start, .. } => {
            let st = contiguous_strides(shapes[0]);
            strided(cx, ins[0].buf(), out, &node.shape, &st, start * st[*axis], &contiguous_strides(&node.shape), 0)
        }
        Op::Concat { axis } => {
            let ds = contiguous_strides(&node.shape);
            let mut off = 0;
            for (j, s) in shapes.iter().enumerate() {
                strided(cx, ins[j].buf(), out, s, &contiguous_strides(s), 0, &ds, off * ds[*axis])?;
                off += s[*axis];
            }
            Ok(())
        }
        _ => unreachable!(),
    }
}
