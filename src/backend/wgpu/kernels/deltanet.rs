//! Gated delta rule. GPUs run the chunked WY form (`gdr_chunk`, workgroup memory, chunk 64,
//! dk ≤ 128); CPU adapters, the naive tiling and larger key heads run the per-column recurrence
//! (`gdr_seq`, no workgroup memory; on llvmpipe with textures `gdr_tex4`, and with subgroups of
//! 8 or 16 and whole subgroups of value columns `gdr_sg8`, q and k shared by broadcasts). Where the
//! driver caps a shader's loop iterations (`Gpu::loop_budget`: gallivm silently ends them) and
//! one dispatch over the whole sequence would exceed the cap, the sequence is split into
//! segments, one dispatch each, that carry the recurrent state in a scratch buffer: the result
//! is the same as one dispatch, never a kernel that stops early.

use super::params::{kernel_params, u};
use super::{Loc, LowerCx, Params};
use crate::backend::wgpu::pipelines::{Entry, KernelKey};
use crate::backend::wgpu::variants::Tiling;
use crate::error::Result;
use crate::graph::{DeltaCfg, Node};

kernel_params! {
    /// qkv [batch, len, 2·n_k_heads·k_dim + n_v_heads·v_dim] (`DeltaCfg`'s names).
    pub struct GatedDeltaParams {
        batch: u32,
        len: u32,
        n_k_heads: u32,
        n_v_heads: u32,
        k_dim: u32,
        v_dim: u32,
        /// The tokens [t0, t1) of every row this dispatch runs (a segment of `len`).
        t0: u32,
        t1: u32,
        /// Token bt's a and b rows at a_offset + bt·a_stride, b_offset + bt·b_stride (views read
        /// in place, `Views::rows`; else 0 and n_v_heads).
        a_offset: u32,
        a_stride: u32,
        b_offset: u32,
        b_stride: u32,
    }
}

/// Value columns per workgroup of `gdr_chunk` (`DVT` in shaders/deltanet.wgsl).
pub const CHUNK_COLS: usize = 8;
/// Largest key head dim of `gdr_chunk` (`MAXDK`) and of `gdr_seq` (its register array).
pub const CHUNK_MAX_DK: usize = 128;
pub const SEQ_MAX_DK: usize = 256;

/// Loop iterations one invocation of `gdr_seq` runs for `tokens` tokens (upper estimate,
/// state load and store included; gallivm also counts each loop's exit test, hence + 4).
fn seq_iterations(tokens: u64, dk: u64) -> u64 {
    tokens * (2 * dk + 4) + 3 * dk + 64
}

/// Loop iterations one invocation of `gdr_sg8` runs for `tokens` tokens, at 8 lanes or 16: its
/// only loop is the one over tokens (the key dims are written out, and the lane count changes
/// only which broadcasts are compiled in), plus margin for the exit tests. (llvmpipe runs
/// subgroupAdd as a loop over the lanes in the code it generates, not a shader loop: it does
/// not count against the cap, which the one-dispatch test at 10000 tokens shows.)
fn sg8_iterations(tokens: u64) -> u64 {
    tokens + 64
}

/// Loop iterations one invocation of `gdr_chunk` runs for `chunks` chunks of 64 tokens.
fn chunk_iterations(chunks: u64, dk: u64) -> u64 {
    let ch = CHUNK as u64;
    chunks * (3 * dk + ch * ch / 2 + 3 * (ch * ch / 256) * dk + 4 * ch + 64) + 64 + 2 * dk
}

/// Tokens per chunk of `gdr_chunk` (`CH`).
const CHUNK: usize = 64;

pub fn lower(cx: &mut LowerCx, node: &Node, cfg: &DeltaCfg, shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> Result<()> {
    if cfg.k_dim > SEQ_MAX_DK {
        crate::bail!(Unsupported, "gated delta rule with key head dim {} > {SEQ_MAX_DK}", cfg.k_dim);
    }
    let (b, l) = (shapes[0][0], shapes[0][1]);
    let dk = cfg.k_dim as u64;
    let chunked = cx.variants.tiling == Tiling::Gpu && cfg.k_dim <= CHUNK_MAX_DK;
    // CPU adapters: the vec4 form, where q and k rows are whole vec4s.
    let width = 2 * cfg.n_k_heads * cfg.k_dim + cfg.n_v_heads * cfg.v_dim;
    let seq4 = !chunked && cx.variants.tiling == Tiling::Cpu && cfg.k_dim.is_multiple_of(4) && width.is_multiple_of(4);
    // With textures, q and k come from QKV packed into one (gdr_tex4), where it fits; with
    // subgroups of LANES = 8 or 16 and whole subgroups of value columns, shared by broadcasts
    // (gdr_sg8 with LANES set).
    let tex = seq4 && cx.variants.textures && cx.fits_packed_texture(width / 4, b * l);
    let sg_lanes = cx.cpu_lanes().filter(|&n| tex && cfg.v_dim.is_multiple_of(n as usize));
    let sg8 = sg_lanes.is_some();
    // Tokens per dispatch: all of them, or as many as fit the driver's loop budget.
    let segment = match (chunked, cx.loop_budget) {
        (_, None) => l,
        (true, Some(_)) => {
            let chunks = (1..=l.div_ceil(CHUNK) as u64).take_while(|&c| cx.fits_loop_budget(chunk_iterations(c, dk))).last();
            chunks.map_or(0, |c| c as usize * CHUNK)
        }
        (false, Some(budget)) if sg8 => budget.saturating_sub(sg8_iterations(0)) as usize,
        (false, Some(budget)) => (budget.saturating_sub(seq_iterations(0, dk)) / (2 * dk + 4)) as usize,
    };
    if segment == 0 {
        crate::bail!(
            Unsupported,
            "gated delta rule with key head dim {dk}: not even one {} fits this driver's loop budget ({:?} iterations per invocation)",
            if chunked { "chunk of 64 tokens" } else { "token" },
            cx.loop_budget
        );
    }
    let qkv_texture = if tex { Some(cx.pack_texture(ins[0].buf().clone(), width, width / 4, b * l, 4)) } else { None };
    let segments = l.div_ceil(segment).max(1);
    // The state carried between segments: [B, nv, dv, dk] f32, only where there are several.
    let state = if segments > 1 {
        let bytes = (b * cfg.n_v_heads * cfg.v_dim * cfg.k_dim * 4) as u64;
        let buf = crate::backend::wgpu::pool::create(
            &cx.gpu.device,
            &cx.gpu.counters,
            bytes,
            crate::backend::wgpu::pool::USAGE,
            "sgwam.gdr_state",
        );
        cx.scratch.push(buf.clone());
        buf
    } else {
        cx.dummy.clone()
    };
    let binds: Vec<(u32, wgpu::Buffer)> =
        (0..5).map(|i| (i as u32 + 1, ins[i].buf().clone())).chain([(6, out.clone()), (7, state)]).collect();
    let (a_offset, a_stride) = cx.views.rows(node.inputs[1], cfg.n_v_heads);
    let (b_offset, b_stride) = cx.views.rows(node.inputs[2], cfg.n_v_heads);
    for s in 0..segments {
        let params = Params::of(&GatedDeltaParams {
            a_offset: u(a_offset),
            a_stride: u(a_stride),
            b_offset: u(b_offset),
            b_stride: u(b_stride),
            batch: u(b),
            len: u(l),
            n_k_heads: u(cfg.n_k_heads),
            n_v_heads: u(cfg.n_v_heads),
            k_dim: u(cfg.k_dim),
            v_dim: u(cfg.v_dim),
            t0: u(s * segment),
            t1: u(((s + 1) * segment).min(l)),
        });
        if chunked {
            let g = cx.grid(b * cfg.n_v_heads * cfg.v_dim.div_ceil(CHUNK_COLS));
            cx.push(KernelKey::new(Entry::GdrChunk), binds.clone(), params, g);
        } else {
            let g = cx.grid((b * cfg.n_v_heads * cfg.v_dim).div_ceil(64));
            if let Some(view) = &qkv_texture {
                let key = match sg_lanes {
                    Some(lanes) => KernelKey::new(Entry::GdrSg8).with("LANES", lanes),
                    None => KernelKey::new(Entry::GdrTex4),
                };
                let key = key.with("GDR_DK4", u(cfg.k_dim / 4));
                cx.push_tex(key, binds.clone(), vec![(9, view.clone())], params, g);
            } else if seq4 {
                let key = KernelKey::new(Entry::GdrSeq4).with("GDR_DK4", u(cfg.k_dim / 4));
                let binds = binds.iter().cloned().chain([(8, ins[0].buf().clone())]).collect();
                cx.push(key, binds, params, g);
            } else {
                cx.push(KernelKey::new(Entry::GdrSeq), binds.clone(), params, g);
            }
        }
    }
    Ok(())
}
