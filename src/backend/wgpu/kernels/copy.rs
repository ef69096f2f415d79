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
        lanes_log2: u32,
        _pad0: u32,
        _pad1: u32,
        _pad2: u32,
    }

    /// Up to 4 contiguous parts side by side in `rows` rows of an output, in vec4s: part k in
    /// columns [ends[k-1], ends[k]) of `cols`, row y at dst_offset + y·dst_stride.
    pub struct ConcatParams {
        rows: u32,
        cols: u32,
        dst_stride: u32,
        dst_offset: u32,
        ends: [u32; 4],
        lanes_log2: u32,
        _pad0: u32,
        _pad1: u32,
        _pad2: u32,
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

/// One strided copy of `shape` elements from src to dst, over the fewest axes that describe it
/// (`collapse`). Where it is contiguous blocks (one, or rows) that the adapter copies faster
/// than a dispatch moves values, the device's copies (`LowerCx::copy_blocks`). Else a dispatch:
/// in vec4s where the innermost axis is contiguous on both sides and it, every other stride and
/// both offsets are multiples of 4 (the channel slices and concats of the models), else value by
/// value; the vec4 copy is the same copy counted in units of 4 values (the innermost extent, the
/// other strides and the offsets / 4). A vec4 copy of rank ≤ 3 puts its outer axes on the grid
/// (`copy_rows4`: no division per value); the others find each value's place by dividing its
/// index (`copy_strided`, `copy_strided4`).
fn strided(cx: &mut LowerCx, shape: &[usize], src: Strided, dst: Strided) -> Result<()> {
    let (shape, ss, ds) = collapse(shape, src.strides, dst.strides);
    let (src, dst) = (Strided::new(src.buf, &ss, src.offset), Strided::new(dst.buf, &ds, dst.offset));
    if shape.len() > 6 {
        crate::bail!(Unsupported, "copy of rank {} > 6", shape.len());
    }
    if let Some((rows, len)) = contiguous_blocks(&shape, &src, &dst) {
        let (src_stride, dst_stride) = if rows > 1 { (src.strides[0], dst.strides[0]) } else { (len, len) };
        if cx.copy_blocks(src.buf, src.offset, src_stride, dst.buf, dst.offset, dst_stride, len, rows) {
            return Ok(());
        }
    }
    let unit = if in_vec4s(&shape, &src, &dst) { 4 } else { 1 };
    let inner = shape.len() - 1;
    let in_units = |v: &[usize]| -> Vec<usize> { v.iter().enumerate().map(|(a, &x)| if a == inner { x } else { x / unit }).collect() };
    let (mut shape, mut sst, mut dst_st) = (shape.clone(), in_units(src.strides), in_units(dst.strides));
    shape[inner] /= unit;
    let n: usize = shape.iter().product();
    // copy_rows4 (vec4s, rank ≤ 3 padded to 3): a run a row (`rows4_lanes_log2`).
    let lanes_log2 = rows4_lanes_log2(shape[inner]);
    let mut rows4 = unit == 4 && shape.len() <= 3;
    while rows4 && shape.len() < 3 {
        shape.insert(0, 1);
        sst.insert(0, 0);
        dst_st.insert(0, 0);
    }
    let grid = match shape[..] {
        [z, y, x] => rows4_grid(lanes_log2, x, y, z),
        _ => [0; 3],
    };
    rows4 &= grid.iter().all(|&g| g <= cx.max_groups as usize);
    let (entry, binds, groups) = match (rows4, unit) {
        (true, _) => (Entry::CopyRows4, [(4, src.buf), (5, dst.buf)], grid.map(u)),
        (false, 4) => (Entry::CopyStrided4, [(4, src.buf), (5, dst.buf)], cx.grid(n.div_ceil(256))),
        _ => (Entry::CopyStrided, [(1, src.buf), (3, dst.buf)], cx.grid(n.div_ceil(256))),
    };
    let p = Params::of(&StridedCopyParams {
        n: u(n),
        rank: u(shape.len()),
        src_offset: u(src.offset / unit),
        dst_offset: u(dst.offset / unit),
        shape: axes(&shape, 1),
        src_strides: axes(&sst, 0),
        dst_strides: axes(&dst_st, 0),
        lanes_log2,
        ..Default::default()
    });
    let binds = binds.into_iter().map(|(b, buf)| (b, buf.clone())).collect();
    cx.push(KernelKey::new(entry), binds, p, groups);
    Ok(())
}

/// The layout of the `*_rows4` kernels (`copy_rows4`, `concat_rows4`, `rope_rows4`): a row of
/// `width` vec4s across 2^lanes_log2 lanes, the fewest that cover it up to 64, and a workgroup
/// over the 64 / lanes consecutive rows.
pub(super) fn rows4_lanes_log2(width: usize) -> u32 {
    width.next_power_of_two().trailing_zeros().min(6)
}

/// The grid of that layout over `cols` vec4s of `rows` rows, `planes` times (its z).
pub(super) fn rows4_grid(lanes_log2: u32, cols: usize, rows: usize, planes: usize) -> [usize; 3] {
    [cols.div_ceil(1 << lanes_log2), rows.div_ceil(1 << (6 - lanes_log2)), planes]
}

/// The same copy over fewer axes: size-1 axes dropped, and each axis merged into the next where
/// both sides step over it as over one longer axis (the division per axis is what costs).
fn collapse(shape: &[usize], src: &[usize], dst: &[usize]) -> (Vec<usize>, Vec<usize>, Vec<usize>) {
    let (mut sh, mut ss, mut ds): (Vec<usize>, Vec<usize>, Vec<usize>) = (vec![], vec![], vec![]);
    for a in (0..shape.len()).rev() {
        if shape[a] == 1 {
            continue;
        }
        match (sh.first(), ss.first(), ds.first()) {
            (Some(&n), Some(&s), Some(&d)) if src[a] == n * s && dst[a] == n * d => sh[0] *= shape[a],
            _ => {
                sh.insert(0, shape[a]);
                ss.insert(0, src[a]);
                ds.insert(0, dst[a]);
            }
        }
    }
    if sh.is_empty() {
        // One value (or an empty shape): a rank-1 copy of one.
        return (vec![shape.iter().product()], vec![1], vec![1]);
    }
    (sh, ss, ds)
}

/// (blocks, values each) where a collapsed copy is contiguous blocks on both sides: one block,
/// or rows whose innermost axis has stride 1 on both.
fn contiguous_blocks(shape: &[usize], src: &Strided, dst: &Strided) -> Option<(usize, usize)> {
    match shape.len() {
        1 if src.strides[0] == 1 && dst.strides[0] == 1 => Some((1, shape[0])),
        2 if src.strides[1] == 1 && dst.strides[1] == 1 => Some((shape[0], shape[1])),
        _ => None,
    }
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

/// The parts a `concat_rows4` dispatch reads at most (its source bindings).
const CONCAT_PARTS: usize = 4;

/// A concat along `axis` as one dispatch per 4 parts (`concat_rows4`): the output seen as
/// `rows` = the product of the axes before `axis`, each row the parts' rows side by side. Where
/// every part's row is whole vec4s and the grid fits; not where the adapter would copy a part
/// by the device's copies instead (`copy_blocks`: CPU adapters, large parts), which move values
/// faster than a dispatch there. False where it records nothing (a copy per part instead).
fn concat_rows4(cx: &mut LowerCx, axis: usize, shape: &[usize], shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> bool {
    let rows: usize = shape[..axis].iter().product();
    let inner: usize = shape[axis + 1..].iter().product();
    // (part, its row's vec4s), empty parts dropped.
    let parts: Vec<(usize, usize)> = shapes.iter().enumerate().map(|(j, s)| (j, s[axis] * inner)).filter(|&(_, w)| w > 0).collect();
    let total: usize = shape[axis] * inner;
    if rows == 0 || parts.is_empty() || parts.iter().any(|&(_, w)| !w.is_multiple_of(4)) {
        return false;
    }
    if cx.variants.copies && parts.iter().any(|&(_, w)| cx.worth_copying(rows * w)) {
        return false;
    }
    let widest = parts.chunks(CONCAT_PARTS).map(|c| c.iter().map(|&(_, w)| w / 4).sum::<usize>()).max().unwrap_or(0);
    let lanes_log2 = rows4_lanes_log2(widest);
    let grid = |cols: usize| rows4_grid(lanes_log2, cols, rows, 1);
    if grid(widest).iter().any(|&g| g > cx.max_groups as usize) {
        return false;
    }
    let mut col = 0; // the next part's first column of the output row, in vec4s
    for chunk in parts.chunks(CONCAT_PARTS) {
        let mut ends = [0u32; CONCAT_PARTS];
        let mut binds = vec![(5, out.clone())];
        let mut end = 0;
        // Part 0 at SRC4's binding 4, parts 1..3 at 6..8; a missing part ends where the last does.
        for (k, e) in ends.iter_mut().enumerate() {
            let bind = if k == 0 { 4 } else { 5 + k as u32 };
            match chunk.get(k) {
                Some(&(j, w)) => {
                    end += w / 4;
                    binds.push((bind, ins[j].buf().clone()));
                }
                None => binds.push((bind, cx.dummy.clone())),
            }
            *e = u(end);
        }
        let p = Params::of(&ConcatParams {
            rows: u(rows),
            cols: u(end),
            dst_stride: u(total / 4),
            dst_offset: u(col),
            ends,
            lanes_log2,
            ..Default::default()
        });
        cx.push(KernelKey::new(Entry::ConcatRows4), binds, p, grid(end).map(u));
        col += end;
    }
    true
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
            // The input where it lies: a buffer of its own, or a view in its root's (`views.rs`).
            let (offset, st) = match cx.views.strided(node.inputs[0]) {
                Some((offset, st)) => (offset, st.to_vec()),
                None => (0, contiguous_strides(shapes[0])),
            };
            let ds = contiguous_strides(&node.shape);
            strided(cx, &node.shape, Strided::new(ins[0].buf(), &st, offset + start * st[*axis]), Strided::new(out, &ds, 0))
        }
        Op::Concat { axis } => {
            if concat_rows4(cx, *axis, &node.shape, shapes, ins, out) {
                return Ok(());
            }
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
