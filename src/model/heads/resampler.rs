//! The resamplers R_tg, R_spa (docs/sgwam_heads.md §4): P learnable grid queries
//! cross-attend to the projected memory [E ; H_base^k ; H_m^k] through L_r pre-LN
//! blocks, then `F_m = proj_out(LN(x))`. Built from existing ops: linear, layer_norm,
//! attention (cross, no mask), GELU-tanh MLP.
//!
//! Batching: one graph runs every (view v, keyframe k) at once as batch row
//! `b = v·K + k` of the queries. The memory is laid out per view as
//! `[E_v ; M_v^0 ; … ; M_v^{K−1}]`, so its projection, layer norms and K/V projections run once
//! per view for the image part (not once per keyframe); the K keyframes' queries of a view
//! attend it as one row, with the other keyframes' M blocks masked out (an additive −∞ bias,
//! exactly 0 weight): the same attention as over each keyframe's own `[E ; M^k]`.

use super::config::{Branch, HeadsConfig};
use crate::bail;
use crate::error::Result;
use crate::graph::{AttnCfg, GraphBuilder, MaskKind, Unary, Var};

/// Prefix of branch `m`'s weights: `sgwam.resampler_{m}`.
pub fn prefix(branch: Branch) -> String {
    format!("sgwam.resampler_{}", branch.name())
}

fn to3(b: &mut GraphBuilder, x: Var, what: &str, hidden: usize) -> Result<Var> {
    let s = b.shape(x).to_vec();
    match s.as_slice() {
        [r, h] if *h == hidden => b.reshape(x, &[1, *r, *h]),
        [_, _, h] if *h == hidden => Ok(x),
        _ => bail!(Shape, "resampler input {what} {s:?}: expected [rows, {hidden}] or [B, rows, {hidden}]"),
    }
}

/// R_m for branch `branch` (Tg or Spa).
///
/// - `e`: image states E, `[V, N_img, hidden]` (or `[N_img, hidden]` for V = 1);
/// - `m`: the memory's query part M_m^k = [H_base^k ; H_m^k], `[V·K, 2Q, hidden]`
///   (or `[2Q, hidden]`), batch row v·K + k; K = rows of m / V.
///
/// Returns F_m `[V·K, P, d_m]` (row p = grid cell (p div gw, p mod gw)).
pub fn resampler(b: &mut GraphBuilder, cfg: &HeadsConfig, branch: Branch, e: Var, m: Var) -> Result<Var> {
    Ok(resampler_with_states(b, cfg, branch, e, m)?.0)
}

/// As `resampler`, also returning x after each layer (`[V·K, P, d_r]`, for golden checks).
pub fn resampler_with_states(b: &mut GraphBuilder, cfg: &HeadsConfig, branch: Branch, e: Var, m: Var) -> Result<(Var, Vec<Var>)> {
    let d_m = cfg.out_dim(branch)?;
    let pre = prefix(branch);
    let name = format!("resampler_{}", branch.name());
    b.scoped(&name, |b| {
        let hid = cfg.planner_hidden;
        let e = to3(b, e, "E", hid)?;
        let m = to3(b, m, "M", hid)?;
        let (v, bm, qm) = (b.shape(e)[0], b.shape(m)[0], b.shape(m)[1]);
        if qm != 2 * cfg.num_query_tokens {
            bail!(Shape, "{pre}: M has {qm} rows, expected 2Q = {} ([H_base ; H_m])", 2 * cfg.num_query_tokens);
        }
        if bm % v != 0 {
            bail!(Shape, "{pre}: M batch {bm} is not a multiple of the {v} views of E");
        }
        let k = bm / v;
        let (dr, p, eps) = (cfg.resampler_hidden, cfg.num_grid(), cfg.norm_eps);
        let mem_proj = format!("{pre}.mem_proj");
        let me = b.linear(e, &mem_proj, dr, true)?;
        let mm = b.linear(m, &mem_proj, dr, true)?;
        // Rows v·K + k of M are contiguous per view: [V, K·2Q, dr] without a copy.
        let mm = b.reshape(mm, &[v, k * qm, dr])?;
        let mem = b.concat(&[me, mm], 1)?;
        let n_img = b.shape(me)[1];
        let lk = n_img + k * qm;
        // Keyframe kq's queries see E and their own M block only.
        let mut mask = vec![0f32; k * p * lk];
        for (r, row) in mask.chunks_exact_mut(lk).enumerate() {
            let kq = r / p;
            for (kk, block) in row[n_img..].chunks_exact_mut(qm).enumerate() {
                if kk != kq {
                    block.fill(f32::NEG_INFINITY);
                }
            }
        }
        let mask = b.constant("keyframe_mask", &[1, k * p, lk], mask)?;
        let u = b.weight(&format!("{pre}.queries"), &[p, dr])?;
        let zeros = b.constant("batch_zeros", &[bm, 1, 1], vec![0.0; bm])?;
        let mut x = b.add(u, zeros)?;
        let hd = cfg.resampler_head_dim();
        let attn = AttnCfg {
            n_heads: cfg.resampler_heads,
            n_kv_heads: cfg.resampler_heads,
            head_dim: hd,
            scale: 1.0 / (hd as f32).sqrt(),
            causal: false,
            mask: MaskKind::Full,
            two_segments: false,
        };
        let ln = |b: &mut GraphBuilder, x: Var, n: &str| -> Result<Var> {
            let w = b.weight(&format!("{n}.weight"), &[dr])?;
            let bias = b.weight(&format!("{n}.bias"), &[dr])?;
            b.layer_norm(x, Some((w, bias)), eps)
        };
        let mut states = Vec::with_capacity(cfg.resampler_layers);
        for j in 0..cfg.resampler_layers {
            let lp = format!("{pre}.layers.{j}");
            x = b.scoped(&format!("layers.{j}"), |b| {
                let qn = ln(b, x, &format!("{lp}.norm_q"))?;
                let q = b.linear(qn, &format!("{lp}.attn.q_proj"), dr, true)?;
                let q = b.reshape(q, &[v, k * p, dr])?;
                let c = ln(b, mem, &format!("{lp}.norm_kv"))?;
                let kk = b.linear(c, &format!("{lp}.attn.k_proj"), dr, true)?;
                let vv = b.linear(c, &format!("{lp}.attn.v_proj"), dr, true)?;
                let a = b.attention(q, kk, vv, None, Some(mask), attn)?;
                let a = b.reshape(a, &[bm, p, dr])?;
                let x = b.linear_res(a, &format!("{lp}.attn.o_proj"), dr, true, Some(x))?;
                let h = ln(b, x, &format!("{lp}.norm_mlp"))?;
                let h = b.linear(h, &format!("{lp}.mlp.fc1"), cfg.mlp_ratio * dr, true)?;
                let h = b.unary(h, Unary::GeluTanh);
                b.linear_res(h, &format!("{lp}.mlp.fc2"), dr, true, Some(x))
            })?;
            states.push(x);
        }
        let xn = ln(b, x, &format!("{pre}.norm_out"))?;
        let f = b.linear(xn, &format!("{pre}.proj_out"), d_m, true)?;
        Ok((f, states))
    })
}
