//! Row reductions: RMSNorm, LayerNorm, softmax, fused AdaLN modulate.

use super::params::{kernel_params, u};
use super::{Loc, LowerCx, Params, OPERAND_SLOT};
use crate::backend::wgpu::pipelines::{Entry, KernelKey};
use crate::backend::wgpu::variants::Tiling;
use crate::error::Result;
use crate::graph::{Node, NormKind, Op, RopePairing};

kernel_params! {
    /// RMSNorm over rows of `group` values, scaled by w (or 1 + w where
    /// plus_one) where affine; flags are 0 or 1.
    pub struct RmsNormParams {
        rows: u32,
        group: u32,
        eps: f32,
        plus_one: u32,
        affine: u32,
        /// A folded rope (`epilogue.rs`, the `NORM_ROPE` constant): `RopeParams`'
        /// head_dim, n_heads·head_dim, len, rot_offset, half_rot and batched; zeros without one.
        rope_head_dim: u32,
        rope_row: u32,
        rope_len: u32,
        rope_offset: u32,
        rope_half: u32,
        rope_batched: u32,
        /// Row r of x starts at x_offset + (r / x_per)·x_stride + (r % x_per)·x_inner: a view
        /// read in place (`views.rs`, `Views::norm_rows`), else 0, group, 1 and 0.
        x_offset: u32,
        x_stride: u32,
        x_per: u32,
        x_inner: u32,
        /// Rows of w (w holds w_rows·group values): row r is scaled by w's row r % w_rows.
        w_rows: u32,
        /// A folded GLU's a: output index e's value at glu_offset + (e / glu_row)·glu_stride +
        /// e % glu_row (a view read in place, `Views::rows`; plain: 0, n, n).
        glu_offset: u32,
        glu_stride: u32,
        glu_row: u32,
    }

    pub struct LayerNormParams {
        rows: u32,
        d: u32,
        eps: f32,
        affine: u32,
    }

    pub struct SoftmaxParams {
        rows: u32,
        d: u32,
    }

    /// AdaLN modulate norm(x)(1 + scale) + shift over x [batch, len, d]; scale
    /// and shift at an offset, by batch/row strides (`Views::row`); norm_kind 0 RMSNorm,
    /// 1 LayerNorm.
    pub struct ModulateParams {
        batch: u32,
        len: u32,
        d: u32,
        eps: f32,
        norm_kind: u32,
        scale_stride_b: u32,
        scale_stride_r: u32,
        shift_stride_b: u32,
        shift_stride_r: u32,
        /// Element offsets of scale and shift in their buffers (row views).
        scale_offset: u32,
        shift_offset: u32,
    }
}

/// The `LowerCx::packed_textures` slot of the row kernels' texture input.
const ROW_INPUT_SLOT: u8 = 6;

/// Workgroups of the subgroup-per-row kernels (shaders/norm_sg.wgsl, workgroups of 64
/// invocations, one row a subgroup of `lanes`) for `rows` rows.
fn sg_row_groups(cx: &LowerCx, rows: usize, lanes: u32) -> [u32; 3] {
    cx.grid(rows.div_ceil(64 / lanes as usize))
}

pub fn lower(cx: &mut LowerCx, node: &Node, shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> Result<()> {
    let x = ins[0].buf().clone();
    let d = *shapes[0].last().unwrap();
    let n: usize = shapes[0].iter().product();
    let dummy = cx.dummy.clone();
    // (workgroup-per-row entry, invocation-per-row entry)
    let ((wg, row), params, rows, binds) = match &node.op {
        Op::RmsNorm { eps, plus_one, group, affine } => {
            let w = if *affine { ins[1].buf().clone() } else { dummy.clone() };
            let w_rows = if *affine { shapes[1].iter().product::<usize>() / group } else { 1 };
            let rows = n / group;
            let at = cx.views.norm_rows(node.inputs[0], *group);
            let plain = (at.offset, at.stride, at.per) == (0, *group, 1);
            // A folded GLU's a, as rows of its last axis (at a stride where it is a view).
            let (glu_offset, glu_stride, glu_row) = match cx.epilogues.glu(cx.current) {
                Some(gl) => {
                    let row = *cx.graph.nodes[gl.a].shape.last().unwrap_or(&1);
                    let (o, st) = cx.views.rows(gl.a, row);
                    (o, st, row)
                }
                None => (0, n, n),
            };
            let mut p = RmsNormParams {
                rows: u(rows),
                group: u(*group),
                eps: *eps,
                plus_one: (*plus_one).into(),
                affine: (*affine).into(),
                x_offset: u(at.offset),
                x_stride: u(at.stride),
                x_per: u(at.per),
                x_inner: u(at.inner),
                w_rows: u(w_rows),
                glu_offset: u(glu_offset),
                glu_stride: u(glu_stride),
                glu_row: u(glu_row),
                ..Default::default()
            };
            // A folded rope reads its cos/sin tables at bindings 15 and 16 (the stand-in without).
            let (cos, sin) = match cx.epilogues.rope(cx.current) {
                Some(r) => {
                    let cs = &cx.graph.nodes[r.cos].shape;
                    p.rope_head_dim = u(r.cfg.head_dim);
                    p.rope_row = u(r.cfg.n_heads * r.cfg.head_dim);
                    p.rope_len = u(shapes[0][1]);
                    p.rope_offset = u(r.cfg.rot_offset);
                    p.rope_half = u(r.cfg.rot_dims / 2);
                    p.rope_batched = (cs[0] > 1).into();
                    (cx.loc(r.cos).buf().clone(), cx.loc(r.sin).buf().clone())
                }
                None => (dummy.clone(), dummy.clone()),
            };
            let tables = [(15, cos), (16, sin)];
            // A folded GLU reads its a at binding 17 (18 as vec4s; the stand-in without).
            let glu_a = cx.glu_a();
            // CPU adapters with subgroups of LANES = 8 or 16: a subgroup per row, vec4 loads; x
            // and w from textures where x's rows can be copied into one (ROW_TEX = 1), else from
            // their buffers (the other pair of bindings gets stand-ins). A view's rows are read
            // from its buffer, in vec4s where its offset and stride allow.
            let vec4s = [*group, at.offset, at.stride, at.inner, glu_offset, glu_stride, glu_row].iter().all(|v| v.is_multiple_of(4));
            if let Some(lanes) = cx.cpu_lanes().filter(|_| vec4s) {
                let packed = if plain { row_texture(cx, x.clone(), *group, rows) } else { None };
                let (x4, w4, xt, wt, tex) = match packed {
                    Some(xt) => {
                        let wt = match affine {
                            true => cx.operand_texture(node.inputs[1], w, *group, group / 4, w_rows, OPERAND_SLOT),
                            false => xt.clone(),
                        };
                        (dummy.clone(), dummy, xt, wt, 1)
                    }
                    None => {
                        let stand_in = cx.x_texture(1, 1).view.clone();
                        (x, w, stand_in.clone(), stand_in, 0)
                    }
                };
                let key = with_epilogue(cx, KernelKey::new(Entry::RmsSg4).subgroups(true)).with("ROW_TEX", tex).with("LANES", lanes);
                let binds = [vec![(7, x4), (8, w4), (9, out.clone()), (18, glu_a)], tables.to_vec()].concat();
                cx.push_tex(key, binds, vec![(10, xt), (11, wt)], Params::of(&p), sg_row_groups(cx, rows, lanes));
                return Ok(());
            }
            (
                (Entry::RmsWg, Entry::RmsRow),
                Params::of(&p),
                rows,
                [vec![(1, x), (2, w), (3, out.clone()), (17, glu_a)], tables.to_vec()].concat(),
            )
        }
        Op::LayerNorm { eps, affine } => {
            let (w, b) = if *affine { (ins[1].buf().clone(), ins[2].buf().clone()) } else { (dummy.clone(), dummy) };
            let rows = n / d;
            let p = LayerNormParams { rows: u(rows), d: u(d), eps: *eps, affine: (*affine).into() };
            // CPU adapters with subgroups: a subgroup per row (ln_sg4_tex), where x's rows can be
            // copied into a texture.
            if let Some((lanes, xt)) = cx.cpu_lanes().and_then(|lanes| Some((lanes, row_texture(cx, x.clone(), d, rows)?))) {
                let (wt, bt) = match affine {
                    true => (
                        cx.operand_texture(node.inputs[1], w, d, d / 4, 1, OPERAND_SLOT),
                        cx.operand_texture(node.inputs[2], b, d, d / 4, 1, OPERAND_SLOT + 1),
                    ),
                    false => (xt.clone(), xt.clone()),
                };
                let key = KernelKey::new(Entry::LnSg4Tex).subgroups(true).with("ROW_LN", 1).with("LANES", lanes);
                let textures = vec![(10, xt), (11, wt), (14, bt)];
                let groups = sg_row_groups(cx, rows, lanes);
                cx.push_tex(key, vec![(9, out.clone()), (7, cx.dummy.clone())], textures, Params::of(&p), groups);
                return Ok(());
            }
            ((Entry::LnWg, Entry::LnRow), Params::of(&p), rows, vec![(1, x), (2, w), (4, b), (3, out.clone())])
        }
        Op::Softmax => {
            let rows = n / d;
            let p = SoftmaxParams { rows: u(rows), d: u(d) };
            ((Entry::SoftmaxWg, Entry::SoftmaxRow), Params::of(&p), rows, vec![(1, x), (3, out.clone())])
        }
        Op::Modulate { norm, eps } => {
            let xs = shapes[0];
            let sc = cx.views.row(node.inputs[1], shapes[1]);
            let sh = cx.views.row(node.inputs[2], shapes[2]);
            let norm_kind = match norm {
                NormKind::Rms => 0,
                NormKind::Layer => 1,
            };
            let p = ModulateParams {
                batch: u(xs[0]),
                len: u(xs[1]),
                d: u(xs[2]),
                eps: *eps,
                norm_kind,
                scale_stride_b: u(sc.stride_b),
                scale_stride_r: u(sc.stride_r),
                shift_stride_b: u(sh.stride_b),
                shift_stride_r: u(sh.stride_r),
                scale_offset: u(sc.offset),
                shift_offset: u(sh.offset),
            };
            let rows = xs[0] * xs[1];
            let vec4s = [sc.offset, sc.stride_b, sc.stride_r, sh.offset, sh.stride_b, sh.stride_r].iter().all(|v| v % 4 == 0);
            // CPU adapters with subgroups of LANES = 8 or 16: a subgroup per row, x from a copied
            // texture where that is worth it, else from its buffer (ROW_TEX = 0; a 1 × 1 stand-in
            // texture).
            if let Some(lanes) = cx.cpu_lanes().filter(|_| vec4s && xs[2].is_multiple_of(4)) {
                let key = KernelKey::new(Entry::ModulateSg4).subgroups(true).with("ROW_LN", norm_kind).with("LANES", lanes);
                let (xt, x4, tex) = match row_texture(cx, x.clone(), xs[2], rows) {
                    Some(xt) => (xt, dummy.clone(), 1),
                    None => (cx.x_texture(1, 1).view.clone(), x.clone(), 0),
                };
                let binds = vec![(7, x4), (12, ins[1].buf().clone()), (13, ins[2].buf().clone()), (9, out.clone())];
                cx.push_tex(key.with("ROW_TEX", tex), binds, vec![(10, xt)], Params::of(&p), sg_row_groups(cx, rows, lanes));
                return Ok(());
            }
            let binds = vec![(1, x), (5, ins[1].buf().clone()), (6, ins[2].buf().clone()), (3, out.clone())];
            ((Entry::ModulateWg, Entry::ModulateRow), Params::of(&p), rows, binds)
        }
        _ => unreachable!(),
    };
    let (key, groups) = match cx.variants.tiling {
        Tiling::Gpu => (KernelKey::new(wg).subgroups(cx.variants.use_subgroups()), cx.grid(rows)),
        Tiling::Cpu | Tiling::Naive => (KernelKey::new(row), cx.grid(rows.div_ceil(64))),
    };
    cx.push(with_epilogue(cx, key), binds, params, groups);
    Ok(())
}

/// On CPU adapters with the subgroup-per-row kernels (subgroups of 8 or 16, `LowerCx::cpu_lanes`),
/// x [rows, d] copied into the row kernels' texture, where its rows can be
/// (`LowerCx::copies_rows`), it is worth it (`LowerCx::worth_copying`) and it fits; None elsewhere.
fn row_texture(cx: &mut LowerCx, x: wgpu::Buffer, d: usize, rows: usize) -> Option<wgpu::TextureView> {
    let fits = cx.cpu_lanes().is_some() && cx.copies_rows(d, d / 4) && cx.worth_copying(rows * d) && cx.fits_packed_texture(d / 4, rows);
    fits.then(|| cx.pack_texture(x, d, d / 4, rows, ROW_INPUT_SLOT))
}

/// The norm's fused epilogue (`epilogue.rs`) as pipeline constants, set only where there is one
/// (only RMSNorm takes one): an activation (`NORM_ACT`), a GLU (`NORM_GLU`) or a rope
/// (`NORM_ROPE`: 1 interleaved, 2 rotate-half).
fn with_epilogue(cx: &LowerCx, key: KernelKey) -> KernelKey {
    let rope = match cx.epilogues.rope(cx.current).map(|r| r.cfg.pairing) {
        Some(RopePairing::Interleaved) => 1,
        Some(RopePairing::Half) => 2,
        None => 0,
    };
    key.with_set("NORM_ACT", cx.epilogues.act_param(cx.current))
        .with_set("NORM_GLU", cx.epilogues.glu_param(cx.current))
        .with_set("NORM_ROPE", rope)
}
