//! Lowering: each graph op becomes one or more dispatches of a kernel from
//! its family file. Lowering happens once per compile; the dispatches keep
//! their buffers and parameters, and a run only replays them.

pub mod attention;
pub mod conv1d;
pub mod conv3d;
pub mod copy;
pub mod deltanet;
pub mod elementwise;
pub mod linear;
pub mod norm;
pub mod params;
pub mod rope;
pub mod sampler;

#[cfg(test)]
mod layout_tests;

use std::collections::HashMap;
use std::sync::Arc;

pub use self::params::Params;
use super::device::Gpu;
use super::pipelines::{Entry, KernelKey};
use super::pool;
use super::upload::GpuWeight;
use super::variants::Variants;
use crate::error::Result;
use crate::graph::{Graph, Node, Op};
use linear::LinearTexParams;
use params::u;

pub struct Dispatch {
    pub key: KernelKey,
    /// (binding index, buffer); binding 0 (parameters) is added by the executor.
    pub binds: Vec<(u32, wgpu::Buffer)>,
    /// (binding index, texture view) for kernels that read storage textures.
    pub textures: Vec<(u32, wgpu::TextureView)>,
    pub params: Params,
    pub groups: [u32; 3],
}

/// A device copy of `rows` rows of `width` texels from `src` (from byte `offset`, `pitch` bytes
/// apart: 0 and width·16 for a plain buffer, else a view's rows read in place) into the top left
/// of `texture` (`LowerCx::copy_rows`): where the layouts match it replaces a pack dispatch,
/// whose storage-buffer loads llvmpipe runs lane by lane, with what lavapipe does as a memcpy.
pub struct TextureCopy {
    pub src: wgpu::Buffer,
    pub texture: wgpu::Texture,
    pub width: u32,
    pub rows: u32,
    pub offset: u64,
    pub pitch: u32,
}

impl TextureCopy {
    /// Rows of a plain buffer, from its start: whole texture rows of `width` texels, no pitch.
    fn plain(src: wgpu::Buffer, texture: wgpu::Texture, width: usize, rows: usize) -> TextureCopy {
        TextureCopy { src, texture, width: u(width), rows: u(rows), offset: 0, pitch: u(width * 16) }
    }
}

/// `rows` rows of `row_bytes` from `src` (at `src_offset`, `src_pitch` bytes apart) to `dst` (at
/// `dst_offset`, `dst_pitch` apart) by the device's copies, not a dispatch (`copy::strided` on
/// CPU adapters, which do them as memcpys): one buffer copy for one row, else two through
/// `bounce` (buffer to texture, texture to buffer: WebGPU's only copies with a row pitch).
pub struct BlockCopy {
    pub src: wgpu::Buffer,
    pub src_offset: u64,
    pub src_pitch: u32,
    pub dst: wgpu::Buffer,
    pub dst_offset: u64,
    pub dst_pitch: u32,
    pub row_bytes: u32,
    pub rows: u32,
    pub bounce: Option<wgpu::Texture>,
}

/// What a lowering records: a dispatch, or a copy between dispatches (which ends the compute
/// pass; the executor opens the next).
pub enum Command {
    Dispatch(Box<Dispatch>),
    Copy(TextureCopy),
    Blocks(BlockCopy),
}

/// Where a node's value lives.
#[derive(Clone)]
pub enum Loc {
    Buf(wgpu::Buffer),
    Weight(Arc<GpuWeight>),
}

impl Loc {
    pub fn buf(&self) -> &wgpu::Buffer {
        match self {
            Loc::Buf(b) => b,
            // Texture-layout weights only ever feed the linear lowering, which reads `tex`.
            Loc::Weight(w) => &w.chunks.first().expect("a buffer-layout weight").buf,
        }
    }
}

/// A texture that x of the texture linears is packed into, shared by every
/// linear whose x has its shape; `holds` is the graph value packed last, so
/// that linears reading the same x (q, k, v) pack it once.
pub struct XTexture {
    pub view: wgpu::TextureView,
    pub texture: wgpu::Texture,
    pub holds: Option<usize>,
}

/// The fewest values a row kernel copies into a texture (`LowerCx::worth_copying`).
const ROW_COPY_MIN_VALUES: usize = 16 * 1024;

/// The `LowerCx::packed_textures` slot of the textures that block copies pass through.
const BOUNCE_SLOT: u8 = 10;

/// The `LowerCx::packed_textures` slot of `operand_texture`'s computed operands.
pub const OPERAND_SLOT: u8 = 8;

pub struct LowerCx<'a> {
    pub gpu: &'a Gpu,
    pub variants: Variants,
    pub max_groups: u32,
    /// Loop iterations one shader invocation may run in total, where the driver caps them
    /// (see `Gpu::loop_budget`); kernels choose a variant that fits or refuse.
    pub loop_budget: Option<u64>,
    /// A small buffer bound where a kernel's optional input is absent.
    pub dummy: &'a wgpu::Buffer,
    /// The graph being lowered.
    pub graph: &'a Graph,
    /// Slices read in place by their consumers (`views.rs`).
    pub views: &'a super::views::Views,
    /// Activations, gated residuals and GLUs folded into the linears (activations also into the
    /// RMSNorms) that produce their inputs (`epilogue.rs`).
    pub epilogues: &'a super::epilogue::Epilogues,
    /// Modulates folded into the linears that read them (`prologue.rs`).
    pub prologues: &'a super::prologue::Prologues,
    /// GLU gate linears computed inside the linears that make the GLUs' `b` (`glu_pair.rs`).
    pub pairs: &'a super::glu_pair::GluPairs,
    /// The node being lowered.
    pub current: usize,
    /// Where every node's value lives.
    pub locs: &'a [Option<Loc>],
    pub out: Vec<Command>,
    /// x textures of the texture linears by (width, height) in texels.
    pub x_textures: HashMap<(usize, usize), XTexture>,
    /// Operands that CPU-adapter kernels read as textures, packed right before each use, by
    /// (width, height, slot): K1 V1 K2 V2 of the texture attention (slots 0-3), QKV of the
    /// texture delta rule (4), conv3d x (5), the row kernels' input (6), conv1d x (7), the computed operands of
    /// `operand_texture` (8, 9), the block copies' bounce (10). Nodes of one shape share
    /// them.
    pub packed_textures: HashMap<(usize, usize, u8), (wgpu::Texture, wgpu::TextureView)>,
    /// Graph inputs and weights packed into textures of their own, by (node, width, rows): they
    /// do not change during a run, so inputs are packed once, at their first use (the action
    /// steps' video K/V), and weights once at compile time (`weight_texture`).
    pub input_textures: HashMap<(usize, usize, usize), (wgpu::Texture, wgpu::TextureView)>,
    /// Copies run once, when the graph is compiled (weights into their textures).
    pub setup: Vec<TextureCopy>,
    /// Buffers a kernel needs between its own dispatches (the delta rule's carried state):
    /// kept alive by the executable.
    pub scratch: Vec<wgpu::Buffer>,
}

impl LowerCx<'_> {
    /// The subgroup size of the CPU-adapter kernels built on subgroup broadcasts (llvmpipe's 8,
    /// or 16 with 512-bit vectors), set as their `LANES` pipeline constant: the Cpu tiling with
    /// subgroups on, on an adapter whose subgroups are one of those sizes
    /// (`AdapterSummary::broadcast_lanes`).
    pub fn cpu_lanes(&self) -> Option<u32> {
        Self::cpu_lanes_of(self.variants, self.gpu.adapter.broadcast_lanes())
    }

    /// `cpu_lanes` on `variants` and an adapter with subgroups of `broadcast_lanes`, for the
    /// analyses that run before lowering.
    fn cpu_lanes_of(variants: Variants, broadcast_lanes: Option<u32>) -> Option<u32> {
        let cpu = variants.tiling == super::variants::Tiling::Cpu && variants.subgroups;
        cpu.then_some(broadcast_lanes).flatten()
    }
    /// The CPU-adapter kernels written for subgroups of exactly 8 alone.
    pub fn cpu_subgroups_of_8(&self) -> bool {
        self.cpu_lanes() == Some(8)
    }
    /// Whether a kernel running `iterations` loop iterations per invocation fits the driver's cap.
    pub fn fits_loop_budget(&self, iterations: u64) -> bool {
        self.loop_budget.is_none_or(|budget| iterations <= budget)
    }
    /// A grid of `n` workgroups folded into 2-D when it exceeds the per-dimension limit.
    pub fn grid(&self, n: usize) -> [u32; 3] {
        let m = self.max_groups as usize;
        if n <= m {
            [n.max(1) as u32, 1, 1]
        } else {
            [m as u32, n.div_ceil(m) as u32, 1]
        }
    }
    pub fn push(&mut self, key: KernelKey, binds: Vec<(u32, wgpu::Buffer)>, params: Params, groups: [u32; 3]) {
        self.push_tex(key, binds, vec![], params, groups);
    }
    /// The x texture of the texture linears of k4p × mp texels, made on first use.
    pub fn x_texture(&mut self, k4p: usize, mp: usize) -> &mut XTexture {
        let (gpu, counters) = (&self.gpu.device, &self.gpu.counters);
        self.x_textures.entry((k4p, mp)).or_insert_with(|| {
            let texture = pool::create_texture(gpu, counters, k4p, mp, wgpu::TextureFormat::Rgba32Float, "sgwam.x_texture");
            XTexture { view: texture.create_view(&Default::default()), texture, holds: None }
        })
    }

    /// Whether a texture of width × rows texels fits the device's 2-D size.
    fn fits_texture(&self, width: usize, rows: usize) -> bool {
        let max_dim = self.gpu.limits.max_texture_dimension_2d as usize;
        width <= max_dim && rows <= max_dim
    }

    /// Whether a packed texture of width × rows texels fits the device: its 2-D size, and the
    /// pack's grid (one workgroup row per texture row).
    pub fn fits_packed_texture(&self, width: usize, rows: usize) -> bool {
        self.fits_texture(width, rows) && rows <= self.max_groups as usize
    }

    /// The packed texture of (width, rows, slot) and its view, made on first use.
    fn packed_texture(&mut self, width: usize, rows: usize, slot: u8) -> (wgpu::Texture, wgpu::TextureView) {
        let (gpu, counters) = (&self.gpu.device, &self.gpu.counters);
        let (t, v) = self.packed_textures.entry((width, rows, slot)).or_insert_with(|| {
            let t = pool::create_texture(gpu, counters, width, rows, wgpu::TextureFormat::Rgba32Float, "sgwam.packed_texture");
            let v = t.create_view(&Default::default());
            (t, v)
        });
        (t.clone(), v.clone())
    }

    /// The packed texture of (width, rows, slot), made on first use, and a pack of `src`
    /// ([rows, 4·width] f32, or fewer columns: `k` values a row) into it: a copy where the rows
    /// match (`copies_rows`), else a pack_x.
    pub fn pack_texture(&mut self, src: wgpu::Buffer, k: usize, width: usize, rows: usize, slot: u8) -> wgpu::TextureView {
        let (texture, view) = self.packed_texture(width, rows, slot);
        self.fill_rows(src, texture, view.clone(), k, width, rows);
        view
    }

    /// Rows of a view read in place (`rows` rows of 4·`width` values, the first at element `offset`
    /// of `src`, `stride` values apart) copied into the `slot` texture by the device's copy, which
    /// takes a row pitch (`view_copies_rows` holds).
    pub fn pack_view_texture(
        &mut self,
        src: wgpu::Buffer,
        offset: usize,
        stride: usize,
        width: usize,
        rows: usize,
        slot: u8,
    ) -> wgpu::TextureView {
        debug_assert!(Self::view_copies_rows(self.variants, offset, stride));
        let (texture, view) = self.packed_texture(width, rows, slot);
        let (width, rows, pitch) = (u(width), u(rows), u(stride * 4));
        self.out.push(Command::Copy(TextureCopy { src, texture, width, rows, offset: (offset * 4) as u64, pitch }));
        view
    }

    /// Whether a view's rows (from element `offset`, `stride` values apart) go into a texture by
    /// a device copy: the copy's offset a whole texel (16 bytes), its row pitch a multiple of 256.
    pub fn view_copies_rows(variants: Variants, offset: usize, stride: usize) -> bool {
        variants.textures
            && variants.copies
            && offset.is_multiple_of(4)
            && (stride * 4).is_multiple_of(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT as usize)
    }

    /// Whether rows of `k` f32 values go into a texture `width` texels wide by a device copy
    /// instead of a pack dispatch: a row is a texture row exactly (no padding texels to zero) and
    /// its bytes meet the copy's row alignment. CPU adapters only (the texture kernels).
    pub fn copies_rows(&self, k: usize, width: usize) -> bool {
        Self::rows_copy(self.variants, k, width)
    }

    /// `copies_rows` on `variants`, for the analyses that run before lowering.
    fn rows_copy(variants: Variants, k: usize, width: usize) -> bool {
        variants.textures && variants.copies && k == 4 * width && (k * 4).is_multiple_of(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT as usize)
    }

    /// Whether an RMSNorm over `values` f32s in rows of `group` should read a view of x in place
    /// (`views.rs`), on these variants. Not where a plain x would go through a copied texture
    /// (`norm::row_texture`: CPU adapters, rows that copy, enough values), which a view's
    /// strided rows do not take: there the slice's device copy and the texture beat a strided
    /// buffer read lane by lane (the `rms_norm of q in [q | gate]` bench rows, lavapipe: 0.62–0.86
    /// ms of device time copied, 0.85–1.46 ms in place).
    pub fn norm_reads_views(variants: Variants, group: usize, values: usize) -> bool {
        !(Self::rows_copy(variants, group, group / 4) && values >= ROW_COPY_MIN_VALUES)
    }

    /// Whether a causal conv1d over `values` f32s of `channels` should read a view of x in place
    /// (`views.rs`), on these variants: not where a plain x would be copied into the texture of
    /// `conv1d_causal4_tex` (as `norm_reads_views`).
    pub fn conv1d_reads_views(variants: Variants, channels: usize, values: usize) -> bool {
        Self::norm_reads_views(variants, channels, values)
    }

    /// Whether an attention of `head_dim` should read views of k and v in place (`views.rs`) on
    /// these variants and an adapter with subgroups of `broadcast_lanes`
    /// (`AdapterSummary::broadcast_lanes`). Not where it may take `attn_tex_sg8` (CPU adapters),
    /// which packs K/V rows into textures: there the slice's copy and the texture kernel beat the
    /// buffer kernels a view would need, unless the texture's copy can read the view's rows
    /// (`view`: their element offset and stride; `view_copies_rows`).
    pub fn attention_reads_kv_views(
        variants: Variants,
        broadcast_lanes: Option<u32>,
        head_dim: usize,
        view: Option<(usize, usize)>,
    ) -> bool {
        let textures = variants.textures && Self::cpu_lanes_of(variants, broadcast_lanes).is_some() && head_dim.is_multiple_of(4);
        !textures || view.is_some_and(|(offset, stride)| Self::view_copies_rows(variants, offset, stride))
    }

    /// Whether a kernel that can read a buffer of `values` f32s should read a copy of it in a
    /// texture instead, where it need not (the row kernels): the copy ends the compute pass, and
    /// a pass costs lavapipe ~30 µs, what the lane-by-lane loads of ~16K values cost. Packs that
    /// the copy replaces (`pack_texture`) are dispatches anyway and always copy.
    pub fn worth_copying(&self, values: usize) -> bool {
        values >= ROW_COPY_MIN_VALUES
    }

    /// Copies `rows` blocks of `len` f32s from `src` (at `src_offset`, `src_stride` apart) to `dst`
    /// (at `dst_offset`, `dst_stride` apart; offsets and strides in values) by the device's copies
    /// (`BlockCopy`), where that is the faster way: CPU adapters (a memcpy, where a dispatch
    /// loads and stores lane by lane), enough values to pay for the compute pass the copy ends
    /// (`worth_copying`), and rows whose pitches and offsets meet the texture copies' alignment.
    /// False where it records nothing.
    #[allow(clippy::too_many_arguments)]
    pub fn copy_blocks(
        &mut self,
        src: &wgpu::Buffer,
        src_offset: usize,
        src_stride: usize,
        dst: &wgpu::Buffer,
        dst_offset: usize,
        dst_stride: usize,
        len: usize,
        rows: usize,
    ) -> bool {
        if !self.variants.copies || !self.worth_copying(rows * len) {
            return false;
        }
        let pitch = wgpu::COPY_BYTES_PER_ROW_ALIGNMENT as usize / 4;
        let bounce = rows > 1;
        if bounce
            && !(len.is_multiple_of(4)
                && src_stride.is_multiple_of(pitch)
                && dst_stride.is_multiple_of(pitch)
                && src_offset.is_multiple_of(4)
                && dst_offset.is_multiple_of(4)
                && self.fits_texture(len / 4, rows))
        {
            return false;
        }
        let bounce = bounce.then(|| self.packed_texture(len / 4, rows, BOUNCE_SLOT).0);
        self.out.push(Command::Blocks(BlockCopy {
            src: src.clone(),
            src_offset: 4 * src_offset as u64,
            src_pitch: u(4 * src_stride),
            dst: dst.clone(),
            dst_offset: 4 * dst_offset as u64,
            dst_pitch: u(4 * dst_stride),
            row_bytes: u(4 * len),
            rows: u(rows),
            bounce,
        }));
        true
    }

    /// A copy of `rows` rows of `width` texels from the start of `src` into `texture`.
    fn copy_rows(&mut self, src: wgpu::Buffer, texture: wgpu::Texture, width: usize, rows: usize) {
        self.out.push(Command::Copy(TextureCopy::plain(src, texture, width, rows)));
    }

    /// The buffer of the `a` of the GLU folded into the node being lowered (`epilogue.rs`), or
    /// the stand-in where there is none (the binding is in every layout).
    pub fn glu_a(&self) -> wgpu::Buffer {
        self.epilogues.glu(self.current).map_or_else(|| self.dummy.clone(), |g| self.loc(g.a).buf().clone())
    }

    /// Where node `i`'s value lives (a node made before the one being lowered).
    pub fn loc(&self, i: usize) -> &Loc {
        self.locs[i].as_ref().expect("a node made earlier is placed")
    }

    /// The graph input whose buffer node `i` is (itself, or through reshapes), if any.
    pub fn input_root(&self, mut i: usize) -> Option<usize> {
        loop {
            match self.graph.nodes[i].op {
                Op::Input { .. } => return Some(i),
                Op::Reshape => i = self.graph.nodes[i].inputs[0],
                _ => return None,
            }
        }
    }

    /// As `pack_texture` for graph input `node`, in a texture of its own, packed at its first use
    /// only.
    pub fn pack_input_texture(&mut self, node: usize, src: wgpu::Buffer, k: usize, width: usize, rows: usize) -> wgpu::TextureView {
        let (texture, view, made) = self.node_texture(node, width, rows, "sgwam.input_texture");
        if made {
            self.fill_rows(src, texture, view.clone(), k, width, rows);
        }
        view
    }

    /// The texture of an operand that a kernel reads whole (a norm's or conv's weights): copied
    /// once at compile time for a weight, once per run for a graph input, else before each use
    /// (in the packed texture of `slot`). `copies_rows(k, width)` must hold.
    pub fn operand_texture(&mut self, node: usize, src: wgpu::Buffer, k: usize, width: usize, rows: usize, slot: u8) -> wgpu::TextureView {
        let mut root = node;
        while matches!(self.graph.nodes[root].op, Op::Reshape) {
            root = self.graph.nodes[root].inputs[0];
        }
        match self.graph.nodes[root].op {
            Op::Weight { .. } | Op::Constant { .. } => self.weight_texture(root, src, k, width, rows),
            Op::Input { .. } => self.pack_input_texture(root, src, k, width, rows),
            _ => self.pack_texture(src, k, width, rows, slot),
        }
    }

    /// A weight's rows (`k` = 4·width values each, `copies_rows`) in a texture of their own,
    /// copied once when the graph is compiled (`setup`), not on every run.
    fn weight_texture(&mut self, node: usize, src: wgpu::Buffer, k: usize, width: usize, rows: usize) -> wgpu::TextureView {
        debug_assert!(self.copies_rows(k, width), "a weight texture is filled by a copy");
        let (texture, view, made) = self.node_texture(node, width, rows, "sgwam.weight_texture");
        if made {
            self.setup.push(TextureCopy::plain(src, texture, width, rows));
        }
        view
    }

    /// The texture of its own (`input_textures`) of graph input or weight `node`, width × rows
    /// texels, and whether this call made it (and so must fill it).
    fn node_texture(&mut self, node: usize, width: usize, rows: usize, label: &str) -> (wgpu::Texture, wgpu::TextureView, bool) {
        if let Some((t, v)) = self.input_textures.get(&(node, width, rows)) {
            return (t.clone(), v.clone(), false);
        }
        let t = pool::create_texture(&self.gpu.device, &self.gpu.counters, width, rows, wgpu::TextureFormat::Rgba32Float, label);
        let v = t.create_view(&Default::default());
        self.input_textures.insert((node, width, rows), (t.clone(), v.clone()));
        (t, v, true)
    }

    /// `src` ([rows, k] f32) into the width × rows texture (`texture`, `view`): `fill_texture`.
    fn fill_rows(&mut self, src: wgpu::Buffer, texture: wgpu::Texture, view: wgpu::TextureView, k: usize, width: usize, rows: usize) {
        let p = LinearTexParams { m: u(rows), k: u(k), k4p: u(width), mp: u(rows), ..Default::default() };
        self.fill_texture(src, texture, view, p);
    }

    /// x [p.m, p.k] (`src`) into the k4p × mp texture (`texture`, `view`): by a device copy where
    /// its rows are texture rows (`copies_rows`; rows m..mp keep what they held, which feeds only
    /// output rows that are never stored), else by pack_x (zeros past k and m).
    pub fn fill_texture(&mut self, src: wgpu::Buffer, texture: wgpu::Texture, view: wgpu::TextureView, p: LinearTexParams) {
        if self.copies_rows(p.k as usize, p.k4p as usize) {
            self.copy_rows(src, texture, p.k4p as usize, p.m as usize);
        } else {
            self.push_pack_x(src, view, p);
        }
    }

    /// pack_x of x [p.m, p.k] (`src`) into the k4p × mp texture `view`: pack_x4 (vec4 loads)
    /// where k % 4 == 0.
    fn push_pack_x(&mut self, src: wgpu::Buffer, view: wgpu::TextureView, p: LinearTexParams) {
        let (entry, binding) = if p.k.is_multiple_of(4) { (Entry::PackX4, 10) } else { (Entry::PackX, 7) };
        let groups = [p.k4p.div_ceil(64), p.mp, 1];
        self.push_tex(KernelKey::new(entry), vec![(binding, src)], vec![(8, view)], Params::of(&p), groups);
    }

    pub fn push_tex(
        &mut self,
        key: KernelKey,
        binds: Vec<(u32, wgpu::Buffer)>,
        textures: Vec<(u32, wgpu::TextureView)>,
        params: Params,
        groups: [u32; 3],
    ) {
        // A lowering bug, not bad input: the entry would read another struct's bytes.
        assert_eq!(key.entry.params().name, params.layout.name, "parameters of {:?}", key.entry);
        self.out.push(Command::Dispatch(Box::new(Dispatch { key, binds, textures, params, groups })));
    }
}

/// Lowers one computed node given its inputs' and output's locations.
pub fn lower(cx: &mut LowerCx, node: &Node, shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> Result<()> {
    match &node.op {
        Op::Linear { .. } => linear::lower_linear(cx, node, shapes, ins, out),
        Op::MatMul { trans_b } => linear::lower_matmul(cx, *trans_b, shapes, ins, out),
        Op::Attention(cfg) => attention::lower(cx, cfg, node, shapes, ins, out),
        Op::Softmax | Op::RmsNorm { .. } | Op::LayerNorm { .. } | Op::Modulate { .. } => norm::lower(cx, node, shapes, ins, out),
        Op::Unary(_) | Op::Glu(_) | Op::Binary(_) | Op::Affine { .. } | Op::GatedResidual => elementwise::lower(cx, node, shapes, ins, out),
        Op::Rope(cfg) => rope::lower(cx, node.inputs[0], cfg, shapes, ins, out),
        Op::Gather | Op::Permute { .. } | Op::Slice { .. } | Op::Concat { .. } => copy::lower(cx, node, shapes, ins, out),
        Op::CausalConv1d { silu } => conv1d::lower(cx, node, *silu, shapes, ins, out),
        Op::GatedDeltaRule(cfg) => deltanet::lower(cx, node, cfg, shapes, ins, out),
        Op::Conv3d(cfg) => conv3d::lower_conv(cx, node, cfg, shapes, ins, out),
        Op::SpaceToDepth { .. } | Op::DepthToSpace { .. } => conv3d::lower_space(cx, node, shapes, ins, out),
        Op::EulerStep { .. } | Op::TimestepSinusoid { .. } => sampler::lower(cx, node, shapes, ins, out),
        Op::Input { .. } | Op::Weight { .. } | Op::Constant { .. } | Op::Reshape => Ok(()),
    }
}
