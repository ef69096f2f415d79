//! Gated delta rule: one dispatch. GPUs run the chunked WY form (`gdr_chunk`,
//! workgroup memory, chunk 64, dk ≤ 128); CPU adapters, the naive tiling and
//! larger key heads run the per-column recurrence (`gdr_seq`, no workgroup memory), unless its
//! loop count exceeds the driver's budget (`Gpu::loop_budget`), where the chunked form is used.

use super::params::{kernel_params, u};
use super::{Loc, LowerCx, Params};
use crate::backend::wgpu::pipelines::{Entry, KernelKey};
use crate::backend::wgpu::variants::Tiling;
use crate::error::Result;
use crate::graph::DeltaCfg;

kernel_params! {
    /// qkv [batch, len, 2·n_k_heads·k_dim + n_v_heads·v_dim] (`DeltaCfg`'s names).
    pub struct GatedDeltaParams {
        batch: u32,
        len: u32,
        n_k_heads: u32,
        n_v_heads: u32,
        k_dim: u32,
        v_dim: u32,
    }
}

/// Value columns per workgroup of `gdr_chunk` (`DVT` in shaders/deltanet.wgsl).
pub const CHUNK_COLS: usize = 8;
/// Largest key head dim of `gdr_chunk` (`MAXDK`) and of `gdr_seq` (its register array).
pub const CHUNK_MAX_DK: usize = 128;
pub const SEQ_MAX_DK: usize = 256;

pub fn lower(cx: &mut LowerCx, cfg: &DeltaCfg, shapes: &[&[usize]], ins: &[&Loc], out: &wgpu::Buffer) -> Result<()> {
    if cfg.k_dim > SEQ_MAX_DK {
        crate::bail!(Unsupported, "gated delta rule with key head dim {} > {SEQ_MAX_DK}", cfg.k_dim);
    }
    let (b, l) = (shapes[0][0], shapes[0][1]);
    let params = Params::of(&GatedDeltaParams {
        batch: u(b),
        len: u(l),
        n_k_heads: u(cfg.n_k_heads),
        n_v_heads: u(cfg.n_v_heads),
        k_dim: u(cfg.k_dim),
        v_dim: u(cfg.v_dim),
    });
    let binds: Vec<(u32, wgpu::Buffer)> = (0..5).map(|i| (i as u32 + 1, ins[i].buf().clone())).chain([(6, out.clone())]).collect();
    // Loop iterations per invocation (upper estimates): gallivm ends a shader's loops after a
    // shared budget, so on such a driver pick the variant that fits, or refuse.
    let (lu, dk) = (l as u64, cfg.k_dim as u64);
    let iters_seq = lu * (2 * dk + 1) + dk;
    let ch = 64u64;
    let iters_chunk = lu.div_ceil(ch) * (3 * dk + ch * ch / 2 + 3 * (ch * ch / 256) * dk + 4 * ch + 64) + 64;
    let chunk_ok = cfg.k_dim <= CHUNK_MAX_DK && cx.fits_loop_budget(iters_chunk);
    let chunked = match cx.variants.tiling {
        Tiling::Gpu if chunk_ok => true,
        _ if cx.fits_loop_budget(iters_seq) => false,
        _ if chunk_ok => true,
        _ => crate::bail!(
            Unsupported,
            "gated delta rule over {l} tokens × key head dim {dk} needs more shader loop iterations than this driver allows per invocation ({:?})",
            cx.loop_budget
        ),
    };
    if chunked {
        let groups = b * cfg.n_v_heads * cfg.v_dim.div_ceil(CHUNK_COLS);
        let g = cx.grid(groups);
        cx.push(KernelKey::new(Entry::GdrChunk), binds, params, g);
    } else {
        let g = cx.grid((b * cfg.n_v_heads * cfg.v_dim).div_ceil(64));
        cx.push(KernelKey::new(Entry::GdrSeq), binds, params, g);
    }
    Ok(())
}
