//! The Qwen3.5 vision tower (`model.visual.*`): patch embed (the Conv3d as a
//! linear), learned position embedding resampled bilinearly (align_corners) to
//! each image's grid, 2-D rotary, pre-LayerNorm blocks with attention inside each
//! frame, GELU MLP, and the 2×2 patch merger. Several images per call.

use std::collections::HashMap;

use crate::bail;
use crate::error::Result;
use crate::graph::{AttnCfg, GraphBuilder, MaskKind, RopeCfg, RopePairing, Unary, Var};
use crate::weights::WeightStore;

use super::config::{VisionAct, VisionConfig};
use super::positions::{interp_matrix, vision_rope_tables};

/// Name under which `prepare_weights` stores the patch-embed Conv3d kernel
/// flattened to a linear weight [hidden, C·tp·p·p] (with its bias).
pub const PATCH_LINEAR: &str = "patch_embed.proj_linear";

/// The LayerNorm eps of every vision norm (upstream hard-codes 1e-6).
pub const LN_EPS: f32 = 1e-6;

/// Adds the derived tensors the vision graph reads: the Conv3d patch kernel
/// `{prefix}.patch_embed.proj.weight` [D, C, tp, p, p] viewed as the linear weight
/// `{prefix}.patch_embed.proj_linear.weight` [D, C·tp·p·p] (its (c, t, y, x) flatten
/// order is the pixel row order), and its bias. Idempotent; shape-only entries stay
/// shape-only.
pub fn prepare_weights(store: &mut WeightStore, cfg: &VisionConfig) -> Result<()> {
    let conv = format!("{}.patch_embed.proj.weight", cfg.prefix);
    let shape = [cfg.hidden_size, cfg.in_channels, cfg.temporal_patch_size, cfg.patch_size, cfg.patch_size];
    let w = store.get_shaped(&conv, &shape)?.clone();
    let flat = [cfg.hidden_size, cfg.patch_dim()];
    let wname = format!("{}.{PATCH_LINEAR}.weight", cfg.prefix);
    if w.has_data() {
        store.insert_bytes(&wname, w.dtype, &flat, w.bytes()?.to_vec());
    } else {
        store.insert_meta(&wname, w.dtype, &flat);
    }
    let bias = format!("{}.patch_embed.proj.bias", cfg.prefix);
    let b = store.get_shaped(&bias, &[cfg.hidden_size])?.clone();
    let bname = format!("{}.{PATCH_LINEAR}.bias", cfg.prefix);
    if b.has_data() {
        store.insert_bytes(&bname, b.dtype, &[cfg.hidden_size], b.bytes()?.to_vec());
    } else {
        store.insert_meta(&bname, b.dtype, &[cfg.hidden_size]);
    }
    Ok(())
}

/// The checkpoint tensor a graph weight comes from: the derived patch-embed linear
/// (`prepare_weights`) is the Conv3d kernel `patch_embed.proj.*`; every other weight is itself.
pub fn checkpoint_name(cfg: &VisionConfig, name: &str, shape: &[usize]) -> (String, Vec<usize>) {
    let linear = format!("{}.{PATCH_LINEAR}.", cfg.prefix);
    match name.strip_prefix(&linear) {
        Some("weight") => (
            format!("{}.patch_embed.proj.weight", cfg.prefix),
            vec![cfg.hidden_size, cfg.in_channels, cfg.temporal_patch_size, cfg.patch_size, cfg.patch_size],
        ),
        Some(rest) => (format!("{}.patch_embed.proj.{rest}", cfg.prefix), shape.to_vec()),
        None => (name.to_string(), shape.to_vec()),
    }
}

/// Checks a grid list against the config; returns the total patch count.
pub fn check_grids(cfg: &VisionConfig, grids: &[[usize; 3]]) -> Result<usize> {
    let m = cfg.spatial_merge_size;
    if grids.is_empty() {
        bail!(Input, "vision tower: no image grids");
    }
    let mut n = 0;
    for (i, &[t, h, w]) in grids.iter().enumerate() {
        if t == 0 || h == 0 || w == 0 || h % m != 0 || w % m != 0 {
            bail!(Input, "image_grid_thw[{i}] = {:?}: t, h, w must be positive and h, w multiples of spatial_merge_size {m}", [t, h, w]);
        }
        n += t * h * w;
    }
    Ok(n)
}

fn p(cfg: &VisionConfig, name: &str) -> String {
    format!("{}.{name}", cfg.prefix)
}

/// The resampled position embedding of one (gh, gw) grid, [gh·gw, D] in
/// merge-block-major order: pe = (Wr ⊗ Wc)·P computed separably, rows first
/// (Wr [gh, side] × P viewed [side, side·D]) then columns (per grid row,
/// Wc [gw, side] × [side, D]).
fn pos_embed_grid(b: &mut GraphBuilder, cfg: &VisionConfig, table3: Var, gh: usize, gw: usize) -> Result<Var> {
    let (side, d, m) = (cfg.pos_side(), cfg.hidden_size, cfg.spatial_merge_size);
    let wr = b.constant(&format!("pos_interp_rows_{gh}"), &[1, gh, side], interp_matrix(gh, side))?;
    let rows = b.matmul(wr, table3, false)?; // [1, gh, side·D]
    let rows = b.reshape(rows, &[gh, side, d])?;
    let wc1 = interp_matrix(gw, side);
    let wc: Vec<f32> = (0..gh).flat_map(|_| wc1.iter().copied()).collect();
    let wc = b.constant(&format!("pos_interp_cols_{gh}x{gw}"), &[gh, gw, side], wc)?;
    let grid = b.matmul(wc, rows, false)?; // [gh, gw, D]
    let blocks = b.reshape(grid, &[gh / m, m, gw / m, m, d])?;
    let blocks = b.permute(blocks, &[0, 2, 1, 3, 4])?;
    b.reshape(blocks, &[gh * gw, d])
}

/// Per-frame attention: frames of equal length that follow each other run as one
/// batched attention; q, k, v are [1, N, D].
fn frame_attention(b: &mut GraphBuilder, cfg: &VisionConfig, q: Var, k: Var, v: Var, grids: &[[usize; 3]]) -> Result<Var> {
    let (d, nh, hd) = (cfg.hidden_size, cfg.num_heads, cfg.head_dim());
    let n: usize = grids.iter().map(|g| g[0] * g[1] * g[2]).sum();
    // Runs of equal frame length: (start row, frame length, frames).
    let mut runs: Vec<(usize, usize, usize)> = vec![];
    let mut row = 0;
    for &[t, h, w] in grids {
        let len = h * w;
        match runs.last_mut() {
            Some(r) if r.1 == len => r.2 += t,
            _ => runs.push((row, len, t)),
        }
        row += t * len;
    }
    let cfg_a = AttnCfg {
        n_heads: nh,
        n_kv_heads: nh,
        head_dim: hd,
        scale: (hd as f32).powf(-0.5),
        causal: false,
        mask: MaskKind::None,
        two_segments: false,
    };
    let mut outs = vec![];
    for &(start, len, frames) in &runs {
        let mut part = |x: Var| -> Result<Var> {
            let x = if runs.len() == 1 { x } else { b.slice(x, 1, start, len * frames)? };
            b.reshape(x, &[frames, len, d])
        };
        let (qs, ks, vs) = (part(q)?, part(k)?, part(v)?);
        let o = b.attention(qs, ks, vs, None, None, cfg_a)?;
        outs.push(b.reshape(o, &[1, frames * len, d])?);
    }
    let o = if outs.len() == 1 { outs[0] } else { b.concat(&outs, 1)? };
    b.reshape(o, &[n, d])
}

/// What the vision tower computed: the merger output and, for debugging, the
/// block input and every block's output.
pub struct VisionOut {
    /// [N/m², out_hidden]: the rows spliced into the text stream.
    pub image_embeds: Var,
    /// [N, D]: patch embed + position embedding (input of block 0).
    pub vision_input: Var,
    /// [N, D] per block.
    pub blocks: Vec<Var>,
}

/// The vision tower on `pixel_values` [N, C·tp·p·p] (rows of all images, in order)
/// for images of `grids` (t, gh, gw) in patches → image embeddings [N/m², out_hidden].
pub fn vision_tower(b: &mut GraphBuilder, cfg: &VisionConfig, pixel_values: Var, grids: &[[usize; 3]]) -> Result<Var> {
    Ok(vision_tower_full(b, cfg, pixel_values, grids)?.image_embeds)
}

/// `vision_tower` returning the intermediate values as well.
pub fn vision_tower_full(b: &mut GraphBuilder, cfg: &VisionConfig, pixel_values: Var, grids: &[[usize; 3]]) -> Result<VisionOut> {
    let n = check_grids(cfg, grids)?;
    let (d, nh, hd, m) = (cfg.hidden_size, cfg.num_heads, cfg.head_dim(), cfg.spatial_merge_size);
    if b.shape(pixel_values) != [n, cfg.patch_dim()] {
        bail!(
            Shape,
            "vision tower: pixel_values {:?}, expected [{n}, {}] for grids {grids:?} (C·tp·p·p = {}·{}·{}·{})",
            b.shape(pixel_values),
            cfg.patch_dim(),
            cfg.in_channels,
            cfg.temporal_patch_size,
            cfg.patch_size,
            cfg.patch_size
        );
    }
    b.scoped("visual", |b| {
        // Position embedding, one resampling per distinct grid, repeated per frame.
        let side = cfg.pos_side();
        let table = b.weight(&p(cfg, "pos_embed.weight"), &[side * side, d])?;
        let table3 = b.reshape(table, &[1, side, side * d])?;
        let mut per_grid: HashMap<(usize, usize), Var> = HashMap::new();
        let mut pieces = vec![];
        for &[t, gh, gw] in grids {
            let pe = match per_grid.get(&(gh, gw)) {
                Some(&v) => v,
                None => {
                    let v = b.scoped("pos_embed", |b| pos_embed_grid(b, cfg, table3, gh, gw))?;
                    per_grid.insert((gh, gw), v);
                    v
                }
            };
            pieces.extend(std::iter::repeat_n(pe, t));
        }
        let pe = if pieces.len() == 1 { pieces[0] } else { b.concat(&pieces, 0)? };
        // Patch embed (+ pos embed as the fused residual).
        let conv = p(cfg, "patch_embed.proj.weight");
        let lin = p(cfg, &format!("{PATCH_LINEAR}.weight"));
        if !b.weights().contains(&lin) {
            if b.weights().contains(&conv) {
                bail!(Weights, "{conv} is a Conv3d kernel: call qwen3_5::prepare_weights on the store first (it adds {lin})");
            }
            // Names the checkpoint tensors when absent; a recording builder records them
            // (and the derived `PATCH_LINEAR` pair below, which `prepare_weights` makes).
            b.weight(&conv, &[d, cfg.in_channels, cfg.temporal_patch_size, cfg.patch_size, cfg.patch_size])?;
            b.weight(&p(cfg, "patch_embed.proj.bias"), &[d])?;
        }
        let mut x = b.scoped("patch_embed", |b| b.linear_res(pixel_values, &p(cfg, PATCH_LINEAR), d, true, Some(pe)))?;
        let vision_input = x;
        // 2-D rotary tables over all patches.
        let (cos, sin) = vision_rope_tables(cfg, grids);
        let cos = b.constant("rope_cos", &[1, n, hd / 2], cos)?;
        let sin = b.constant("rope_sin", &[1, n, hd / 2], sin)?;
        let rope = RopeCfg { pairing: RopePairing::Half, n_heads: nh, head_dim: hd, rot_offset: 0, rot_dims: hd };
        let act = match cfg.hidden_act {
            VisionAct::GeluTanh => Unary::GeluTanh,
            VisionAct::GeluErf => Unary::GeluErf,
        };
        let mut blocks = vec![];
        for i in 0..cfg.depth {
            let pre = format!("blocks.{i}");
            x = b.scoped(&pre, |b| {
                let pre = p(cfg, &pre);
                let w1 = b.weight(&format!("{pre}.norm1.weight"), &[d])?;
                let b1 = b.weight(&format!("{pre}.norm1.bias"), &[d])?;
                let h = b.layer_norm(x, Some((w1, b1)), LN_EPS)?;
                let qkv = b.linear(h, &format!("{pre}.attn.qkv"), 3 * d, true)?;
                let qkv = b.reshape(qkv, &[1, n, 3 * d])?;
                // One rope for q and k: [q | k] as 2·heads heads of a token's row, read in place
                // from qkv; the attention reads q and k back out of its output.
                let qk = b.slice(qkv, 2, 0, 2 * d)?;
                let qk = b.rope(qk, cos, sin, RopeCfg { n_heads: 2 * nh, ..rope })?;
                let (q, k) = (b.slice(qk, 2, 0, d)?, b.slice(qk, 2, d, d)?);
                let v = b.slice(qkv, 2, 2 * d, d)?;
                let o = frame_attention(b, cfg, q, k, v, grids)?;
                let x = b.linear_res(o, &format!("{pre}.attn.proj"), d, true, Some(x))?;
                let w2 = b.weight(&format!("{pre}.norm2.weight"), &[d])?;
                let b2 = b.weight(&format!("{pre}.norm2.bias"), &[d])?;
                let h = b.layer_norm(x, Some((w2, b2)), LN_EPS)?;
                let h = b.linear(h, &format!("{pre}.mlp.linear_fc1"), cfg.intermediate_size, true)?;
                let h = b.unary(h, act);
                b.linear_res(h, &format!("{pre}.mlp.linear_fc2"), d, true, Some(x))
            })?;
            blocks.push(x);
        }
        // Merger: LayerNorm per patch, 2×2 groups (4 consecutive rows), fc1, exact GELU, fc2.
        let image_embeds = b.scoped("merger", |b| {
            let w = b.weight(&p(cfg, "merger.norm.weight"), &[d])?;
            let bb = b.weight(&p(cfg, "merger.norm.bias"), &[d])?;
            let y = b.layer_norm(x, Some((w, bb)), LN_EPS)?;
            let g = d * m * m;
            let y = b.reshape(y, &[n / (m * m), g])?;
            let y = b.linear(y, &p(cfg, "merger.linear_fc1"), g, true)?;
            let y = b.unary(y, Unary::GeluErf);
            b.linear(y, &p(cfg, "merger.linear_fc2"), cfg.out_hidden_size, true)
        })?;
        Ok(VisionOut { image_embeds, vision_input, blocks })
    })
}
