//! Linear (one dispatch per weight chunk) and batched matmul.

use super::{Loc, LowerCx, Params};
use crate::backend::wgpu::pipelines::{Family, KernelKey};
use crate::backend::wgpu::upload::Layout;
use crate::backend::wgpu::variants::Tiling;
use crate::error::Result;
use crate::graph::{Node, Op};
use crate::tensor::DType;

pub fn dtype_code(d: DType) -> u32 {
    match d {
        DType::F16 => 1,
        DType::BF16 => 2,
        _ => 0,
    }
}

pub fn lower_linear(cx: &mut LowerCx, node: &Node, shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> Result<()> {
    let Op::Linear { bias, residual } = node.op else { unreachable!() };
    let w = match ins[1] {
        Loc::Weight(w) if w.layout == Layout::Linear => w,
        _ => crate::bail!(Unsupported, "{}: the wgpu linear needs a linear-layout weight operand (use matmul for activations)", node.name),
    };
    let (n, k) = (w.shape[0], w.shape[1]);
    let m = shapes[0].iter().product::<usize>() / k;
    let b = if bias { ins[2].buf().clone() } else { cx.dummy.clone() };
    let r = if residual { ins[ins.len() - 1].buf().clone() } else { cx.dummy.clone() };
    // The CPU-adapter kernels read x as vec4 rows, so they need K % 4 == 0; with
    // subgroups they share x loads across the subgroup (any subgroup size works,
    // sizes other than 8 take the kernel's plain path).
    let (family, entry, per_group): (Family, &'static str, (usize, usize)) = match cx.variants.tiling {
        Tiling::Naive => (Family::Linear, "linear_naive", (64, 1)),
        Tiling::Cpu if k % 4 == 0 && cx.variants.subgroups && w.dtype == DType::F32 => (Family::LinearCpuSg, "linear_sg_f32", (256, 16)),
        Tiling::Cpu if k % 4 == 0 && cx.variants.subgroups => (Family::LinearCpuSg, "linear_sg_h16", (512, 8)),
        Tiling::Cpu if k % 4 == 0 && w.dtype == DType::F32 => (Family::LinearCpu, "linear_rb_f32", (256, 4)),
        Tiling::Cpu if k % 4 == 0 => (Family::LinearCpu, "linear_rb_h16", (512, 2)),
        Tiling::Cpu => (Family::Linear, "linear_naive", (64, 1)),
        Tiling::Gpu => (Family::Linear, "linear_tiled", (64, 64)),
    };
    for ch in &w.chunks {
        let key = KernelKey::new(family, entry).with("W_DTYPE", dtype_code(w.dtype));
        let params = Params::new().u(m).u(k).u(n).u(ch.start).u(ch.count).u(ch.ldw).u(bias as usize).u(residual as usize);
        let gx = ch.count.div_ceil(per_group.0);
        let gy = m.div_ceil(per_group.1);
        if gx > cx.max_groups as usize || gy > cx.max_groups as usize {
            crate::bail!(Device, "{}: linear grid {gx}×{gy} exceeds the device's workgroup limit", node.name);
        }
        let binds = vec![(1, ins[0].buf().clone()), (2, ch.buf.clone()), (3, b.clone()), (4, r.clone()), (5, out.clone())];
        cx.push(key, binds, params, [gx as u32, gy as u32, 1]);
    }
    Ok(())
}

pub fn lower_matmul(cx: &mut LowerCx, trans_b: bool, shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> Result<()> {
    let (sa, sb) = (shapes[0], shapes[1]);
    let (batch, m, k) = (sa[0], sa[1], sa[2]);
    let n = if trans_b { sb[1] } else { sb[2] };
    let rows = batch * m;
    let (gy, gz) = if rows <= cx.max_groups as usize { (rows, 1) } else { (cx.max_groups as usize, rows.div_ceil(cx.max_groups as usize)) };
    let params = Params::new().u(batch).u(m).u(k).u(n).u(trans_b as usize);
    let binds = vec![(1, ins[0].buf().clone()), (4, ins[1].buf().clone()), (5, out.clone())];
    cx.push(KernelKey::new(Family::Linear, "matmul_naive"), binds, params, [n.div_ceil(64) as u32, gy as u32, gz as u32]);
    Ok(())
}
