//! Linear (one dispatch per weight chunk) and batched matmul.

use super::params::{kernel_params, u};
use super::{Loc, LowerCx, Params};
use crate::backend::wgpu::device::Gpu;
use crate::backend::wgpu::glu_pair::PairFold;
use crate::backend::wgpu::pipelines::{Entry, KernelKey};
use crate::backend::wgpu::prologue::Scale;
use crate::backend::wgpu::upload::{self, GpuWeight, Layout};
use crate::backend::wgpu::variants::{Tiling, Variants};
use crate::error::Result;
use crate::graph::{Graph, Node, NormKind, Op};
use crate::tensor::DType;

kernel_params! {
    /// The buffer linears (`shaders/linear_params.wgsl`): y [m, n] (+ bias)
    /// (+ residual) from x [m, k] and a [k, ldw] weight chunk that writes
    /// columns [n0, n0 + nc) of y. Flags are 0 or 1.
    pub struct LinearParams {
        m: u32,
        k: u32,
        n: u32,
        n0: u32,
        nc: u32,
        ldw: u32,
        has_bias: u32,
        has_res: u32,
        /// The gate of a fused gated residual (`EPI_GATE`, `epilogue.rs`), read at gate_offset
        /// by (batch, row) strides over rows of gate_len.
        gate_len: u32,
        gate_stride_b: u32,
        gate_stride_r: u32,
        gate_offset: u32,
        /// A folded modulate (`PRO_MOD`, `prologue.rs`; `linear_tiled` alone): rows of mod_len
        /// a batch, its epsilon, and where scale and shift lie (offset, batch and row strides).
        mod_len: u32,
        mod_eps: f32,
        scale_offset: u32,
        scale_stride_b: u32,
        scale_stride_r: u32,
        shift_offset: u32,
        shift_stride_b: u32,
        shift_stride_r: u32,
        /// A folded concat (`EPI_CAT`, `epilogue.rs`'s `ConcatFold`; `linear_tiled` alone): y's
        /// rows a batch, the other part's rows a batch, and its rows in all.
        cat_rows: u32,
        cat_lead: u32,
        cat_other_rows: u32,
        /// A folded Euler step (`EPI_EULER`, `epilogue.rs`'s `EulerFold`; `linear_tiled` alone):
        /// its step, and where v's values lie in y (`Views::runs`).
        euler_step: u32,
        euler_offset: u32,
        euler_run: u32,
        euler_stride: u32,
    }

    /// The texture linears and `pack_x` (`shaders/linear_cpu_tex.wgsl`): as
    /// `LinearParams`, with x packed into a k4p × mp texture of texels.
    pub struct LinearTexParams {
        m: u32,
        k: u32,
        n: u32,
        n0: u32,
        nc: u32,
        k4p: u32,
        has_bias: u32,
        has_res: u32,
        mp: u32,
        /// The row of y that row 0 of x's texture writes (conv3d output chunks).
        row0: u32,
        /// As in `LinearParams`.
        gate_len: u32,
        gate_stride_b: u32,
        gate_stride_r: u32,
        gate_offset: u32,
        /// log2 of the lanes per row group (set by `push_weight_textures`).
        ql_log2: u32,
        /// `XIn::Conv` (implicit GEMM): the conv3d's input [cv_f, cv_h, cv_w, 4·cv_c4] (its
        /// im2col rows are k = taps·4·cv_c4 values), the output's cv_ho × cv_wo pixels a frame,
        /// the kernel's cv_kh × cv_kw taps a frame, its strides and front/top/left pads.
        cv_f: u32,
        cv_h: u32,
        cv_w: u32,
        cv_c4: u32,
        cv_ho: u32,
        cv_wo: u32,
        cv_kh: u32,
        cv_kw: u32,
        cv_st: u32,
        cv_sh: u32,
        cv_sw: u32,
        cv_pt: u32,
        cv_ph: u32,
        cv_pw: u32,
    }

    /// Batched matmul C[b] [m, n] = A[b] [m, k] × B[b] ([k, n], or [n, k] when trans_b).
    pub struct MatmulParams {
        batch: u32,
        m: u32,
        k: u32,
        n: u32,
        trans_b: u32,
    }
}

pub fn dtype_code(d: DType) -> u32 {
    match d {
        DType::F16 => 1,
        DType::BF16 => 2,
        _ => 0,
    }
}

/// One row block of the CPU-adapter linears (shaders/gen/linear_cpu.py): its entry, the rows of
/// x one invocation computes, the cost of one multiply-add of a row (ns) and a fixed cost per
/// dispatch (µs). Bigger blocks load each weight once for more rows (loads dominate on llvmpipe)
/// but compute the padding rows of the last block too, and their larger code costs more to
/// launch.
struct RowBlock {
    entry: Entry,
    rows: usize,
    mac_ns: f64,
    fixed_us: f64,
}

impl RowBlock {
    /// Whether m rows in blocks of this one stay within `rows_there` rows of x (the last block's
    /// padding rows included).
    fn fits(&self, m: usize, rows_there: usize) -> bool {
        m.div_ceil(self.rows) * self.rows <= rows_there
    }
}

const fn block(entry: Entry, rows: usize, mac_ns: f64, fixed_us: f64) -> RowBlock {
    RowBlock { entry, rows, mac_ns, fixed_us }
}

/// Row blocks of `shaders/linear_cpu_sg.wgsl`. Relative costs per row measured at 256×2048×6144
/// f32 (CPU-seconds: R = 32 0.6-0.7, R = 16 1.0-1.2), the small blocks estimated from loads per
/// FMA; no fixed costs measured (the texture linears replaced these where they run), so only the
/// ratios matter.
const CPU_SG_F32: [RowBlock; 4] = [
    block(Entry::LinearSgF32R1, 1, 10.0, 0.0),
    block(Entry::LinearSgF32R4, 4, 3.0, 0.0),
    block(Entry::LinearSgF32R16, 16, 1.1, 0.0),
    block(Entry::LinearSgF32R32, 32, 0.65, 0.0),
];
const CPU_SG_H16: [RowBlock; 3] =
    [block(Entry::LinearSgH16R1, 1, 10.0, 0.0), block(Entry::LinearSgH16R4, 4, 3.0, 0.0), block(Entry::LinearSgH16R16, 16, 1.0, 0.0)];

/// Row blocks of `shaders/linear_cpu_tex.wgsl` (same generator), from device times on lavapipe
/// (2 cores, 2026-12-24 afternoon, the median of 9 alternating rounds of one process:
/// `SGWAM_BENCH_ROW_BLOCKS`, in benches/results/lavapipe-2026-12-24c/row_blocks_sweep.txt). The
/// cost of a multiply-add comes from 256×2048×6144 (the padding rows counted); the fixed cost from
/// a 9×64×8 linear, whose work is nothing, less the launch floor (a 64-value SiLU): the bigger
/// blocks' code costs up to 136 µs a dispatch before any work. So few rows take small blocks, and
/// many rows the big ones.
///
/// 16-bit weights (8 columns a lane): 256×2048×6144 took 109 ms at R = 16, 111 at 12, 119 at 8,
/// 144 at 4, 178 at 2 and 239 at 1; 9×64×8 0.171, 0.143, 0.110, 0.078, 0.061 and 0.053 ms against
/// the floor's 0.035. The action expert's 9×1024×4096 takes R = 12 (1.88 ms; 2.44-2.98 at the
/// others), 64×2048×6144 R = 16 (27.3 ms, 30.0 at 8), 1×1024×4096 R = 1 (0.41 ms, 1.82 at 12).
/// R = 15 (session 16, a faster hour: row_blocks_sweep_s16.txt in lavapipe-2026-12-24d) is for
/// row counts that 12 and 16 pad: 90×2048×6144 (the full-size planner's text) took 35.3 ms at 15,
/// 38.5 at 12 and 37.2 at 16; 256 rows stay at 16 (95.8 ms, 102.8 at 15). Its cost per
/// multiply-add lies between theirs there; its fixed cost between theirs at 9×64×8.
const CPU_TEX_H16: [RowBlock; 7] = [
    block(Entry::LinearTexH16R1, 1, 0.0741, 18.0),
    block(Entry::LinearTexH16R2, 2, 0.0554, 26.0),
    block(Entry::LinearTexH16R4, 4, 0.0448, 43.0),
    block(Entry::LinearTexH16R8, 8, 0.0369, 75.0),
    block(Entry::LinearTexH16R12, 12, 0.0334, 108.0),
    block(Entry::LinearTexH16R15, 15, 0.0330, 125.0),
    block(Entry::LinearTexH16R16, 16, 0.0337, 136.0),
];
/// The same blocks with 16 lanes (llvmpipe with 512-bit vectors; a Zen 5 VM, session 17, with
/// other builds running: lavapipe-2026-12-24e/row_blocks_sweep_lanes16.txt, before the row-major
/// blocks went to halves of 8 lanes, which timed the same within that noise). 16-bit weights: 256×2048×6144 took 104 ms at R = 16, 111 at 15,
/// 116 at 12, 122 at 8, 157 at 4, 225 at 2 and 356 at 1; 9×64×8 0.139, 0.137, 0.128, 0.114,
/// 0.101, 0.106 and 0.105 ms against the floor's 0.075. 90×2048×6144 takes R = 15 (19.3 ms,
/// 20.1 at 16, 21.3 at 12), 9×1024×4096 R = 12 (1.30 ms).
const CPU_TEX16_H16: [RowBlock; 7] = [
    block(Entry::LinearTexH16R1, 1, 0.1106, 30.0),
    block(Entry::LinearTexH16R2, 2, 0.0699, 31.0),
    block(Entry::LinearTexH16R4, 4, 0.0489, 26.0),
    block(Entry::LinearTexH16R8, 8, 0.0380, 39.0),
    block(Entry::LinearTexH16R12, 12, 0.0348, 53.0),
    block(Entry::LinearTexH16R15, 15, 0.0328, 62.0),
    block(Entry::LinearTexH16R16, 16, 0.0324, 64.0),
];
/// f32 weights (4 columns a lane): 256×2048×6144 took 119 ms at R = 24, 121 at 16, 175 at 4 and
/// 358 at 1; 9×64×8 0.109, 0.093, 0.064 and 0.061 ms against the floor's 0.047. 9×1024×4096 takes
/// R = 16 (2.86 ms, 2.98 at 4), 1×1024×4096 R = 1 (0.62 ms, 2.71 at 16), 64×2048×6144 R = 16
/// (30.9 ms, 32.9 at 24). (R = 8 was not faster per row than R = 4 and is not generated.)
const CPU_TEX_F32: [RowBlock; 4] = [
    block(Entry::LinearTexF32R1, 1, 0.111, 14.0),
    block(Entry::LinearTexF32R4, 4, 0.0543, 17.0),
    block(Entry::LinearTexF32R16, 16, 0.0376, 46.0),
    block(Entry::LinearTexF32R24, 24, 0.0359, 62.0),
];
/// f32 weights with 16 lanes (the same run): 256×2048×6144 took 59.7 ms at R = 24, 61.8 at 16,
/// 109 at 4 and 300 at 1; 9×64×8 0.119, 0.106, 0.087 and 0.088 ms against the floor's 0.067.
const CPU_TEX16_F32: [RowBlock; 4] = [
    block(Entry::LinearTexF32R1, 1, 0.0933, 21.0),
    block(Entry::LinearTexF32R4, 4, 0.0339, 20.0),
    block(Entry::LinearTexF32R16, 16, 0.0192, 39.0),
    block(Entry::LinearTexF32R24, 24, 0.0180, 52.0),
];

/// Fewest rows of x for which a linear takes the texture kernels. Every row
/// count does: the weight texel loads outweigh the pack of x and the padding
/// rows of the smallest block (lavapipe, bf16, texture / buffer kernel time:
/// 1x1024x4096 1.6 / 7.2 ms, 9x1024x4096 2.5 / 13.3 ms, 9x64x128 0.24 /
/// 0.37 ms per run; it had been 16 rows, which left the action expert's 9-row
/// linears on the buffer kernels).
pub const TEX_MIN_ROWS: usize = 1;

/// Rows of the x texture are padded to a multiple of this (every row block of
/// the texture kernels divides it), so that one texture serves every block.
pub const TEX_ROW_PAD: usize = 48;

/// Whether weight node `w` of `g` goes to the device as textures for the
/// texture linears: the variant asks for them (variants set by hand included,
/// so the adapter is asked again), K (the values per output column) fits a
/// texture row, and every consumer is a linear with rows that fit a texture
/// or a conv3d (whose output pixels go through the texture in chunks).
pub fn takes_textures(gpu: &Gpu, v: Variants, g: &Graph, w: usize) -> bool {
    if !(v.textures && v.subgroups && v.tiling == Tiling::Cpu && gpu.adapter.supports_texture_linears()) {
        return false;
    }
    let shape = &g.nodes[w].shape;
    let n = shape.first().copied().unwrap_or(0);
    if n == 0 {
        return false;
    }
    let k = shape.iter().product::<usize>() / n;
    let max_dim = gpu.limits.max_texture_dimension_2d as usize;
    if upload::tex_width(k, upload::tex_lanes(gpu)) > max_dim {
        return false;
    }
    let mut any = false;
    for node in &g.nodes {
        if !node.inputs.contains(&w) {
            continue;
        }
        let ok = match node.op {
            Op::Linear { .. } if shape.len() == 2 && node.inputs[1] == w && node.inputs[0] != w => {
                let m = node.shape.iter().product::<usize>() / n;
                m >= TEX_MIN_ROWS && m.next_multiple_of(TEX_ROW_PAD) <= max_dim
            }
            Op::Conv3d(_) => node.inputs[1] == w && node.inputs[0] != w,
            _ => false,
        };
        if !ok {
            return false;
        }
        any = true;
    }
    any
}

/// The entry of `linear_cpu_sg.wgsl` (or with `textures`, `linear_cpu_tex.wgsl` at subgroups of
/// `lanes`) the lowering picks for an m × k → n linear with weights of dtype `dt` (for the
/// conformance suite's coverage check).
pub fn cpu_entry(textures: bool, lanes: u32, dt: DType, m: usize, k: usize, n: usize) -> &'static str {
    let rows_there = if !textures || reads_x_buffer(m, k, n) { usize::MAX } else { m.next_multiple_of(TEX_ROW_PAD) };
    cpu_rows(cpu_table(textures, lanes, dt), m, k * n, rows_there).0.name()
}

/// Every linear entry of that file for weights of dtype `dt`.
pub fn cpu_entries(textures: bool, lanes: u32, dt: DType) -> Vec<&'static str> {
    cpu_table(textures, lanes, dt).iter().map(|b| b.entry.name()).collect()
}

/// The row blocks and their costs: the buffer kernels', or the texture kernels' at subgroups of
/// `lanes` (8 or 16: the costs differ, the blocks do not).
fn cpu_table(textures: bool, lanes: u32, dt: DType) -> &'static [RowBlock] {
    match (textures, lanes == 16, dt == DType::F32) {
        (false, _, true) => &CPU_SG_F32,
        (false, _, false) => &CPU_SG_H16,
        (true, false, true) => &CPU_TEX_F32,
        (true, false, false) => &CPU_TEX_H16,
        (true, true, true) => &CPU_TEX16_F32,
        (true, true, false) => &CPU_TEX16_H16,
    }
}

/// The row block with the least estimated cost for m rows (padding included) of `macs_per_row`
/// multiply-adds each: its entry and rows. Blocks whose last one would reach past `rows_there`
/// (the rows of x's texture; R = 15 does not divide its padding) are not taken; R = 1 always fits.
fn cpu_rows(table: &[RowBlock], m: usize, macs_per_row: usize, rows_there: usize) -> (Entry, usize) {
    let cost = |b: &RowBlock| b.fixed_us + (m.div_ceil(b.rows) * b.rows * macs_per_row) as f64 * b.mac_ns * 1e-3;
    let best = table.iter().filter(|b| b.fits(m, rows_there.max(m))).min_by(|a, b| cost(a).total_cmp(&cost(b))).expect("a non-empty table");
    (best.entry, best.rows)
}

/// The texture linears' row blocks for weights of dtype `dt` (what `SGWAM_TEX_ROW_BLOCK` takes).
pub fn texture_row_blocks(dt: DType) -> Vec<usize> {
    cpu_table(true, 8, dt).iter().map(|b| b.rows).collect()
}

/// `SGWAM_TEX_ROW_BLOCK=R`: every texture linear compiled from now on takes the R-row block
/// instead of the cost's choice (for measuring the costs on another machine: the kernel bench's
/// `SGWAM_BENCH_ROW_BLOCKS`). An R the table lacks is an error naming the blocks it has.
fn forced_row_block(table: &'static [RowBlock]) -> Result<Option<&'static RowBlock>> {
    let Ok(v) = std::env::var("SGWAM_TEX_ROW_BLOCK") else { return Ok(None) };
    let found = v.trim().parse::<usize>().ok().and_then(|r| table.iter().find(|b| b.rows == r));
    match found {
        Some(b) => Ok(Some(b)),
        None => {
            let rows: Vec<usize> = table.iter().map(|b| b.rows).collect();
            crate::bail!(Unsupported, "SGWAM_TEX_ROW_BLOCK={v}: this dtype's texture linears have row blocks {rows:?}")
        }
    }
}

pub fn lower_linear(cx: &mut LowerCx, node: &Node, shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> Result<()> {
    let Op::Linear { bias, residual } = node.op else { unreachable!() };
    let w = match ins[1] {
        Loc::Weight(w) if w.layout == Layout::LinearTex => return lower_linear_tex(cx, node, shapes, ins, w, out),
        Loc::Weight(w) if w.layout == Layout::Linear => w,
        _ => crate::bail!(Unsupported, "{}: the wgpu linear needs a linear-layout weight operand (use matmul for activations)", node.name),
    };
    let (n, k) = (w.shape[0], w.shape[1]);
    let m = shapes[0].iter().product::<usize>() / k;
    let b = if bias { ins[2].buf().clone() } else { cx.dummy.clone() };
    let ep = Epilogue::of(cx, residual.then(|| ins[ins.len() - 1].buf().clone()));
    // The CPU-adapter kernels read x as vec4 rows, so they need K % 4 == 0; with
    // subgroups they share x loads across the subgroup (any subgroup size works,
    // sizes other than 8 take the kernel's plain path).
    let (entry, per_group): (Entry, (usize, usize)) = match cx.variants.tiling {
        Tiling::Naive => (Entry::LinearNaive, (64, 1)),
        Tiling::Cpu if k % 4 == 0 && cx.variants.subgroups && w.dtype == DType::F32 => {
            let (entry, rows) = cpu_rows(&CPU_SG_F32, m, k * n, usize::MAX);
            (entry, (256, rows))
        }
        Tiling::Cpu if k % 4 == 0 && cx.variants.subgroups => {
            let (entry, rows) = cpu_rows(&CPU_SG_H16, m, k * n, usize::MAX);
            (entry, (512, rows))
        }
        Tiling::Cpu if k % 4 == 0 && w.dtype == DType::F32 => (Entry::LinearRbF32, (256, 4)),
        Tiling::Cpu if k % 4 == 0 => (Entry::LinearRbH16, (512, 2)),
        Tiling::Cpu => (Entry::LinearNaive, (64, 1)),
        Tiling::Gpu => (Entry::LinearTiled, (64, 64)),
    };
    // A GLU's gate linear folded in (`glu_pair.rs`) takes linear_tiled's twin over two weights.
    let pair = cx.pairs.pair(cx.current).map(|p| pair_operands(cx, node, w, p)).transpose()?;
    let entry = if pair.is_some() && entry == Entry::LinearTiled { Entry::LinearTiledPair } else { entry };
    // Only the tiled linears fuse a modulate, a concat or a gate linear; `Variants::fuses_linears`
    // keeps them from any other entry.
    let tiled = matches!(entry, Entry::LinearTiled | Entry::LinearTiledPair);
    let pro = Prologue::of(cx);
    if (pro.kind != 0 || ep.cat.is_some() || ep.euler.is_some() || pair.is_some()) && !tiled {
        crate::bail!(
            Unsupported,
            "{}: a norm, concat, Euler step or gate linear folded into a linear that {} cannot apply",
            node.name,
            entry.name()
        );
    }
    for (j, ch) in w.chunks.iter().enumerate() {
        let key = KernelKey::new(entry).with("W_DTYPE", dtype_code(w.dtype)).with_all(&ep.consts()).with_all(&pro.consts());
        let params = Params::of(&LinearParams {
            m: u(m),
            k: u(k),
            n: u(n),
            n0: u(ch.start),
            nc: u(ch.count),
            ldw: u(ch.ldw),
            has_bias: bias.into(),
            has_res: residual.into(),
            gate_len: ep.gate[0],
            gate_stride_b: ep.gate[1],
            gate_stride_r: ep.gate[2],
            gate_offset: ep.gate[3],
            cat_rows: ep.cat.as_ref().map_or(0, |c| c.rows),
            cat_lead: ep.cat.as_ref().map_or(0, |c| c.lead),
            cat_other_rows: ep.cat.as_ref().map_or(0, |c| c.other_rows),
            euler_step: ep.euler.map_or(0, |e| e[0]),
            euler_offset: ep.euler.map_or(0, |e| e[1]),
            euler_run: ep.euler.map_or(0, |e| e[2]),
            euler_stride: ep.euler.map_or(0, |e| e[3]),
            ..pro.params
        });
        let gx = ch.count.div_ceil(per_group.0);
        let gy = m.div_ceil(per_group.1);
        if gx > cx.max_groups as usize || gy > cx.max_groups as usize {
            crate::bail!(Device, "{}: linear grid {gx}×{gy} exceeds the device's workgroup limit", node.name);
        }
        let mut binds = vec![(1, ins[0].buf().clone()), (2, ch.buf.clone()), (3, b.clone()), (5, out.clone())];
        if !matches!(entry, Entry::LinearTiledPair) {
            binds.extend([(4, ep.r.clone()), (11, ep.g.clone())]);
        }
        if tiled {
            // The tiled linears read these bindings whether or not they fuse anything (the pair
            // neither a residual, a gate nor a concat's other part).
            let [sc, sh] = pro.bufs.clone();
            binds.extend([(12, sc), (13, sh)]);
        }
        if let Some((wa, ba)) = &pair {
            binds.extend([(15, wa.chunks[j].buf.clone()), (16, ba.clone())]);
        } else if tiled {
            binds.push((14, ep.cat.as_ref().map_or_else(|| cx.dummy.clone(), |c| c.buf.clone())));
        }
        cx.push(key, binds, params, [gx as u32, gy as u32, 1]);
    }
    Ok(())
}

/// The weight and bias buffer of the gate linear folded into linear `node` (`glu_pair.rs`): its
/// weight in the linear layout, split into the same column chunks as the linear's own `w`.
fn pair_operands(cx: &LowerCx, node: &Node, w: &GpuWeight, p: PairFold) -> Result<(std::sync::Arc<GpuWeight>, wgpu::Buffer)> {
    let wa = match cx.loc(p.weight) {
        Loc::Weight(wa) if wa.layout == Layout::Linear => wa,
        _ => crate::bail!(Unsupported, "{}: the gate linear folded into it needs a linear-layout weight", node.name),
    };
    let cols = |w: &GpuWeight| w.chunks.iter().map(|c| (c.start, c.count, c.ldw)).collect::<Vec<_>>();
    if wa.dtype != w.dtype || cols(wa) != cols(w) {
        let (da, db) = (wa.dtype.name(), w.dtype.name());
        crate::bail!(Unsupported, "{}: its folded gate linear's weight ({da}) is not laid out like its own ({db})", node.name);
    }
    let ba = p.bias.map_or_else(|| cx.dummy.clone(), |b| cx.loc(b).buf().clone());
    Ok((wa.clone(), ba))
}

/// x packed into a texture (once per value: linears reading the same x share
/// the pack), then one dispatch per weight texture.
fn lower_linear_tex(cx: &mut LowerCx, node: &Node, shapes: &[&[usize]], ins: &[&Loc], w: &GpuWeight, out: &wgpu::Buffer) -> Result<()> {
    let Op::Linear { bias, residual } = node.op else { unreachable!() };
    let (n, k) = (w.shape[0], w.shape[1]);
    let m = shapes[0].iter().product::<usize>() / k;
    let k4p = upload::tex_width(k, upload::tex_lanes(cx.gpu)) / 4;
    let mp = m.next_multiple_of(TEX_ROW_PAD);
    let x_value = node.inputs[0];
    let ep = Epilogue::of(cx, residual.then(|| ins[ins.len() - 1].buf().clone()));
    if ep.cat.is_some() || ep.euler.is_some() {
        crate::bail!(Unsupported, "{}: a concat or Euler step folded into a texture linear, which cannot apply it", node.name);
    }
    // (An x read from its buffer binds a 1 × 1 stand-in: the entry names the texture.)
    let x_buf = reads_x_buffer(m, k, n);
    let xview = if x_buf { cx.x_texture(1, 1) } else { cx.x_texture(k4p, mp) }.view.clone();
    // pack_x reads m, k, k4p and mp; each weight texture sets its columns n0, nc.
    let params = LinearTexParams {
        m: u(m),
        k: u(k),
        n: u(n),
        n0: 0,
        nc: 0,
        k4p: u(k4p),
        has_bias: bias.into(),
        has_res: residual.into(),
        mp: u(mp),
        row0: 0,
        gate_len: ep.gate[0],
        gate_stride_b: ep.gate[1],
        gate_stride_r: ep.gate[2],
        gate_offset: ep.gate[3],
        ..Default::default()
    };
    let b = if bias { ins[2].buf().clone() } else { cx.dummy.clone() };
    let consts = ep.consts();
    let bro = [b, ep.r, out.clone(), ep.g];
    if x_buf {
        return push_weight_textures(cx, &node.name, w, &xview, XIn::Buffer(ins[0].buf().clone()), params, bro, &consts);
    }
    let xt = cx.x_texture(k4p, mp);
    if xt.holds != Some(x_value) {
        xt.holds = Some(x_value);
        let texture = xt.texture.clone();
        cx.fill_texture(ins[0].buf().clone(), texture, xview.clone(), params);
    }
    push_weight_textures(cx, &node.name, w, &xview, XIn::Packed, params, bro, &consts)
}

/// Whether a texture linear of m × k → n reads x from its buffer instead of a packed texture:
/// where the pack's dispatch (~30–50 µs on lavapipe, whatever its size) costs more than the
/// kernel's slower x loads (llvmpipe loads a storage buffer lane by lane: about m·n·k / 2048
/// buffer loads of a few dozen cycles each). K % 4 == 0 (x read as vec4 rows).
pub fn reads_x_buffer(m: usize, k: usize, n: usize) -> bool {
    k.is_multiple_of(4) && m * k * n <= X_BUF_MAX_MACS
}

/// The largest m·k·n whose texture linear reads x from its buffer (`reads_x_buffer`).
const X_BUF_MAX_MACS: usize = 1 << 21;

/// The linear being lowered's fused epilogue (`epilogue.rs`): the `EPI_ACT` and `EPI_GLU`
/// constants, the buffer its residual binding reads (the op's residual, a folded gated
/// residual's x, or a folded GLU's a), the gate buffer, whether there is a gate (`EPI_GATE`) and
/// its fields `[gate_len, gate_stride_b, gate_stride_r, gate_offset]` (zeros without one).
struct Epilogue {
    act: u32,
    glu: u32,
    r: wgpu::Buffer,
    g: wgpu::Buffer,
    gated: bool,
    gate: [u32; 4],
    cat: Option<CatOut>,
    /// A folded Euler step (`EPI_EULER`): `[step, offset, run, stride]` of v's values in y; its x
    /// in `r`, its σ table in `g`.
    euler: Option<[u32; 4]>,
}

/// Where a linear with a folded concat writes (`EPI_CAT`): y's rows a batch, the other part's
/// rows a batch and in all, and the other part's buffer.
struct CatOut {
    rows: u32,
    lead: u32,
    other_rows: u32,
    buf: wgpu::Buffer,
}

impl Epilogue {
    fn of(cx: &LowerCx, residual: Option<wgpu::Buffer>) -> Epilogue {
        let (e, i) = (cx.epilogues, cx.current);
        let mut ep = Epilogue {
            act: e.act_param(i),
            glu: e.glu_param(i),
            r: residual.unwrap_or_else(|| cx.dummy.clone()),
            g: cx.dummy.clone(),
            gated: false,
            gate: [0; 4],
            cat: None,
            euler: None,
        };
        if let Some(c) = e.concat(i) {
            let os = &cx.graph.nodes[c.other].shape;
            ep.cat = Some(CatOut { rows: u(c.rows), lead: u(c.lead), other_rows: u(os[0] * os[1]), buf: cx.loc(c.other).buf().clone() });
        }
        // A folded Euler step (on a linear without residual or other epilogue) reads its x
        // through the residual binding and its σ table through the gate's.
        if let Some(f) = e.euler(i) {
            let v = cx.views.runs(f.v, &cx.graph.nodes[f.v].shape);
            ep.r = cx.loc(f.x).buf().clone();
            ep.g = cx.loc(f.sigma).buf().clone();
            ep.euler = Some([u(f.step), u(v.offset), u(v.run), u(v.stride)]);
        }
        // A folded GLU (on a linear without residual) reads its a through the residual binding,
        // unless its a is computed in the same dispatch (`glu_pair.rs`: a has no buffer).
        if let Some(glu) = e.glu(i) {
            if cx.pairs.pair(i).is_none() {
                ep.r = cx.loc(glu.a).buf().clone();
            }
        } else if let Some(gate) = e.gate(i) {
            let (xs, gs) = (&cx.graph.nodes[gate.x].shape, &cx.graph.nodes[gate.g].shape);
            let v = cx.views.row(gate.g, gs);
            ep.r = cx.loc(gate.x).buf().clone();
            ep.g = cx.loc(gate.g).buf().clone();
            ep.gated = true;
            ep.gate = [u(xs[1]), u(v.stride_b), u(v.stride_r), u(v.offset)];
        }
        ep
    }
    /// The pipeline constants: set only where there is an epilogue, so that plain linears share
    /// their pipelines with the conv3d chunks.
    fn consts(&self) -> Vec<(&'static str, u32)> {
        let mut c = vec![];
        if self.act != 0 {
            c.push(("EPI_ACT", self.act));
        }
        if self.glu != 0 {
            c.push(("EPI_GLU", self.glu));
        }
        if self.gated {
            c.push(("EPI_GATE", 1));
        }
        if self.cat.is_some() {
            c.push(("EPI_CAT", 1));
        }
        if self.euler.is_some() {
            c.push(("EPI_EULER", 1));
        }
        c
    }
}

/// The linear being lowered's fused prologue (`prologue.rs`): a folded norm's `PRO_MOD`,
/// `PRO_SCALE` and `PRO_SHIFT` constants (a `PRO_MOD` of 0 without one), its fields of
/// `LinearParams` and its scale and shift buffers (stand-ins where it has none).
struct Prologue {
    kind: u32,
    scale: u32,
    shift: u32,
    params: LinearParams,
    bufs: [wgpu::Buffer; 2],
}

impl Prologue {
    fn of(cx: &LowerCx) -> Prologue {
        let Some(m) = cx.prologues.norm(cx.current) else {
            let bufs = [cx.dummy.clone(), cx.dummy.clone()];
            return Prologue { kind: 0, scale: 0, shift: 0, params: LinearParams::default(), bufs };
        };
        let g = cx.graph;
        // A modulate's scale and shift by (batch, row) as the views say; a norm's weight and bias
        // one row for every row.
        let at = |v: Option<usize>| match v {
            Some(v) if m.per_row => {
                let r = cx.views.row(v, &g.nodes[v].shape);
                [u(r.offset), u(r.stride_b), u(r.stride_r)]
            }
            _ => [0; 3],
        };
        let (sc, sh) = (at(m.scale), at(m.shift));
        let params = LinearParams {
            mod_len: if m.per_row { u(g.nodes[m.x].shape[1]) } else { 1 },
            mod_eps: m.eps,
            scale_offset: sc[0],
            scale_stride_b: sc[1],
            scale_stride_r: sc[2],
            shift_offset: sh[0],
            shift_stride_b: sh[1],
            shift_stride_r: sh[2],
            ..Default::default()
        };
        let kind = match m.norm {
            NormKind::Rms => 1,
            NormKind::Layer => 2,
        };
        let scale = match m.scale_kind {
            Scale::OnePlus => 1,
            Scale::Plain => 2,
            Scale::None => 0,
        };
        let buf = |v: Option<usize>| v.map_or_else(|| cx.dummy.clone(), |v| cx.loc(v).buf().clone());
        Prologue { kind, scale, shift: m.shift.is_some().into(), params, bufs: [buf(m.scale), buf(m.shift)] }
    }
    /// `PRO_MOD`, `PRO_SCALE` and `PRO_SHIFT`, set only where there is a prologue (the last two
    /// only where they are not a modulate's, the defaults).
    fn consts(&self) -> Vec<(&'static str, u32)> {
        if self.kind == 0 {
            return vec![];
        }
        let mut c = vec![("PRO_MOD", self.kind)];
        if self.scale != 1 {
            c.push(("PRO_SCALE", self.scale));
        }
        if self.shift != 1 {
            c.push(("PRO_SHIFT", self.shift));
        }
        c
    }
}

/// Where a texture linear reads x (the `X_BUF` and `X_CONV` constants of
/// `shaders/linear_cpu_tex.wgsl`).
pub enum XIn {
    /// Packed into the texture `xview`, [mp rows, k4p texels].
    Packed,
    /// From x's own buffer (`reads_x_buffer`); `xview` is a stand-in.
    Buffer(wgpu::Buffer),
    /// A conv3d's input packed in `xview` (`conv3d.rs`), its im2col rows gathered per texel:
    /// implicit GEMM, with the conv's geometry in p's cv_* fields.
    Conv,
}

/// One texture linear per weight texture of `w`: y rows p.row0 .. p.row0 + p.m from x (`XIn`)
/// (p gives m, k, n, k4p, mp, row0 and the flags; each texture sets its columns n0, nc and its
/// lanes per row group), bias, residual, y and gate in `bro`.
#[allow(clippy::too_many_arguments)]
pub fn push_weight_textures(
    cx: &mut LowerCx,
    name: &str,
    w: &GpuWeight,
    xview: &wgpu::TextureView,
    x: XIn,
    p: LinearTexParams,
    bro: [wgpu::Buffer; 4],
    consts: &[(&'static str, u32)],
) -> Result<()> {
    let m = p.m as usize;
    let (cols, wbind) = if w.dtype == DType::F32 { (4, 2) } else { (8, 6) };
    let [b, r, out, g] = bro;
    let lanes = upload::tex_lanes(cx.gpu);
    let table = cpu_table(true, lanes as u32, w.dtype);
    let forced = forced_row_block(table)?;
    // Rows of x a block may read: the texture's, or any from x's buffer (it checks m) or a conv's
    // input (its coordinates are clamped).
    let rows_there = if matches!(x, XIn::Packed) { p.mp as usize } else { usize::MAX };
    if let Some(b) = forced.filter(|b| !b.fits(m, rows_there)) {
        let r = b.rows;
        crate::bail!(Unsupported, "{name}: SGWAM_TEX_ROW_BLOCK={r}: {m} rows in blocks of {r} reach past x's texture of {rows_there} rows");
    }
    for ch in &w.tex {
        // The row block for this texture's columns (a tall weight's last texture may be narrow).
        let (entry, rows) = forced.map_or_else(|| cpu_rows(table, m, p.k as usize * ch.count, rows_there), |b| (b.entry, b.rows));
        let key = KernelKey::new(entry)
            .with("W_DTYPE", dtype_code(w.dtype))
            .with_all(consts)
            .with_set("X_BUF", matches!(x, XIn::Buffer(_)).into())
            .with_set("X_CONV", matches!(x, XIn::Conv).into())
            .with_set("LANES", if lanes == 8 { 0 } else { lanes as u32 });
        let ql = lanes_per_row_group(ch.count.div_ceil(cols), lanes);
        let groups = [m.div_ceil(rows * (64 / ql)) as u32, ch.count.div_ceil(ql * cols) as u32, 1];
        if groups[1] > cx.max_groups {
            crate::bail!(Device, "{name}: linear grid {groups:?} exceeds the device's workgroup limit");
        }
        let params = Params::of(&LinearTexParams { n0: u(ch.start), nc: u(ch.count), ql_log2: ql.trailing_zeros(), ..p });
        let xb = if let XIn::Buffer(b) = &x { b.clone() } else { cx.dummy.clone() };
        let binds = vec![(3, b.clone()), (4, r.clone()), (5, out.clone()), (11, g.clone()), (10, xb)];
        cx.push_tex(key, binds, vec![(1, xview.clone()), (wbind, ch.view.clone())], params, groups);
    }
    Ok(())
}

/// The lanes per row group of a texture linear whose weight texture needs `lanes` lanes (one per
/// column group): the fewest of 8, 16, 32 and 64 that cover them and a subgroup of `sg` lanes,
/// so that a subgroup never spans two row groups: its x broadcasts share one row block.
fn lanes_per_row_group(lanes: usize, sg: usize) -> usize {
    [8, 16, 32, 64].into_iter().find(|&l| l >= lanes && l >= sg).unwrap_or(64)
}

pub fn lower_matmul(cx: &mut LowerCx, trans_b: bool, shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> Result<()> {
    let (sa, sb) = (shapes[0], shapes[1]);
    let (batch, m, k) = (sa[0], sa[1], sa[2]);
    let n = if trans_b { sb[1] } else { sb[2] };
    let rows = batch * m;
    let (gy, gz) = if rows <= cx.max_groups as usize { (rows, 1) } else { (cx.max_groups as usize, rows.div_ceil(cx.max_groups as usize)) };
    let params = Params::of(&MatmulParams { batch: u(batch), m: u(m), k: u(k), n: u(n), trans_b: trans_b.into() });
    let binds = vec![(1, ins[0].buf().clone()), (4, ins[1].buf().clone()), (5, out.clone())];
    cx.push(KernelKey::new(Entry::MatmulNaive), binds, params, [n.div_ceil(64) as u32, gy as u32, gz as u32]);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn few_rows_take_small_texture_blocks() {
        // The 16-bit texture linears' choices at the shapes their costs were measured on: a
        // launch-bound linear takes the smallest block, a compute-bound one the largest.
        let pad = |m: usize| m.next_multiple_of(TEX_ROW_PAD);
        let rows = |m: usize, k: usize, n: usize| cpu_rows(&CPU_TEX_H16, m, k * n, pad(m)).1;
        assert_eq!(rows(9, 64, 128), 1);
        assert_eq!(rows(1, 1024, 4096), 1);
        assert_eq!(rows(9, 1024, 4096), 12);
        assert_eq!(rows(256, 2048, 6144), 16);
        assert_eq!(rows(64, 2048, 6144), 16);
        // 90 rows (the full-size planner's text) in 6 blocks of 15, not 8 of 12 with 6 rows padding.
        assert_eq!(rows(90, 2048, 6144), 15);
        // 47 rows in blocks of 15 would reach row 60, past x's texture of 48 rows.
        assert_ne!(rows(47, 2048, 6144), 15);
        let rows32 = |m: usize, k: usize, n: usize| cpu_rows(&CPU_TEX_F32, m, k * n, pad(m)).1;
        assert_eq!(rows32(9, 64, 128), 1);
        assert_eq!(rows32(1, 1024, 4096), 1);
        assert_eq!(rows32(9, 1024, 4096), 16);
        assert_eq!(rows32(64, 2048, 6144), 16);
        assert_eq!(rows32(256, 2048, 6144), 24);
        // With 16 lanes (512-bit llvmpipe): the planner's text still in blocks of 15, the action
        // expert's 9 rows in 12, one row alone; a row group is never narrower than a subgroup.
        let rows16 = |m: usize, k: usize, n: usize| cpu_rows(&CPU_TEX16_H16, m, k * n, pad(m)).1;
        assert_eq!(rows16(90, 2048, 6144), 15);
        assert_eq!(rows16(9, 1024, 4096), 12);
        assert_eq!(rows16(1, 1024, 4096), 1);
        assert_eq!(cpu_rows(&CPU_TEX16_F32, 256, 2048 * 6144, pad(256)).1, 24);
        assert_eq!((lanes_per_row_group(1, 8), lanes_per_row_group(1, 16), lanes_per_row_group(20, 16)), (8, 16, 32));
        // Without fixed costs the buffer tables choose by padded rows alone, as before.
        assert_eq!(cpu_rows(&CPU_SG_H16, 9, 64 * 128, usize::MAX).1, 16);
        assert_eq!(cpu_rows(&CPU_SG_F32, 40, 64 * 128, usize::MAX).1, 32);
    }
}
