//! Fused attention: one dispatch, keys/values read in place from one or two segments.

use super::params::{kernel_params, u};
use super::{Loc, LowerCx, Params};
use crate::backend::wgpu::pipelines::{Entry, KernelKey};
use crate::backend::wgpu::variants::Tiling;
use crate::error::Result;
use crate::graph::{AttnCfg, MaskKind, Node};

kernel_params! {
    /// q [batch, lq, n_heads·head_dim]; keys/values in segments of l1 and l2
    /// rows (l2 = 0 for one); mask_kind 0 none, 1 full, 2 keys, 3 head bias,
    /// 4 head bias + keys; flags are 0 or 1.
    pub struct AttentionParams {
        batch: u32,
        lq: u32,
        l1: u32,
        l2: u32,
        n_heads: u32,
        n_kv_heads: u32,
        head_dim: u32,
        scale: f32,
        causal: u32,
        mask_kind: u32,
        mask_batched: u32,
        /// Row r of q, k and v (segment 1), k2 and v2 starts at offset + r·stride: a view read
        /// in place (`views.rs`, `Views::rows`), else 0 and the row's width. O is plain.
        q_offset: u32,
        q_stride: u32,
        k_offset: u32,
        k_stride: u32,
        v_offset: u32,
        v_stride: u32,
        k2_offset: u32,
        k2_stride: u32,
        v2_offset: u32,
        v2_stride: u32,
    }
}

pub fn lower(cx: &mut LowerCx, cfg: &AttnCfg, node: &Node, shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> Result<()> {
    if cfg.head_dim > 256 {
        crate::bail!(Unsupported, "attention head_dim {} > 256", cfg.head_dim);
    }
    let (b, lq) = (shapes[0][0], shapes[0][1]);
    let l1 = shapes[1][1];
    let (k2, v2, l2, mi) = if cfg.two_segments {
        (ins[3].buf().clone(), ins[4].buf().clone(), shapes[3][1], 5)
    } else {
        (cx.dummy.clone(), cx.dummy.clone(), 0, 3)
    };
    let (mask, kind, batched) = match cfg.mask {
        MaskKind::None => (cx.dummy.clone(), 0, false),
        MaskKind::Full => (ins[mi].buf().clone(), 1, shapes[mi][0] > 1),
        MaskKind::Keys => (ins[mi].buf().clone(), 2, true),
        MaskKind::HeadBias => (ins[mi].buf().clone(), 3, shapes[mi][0] > 1),
        MaskKind::HeadBiasKeys => (ins[mi].buf().clone(), 4, shapes[mi][0] > 1),
    };
    let kmask = if cfg.mask == MaskKind::HeadBiasKeys { ins[mi + 1].buf().clone() } else { cx.dummy.clone() };
    // Each operand's rows where it is a view read in place (q [B, Lq, H·d], k and v [B, L, Hkv·d]).
    let kv_row = cfg.n_kv_heads * cfg.head_dim;
    let row_of = |at: usize, row: usize| if at < node.inputs.len() { cx.views.rows(node.inputs[at], row) } else { (0, row) };
    let (q, k, v) = (row_of(0, cfg.n_heads * cfg.head_dim), row_of(1, kv_row), row_of(2, kv_row));
    let (k2_, v2_) = if cfg.two_segments { (row_of(3, kv_row), row_of(4, kv_row)) } else { ((0, kv_row), (0, kv_row)) };
    // K/V rows a texture can take: plain, or a view whose rows its copy reads in place.
    let kv_tex = [k, v, k2_, v2_].iter().all(|&r| r == (0, kv_row) || LowerCx::view_copies_rows(cx.variants, r.0, r.1));
    let params = Params::of(&AttentionParams {
        batch: u(b),
        lq: u(lq),
        l1: u(l1),
        l2: u(l2),
        n_heads: u(cfg.n_heads),
        n_kv_heads: u(cfg.n_kv_heads),
        head_dim: u(cfg.head_dim),
        scale: cfg.scale,
        causal: cfg.causal.into(),
        mask_kind: kind,
        mask_batched: batched.into(),
        q_offset: u(q.0),
        q_stride: u(q.1),
        k_offset: u(k.0),
        k_stride: u(k.1),
        v_offset: u(v.0),
        v_stride: u(v.1),
        k2_offset: u(k2_.0),
        k2_stride: u(k2_.1),
        v2_offset: u(v2_.0),
        v2_stride: u(v2_.1),
    });
    let binds = vec![
        (1, ins[0].buf().clone()),
        (2, ins[1].buf().clone()),
        (3, ins[2].buf().clone()),
        (4, k2),
        (5, v2),
        (6, mask),
        (7, out.clone()),
        (8, kmask),
        // A folded GLU's a (`epilogue.rs`; the stand-in without).
        (13, cx.glu_a()),
    ];
    let glu_code = cx.epilogues.glu_param(cx.current);
    let glu = |key: KernelKey| key.with_set("ATT_GLU", glu_code);
    let rows = b * cfg.n_heads * lq;
    // Loop iterations one invocation runs (an upper estimate), per variant: a CPU adapter whose
    // driver ends loops after a shared budget (gallivm) must not get a kernel that exceeds it.
    let (lt, d) = ((l1 + l2) as u64, cfg.head_dim as u64);
    let iters_row = lt * (2 * d + 1) + 2 * d;
    let iters_row4 = lt * (d / 2 + 1) + d;
    let iters_wg = lt.div_ceil(64) * (d + 64 + 32) + 8;
    let bk = flash_keys_per_tile(cfg.head_dim / 4) as u64;
    let iters_flash = lt.div_ceil(bk) * (bk * (d / 2 + 2) + bk * d / 256 + d / 4 + 2) + d;
    // The texture kernel attn_tex_sg8 shares each K/V texel load across a subgroup of exactly
    // LANES = `cpu_lanes` (8, or 16 with llvmpipe's 512-bit vectors); its only loop is over
    // blocks of LANES keys (shaders/gen/attention_cpu.py).
    let iters_tex = |lanes: u32| lt.div_ceil(lanes as u64) + 64;
    // The textures are packed from plain K/V rows, or copied from a view's rows (`views.rs`
    // leaves K/V copies where this kernel may run and a copy cannot read them:
    // `LowerCx::attention_reads_kv_views`).
    let tex = cx.variants.textures && cfg.head_dim.is_multiple_of(4) && kv_tex;
    if let Some(lanes) = cx.cpu_lanes().filter(|&n| tex && cx.fits_loop_budget(iters_tex(n))) {
        if let Some(views) = pack_kv_textures(cx, cfg, node, b, l1, l2, ins)? {
            if b * cfg.n_heads > cx.max_groups as usize {
                crate::bail!(Device, "attention: batch × heads = {} exceeds the workgroup grid limit", b * cfg.n_heads);
            }
            let key = KernelKey::new(Entry::AttnTexSg8).with("ATT_D4", u(cfg.head_dim / 4)).with("LANES", lanes);
            let tex = views.into_iter().enumerate().map(|(s, v)| (9 + s as u32, v)).collect();
            // K and V come from the textures; their buffers are not bindings of this kernel.
            let binds = binds.into_iter().filter(|(i, _)| !(2..=5).contains(i)).collect();
            cx.push_tex(glu(key), binds, tex, params, [u(lq).div_ceil(lanes), (b * cfg.n_heads) as u32, 1]);
            return Ok(());
        }
    }
    let wg = || (KernelKey::new(Entry::AttnWg).subgroups(cx.variants.use_subgroups()), cx.grid(rows));
    let row = |entry: Entry| -> Result<(KernelKey, [u32; 3])> {
        if b * cfg.n_heads > cx.max_groups as usize {
            crate::bail!(Device, "attention: batch × heads = {} exceeds the workgroup grid limit", b * cfg.n_heads);
        }
        Ok((KernelKey::new(entry), [lq.div_ceil(64) as u32, (b * cfg.n_heads) as u32, 1]))
    };
    let flash = gpu_entry(cx.variants.flash, lq, cfg.head_dim, cx.gpu.adapter.max_workgroup_storage) == Entry::AttnFlash;
    let (key, groups) = match cx.variants.tiling {
        Tiling::Gpu if flash && cx.fits_loop_budget(iters_flash) => {
            let (key, groups) = row(Entry::AttnFlash)?;
            let d4 = cfg.head_dim / 4;
            (key.with("ATT_D4", u(d4)).with("ATT_BK", u(flash_keys_per_tile(d4))), groups)
        }
        Tiling::Gpu if cx.fits_loop_budget(iters_wg) => wg(),
        Tiling::Cpu if cfg.head_dim.is_multiple_of(4) && cx.fits_loop_budget(iters_row4) => {
            let (key, groups) = row(Entry::AttnRow4)?;
            (key.with("ATT_D4", u(cfg.head_dim / 4)), groups)
        }
        Tiling::Cpu | Tiling::Naive if cx.fits_loop_budget(iters_row) => row(Entry::AttnRow)?,
        Tiling::Cpu | Tiling::Naive if cx.fits_loop_budget(iters_wg) => wg(),
        _ => crate::bail!(
            Unsupported,
            "attention over {lt} keys × head_dim {d} needs more shader loop iterations than this driver allows per invocation ({:?})",
            cx.loop_budget
        ),
    };
    cx.push(glu(key), binds, params, groups);
    Ok(())
}

/// Fewest queries for which the GPU tiling takes `attn_flash`: a workgroup holds 64 queries, so
/// shorter query sequences (the action expert's 37, a decode step's 1) would leave most of its
/// invocations idle and run one workgroup per head, where `attn_wg`'s workgroup per query fills
/// the GPU.
pub const FLASH_MIN_QUERIES: usize = 64;

/// Largest head_dim for `attn_flash`: one invocation keeps its query's q and output in 2·d
/// registers (d = 128: 256 floats); beyond that they spill, and `attn_wg` (the head dims spread
/// over a workgroup) serves.
pub const FLASH_MAX_HEAD_DIM: usize = 128;

/// Workgroup memory `attn_flash` needs: K and V tiles of 512 vec4s each.
pub const FLASH_WORKGROUP_BYTES: u32 = 2 * 512 * 16;

/// The GPU tiling's attention kernel for `lq` queries of head_dim `d` on an adapter with
/// `storage` bytes of workgroup memory, `flash` as the variant allows it (public for the
/// conformance suite's coverage check).
pub fn gpu_entry(flash: bool, lq: usize, d: usize, storage: u32) -> Entry {
    if flash && lq >= FLASH_MIN_QUERIES && d.is_multiple_of(4) && d <= FLASH_MAX_HEAD_DIM && storage >= FLASH_WORKGROUP_BYTES {
        Entry::AttnFlash
    } else {
        Entry::AttnWg
    }
}

/// Keys per K/V tile of `attn_flash` for d4 = head_dim / 4: as many as fill its 512-vec4 tiles,
/// at most 32 (each invocation keeps a tile's scores in registers).
pub fn flash_keys_per_tile(d4: usize) -> usize {
    (512 / d4.max(1)).min(32)
}

/// Packs K and V of each segment into rgba32float textures for `attn_tex_sg8` (pack_x of the texture
/// linears: texel (t, row) = values 4t..4t+3 of the row); views in binding order K1 V1 K2 V2, the
/// second segment's bound to the first's when absent. K and V that are graph inputs (the cached
/// video K/V every action step reads) are packed once per run, not per attention. None where a
/// texture would exceed the device's 2-D size or the pack's grid: the buffer kernels serve those.
#[allow(clippy::too_many_arguments)]
fn pack_kv_textures(
    cx: &mut LowerCx,
    cfg: &AttnCfg,
    node: &Node,
    b: usize,
    l1: usize,
    l2: usize,
    ins: &[&Loc],
) -> Result<Option<Vec<wgpu::TextureView>>> {
    let width = cfg.n_kv_heads * cfg.head_dim / 4;
    if !cx.fits_packed_texture(width, b * l1) || (cfg.two_segments && !cx.fits_packed_texture(width, b * l2)) {
        return Ok(None);
    }
    let mut segs = vec![(1, l1, 0u8), (2, l1, 1u8)];
    if cfg.two_segments {
        segs.push((3, l2, 2));
        segs.push((4, l2, 3));
    }
    let mut views = vec![];
    for (at, l, slot) in segs {
        let src = ins[at].buf().clone();
        let (offset, stride) = cx.views.rows(node.inputs[at], 4 * width);
        views.push(match cx.input_root(node.inputs[at]) {
            _ if (offset, stride) != (0, 4 * width) => cx.pack_view_texture(src, offset, stride, width, b * l, slot),
            Some(input) => cx.pack_input_texture(input, src, 4 * width, width, b * l),
            None => cx.pack_texture(src, 4 * width, width, b * l, slot),
        });
    }
    if !cfg.two_segments {
        views.push(views[0].clone());
        views.push(views[1].clone());
    }
    Ok(Some(views))
}
