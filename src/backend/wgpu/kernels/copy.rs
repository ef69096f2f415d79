//! Data movement: strided copies (permute, slice, concat) and gather.

use super::linear::dtype_code;
use super::params::{axes, kernel_params, u};
use super::{Loc, LowerCx, Params};
use crate::backend::wgpu::pipelines::{Entry, KernelKey};
use crate::backend::wgpu::upload::Layout;
use crate::error::Result;
use crate::graph::builder::contiguous_strides;
use crate::graph::{Node, Op};

kernel_params! {
    /// n values of a rank ≤ 6 shape from src (strides, offset) to dst (strides, offset).
    pub struct StridedCopyParams {
        n: u32,
        rank: u32,
        src_offset: u32,
        dst_offset: u32,
        shape: [[u32; 4]; 2],
        src_strides: [[u32; 4]; 2],
        dst_strides: [[u32; 4]; 2],
    }

    /// n_ids rows of d values from table rows [row0, row0 + rows) of one chunk (`dtype_code`).
    pub struct GatherParams {
        n_ids: u32,
        d: u32,
        row0: u32,
        rows: u32,
        dtype: u32,
    }
}

/// One side of a strided copy: a buffer read or written with per-axis strides from an offset.
struct Strided<'a> {
    buf: &'a wgpu::Buffer,
    strides: &'a [usize],
    offset: usize,
}

impl<'a> Strided<'a> {
    fn new(buf: &'a wgpu::Buffer, strides: &'a [usize], offset: usize) -> Self {
        Strided { buf, strides, offset }
    }
}

/// One strided copy of `shape` elements from src to dst: in vec4s where the innermost axis is
/// contiguous on both sides and it, every other stride and both offsets are multiples of 4 (the
/// channel slices and concats of the models), else value by value. The vec4 copy is the same copy
/// counted in units of 4 values: the innermost extent, the other strides and the offsets / 4.
fn strided(cx: &mut LowerCx, shape: &[usize], src: Strided, dst: Strided) -> Result<()> {
    if shape.len() > 6 {
        crate::bail!(Unsupported, "copy of rank {} > 6", shape.len());
    }
    let (entry, unit, binds) = match in_vec4s(shape, &src, &dst) {
        true => (Entry::CopyStrided4, 4, vec![(4, src.buf.clone()), (5, dst.buf.clone())]),
        false => (Entry::CopyStrided, 1, vec![(1, src.buf.clone()), (3, dst.buf.clone())]),
    };
    let inner = shape.len().saturating_sub(1);
    let in_units = |v: &[usize]| -> Vec<usize> { v.iter().enumerate().map(|(a, &x)| if a == inner { x } else { x / unit }).collect() };
    let mut shape = shape.to_vec();
    if let Some(last) = shape.last_mut() {
        *last /= unit;
    }
    let n: usize = shape.iter().product();
    let p = Params::of(&StridedCopyParams {
        n: u(n),
        rank: u(shape.len()),
        src_offset: u(src.offset / unit),
        dst_offset: u(dst.offset / unit),
        shape: axes(&shape, 1),
        src_strides: axes(&in_units(src.strides), 0),
        dst_strides: axes(&in_units(dst.strides), 0),
    });
    let groups = cx.grid(n.div_ceil(256));
    cx.push(KernelKey::new(entry), binds, p, groups);
    Ok(())
}

/// Whether the copy can go in vec4s (`strided`).
fn in_vec4s(shape: &[usize], src: &Strided, dst: &Strided) -> bool {
    let Some(inner) = shape.len().checked_sub(1) else { return false };
    let fours = |v: &[usize]| v.iter().all(|x| x.is_multiple_of(4));
    shape[inner].is_multiple_of(4)
        && src.strides[inner] == 1
        && dst.strides[inner] == 1
        && fours(&src.strides[..inner])
        && fours(&dst.strides[..inner])
        && fours(&[src.offset, dst.offset])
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
                let p = Params::of(&GatherParams {
                    n_ids: u(n_ids),
                    d: u(d),
                    row0: u(ch.start),
                    rows: u(ch.count),
                    dtype: dtype_code(t.dtype),
                });
                let groups = cx.grid((n_ids * d).div_ceil(256));
                cx.push(KernelKey::new(Entry::Gather), vec![(1, ch.buf.clone()), (2, ins[1].buf().clone()), (3, out.clone())], p, groups);
            }
            Ok(())
        }
        Op::Permute { perm } => {
            let st = contiguous_strides(shapes[0]);
            let ss: Vec<usize> = perm.iter().map(|&p| st[p]).collect();
            let ds = contiguous_strides(&node.shape);
            strided(cx, &node.shape, Strided::new(ins[0].buf(), &ss, 0), Strided::new(out, &ds, 0))
        }
        Op::Slice { axis, start, .. } => {
            let st = contiguous_strides(shapes[0]);
            let ds = contiguous_strides(&node.shape);
            strided(cx, &node.shape, Strided::new(ins[0].buf(), &st, start * st[*axis]), Strided::new(out, &ds, 0))
        }
        Op::Concat { axis } => {
            let ds = contiguous_strides(&node.shape);
            let mut off = 0;
            for (j, s) in shapes.iter().enumerate() {
                let ss = contiguous_strides(s);
                strided(cx, s, Strided::new(ins[j].buf(), &ss, 0), Strided::new(out, &ds, off * ds[*axis]))?;
                off += s[*axis];
            }
            Ok(())
        }
        _ => unreachable!(),
    }
}
