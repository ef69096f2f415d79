//! The Gated DeltaNet mixer of a `linear_attention` layer (`linear_attn.*`):
//! in_proj_qkv (with in_proj_z, in_proj_b and in_proj_a, one linear) → causal depthwise
//! conv + SiLU → the gated delta rule (q/k L2-norm, β = sigmoid(b), g =
//! −exp(A_log)·softplus(a + dt_bias) fused into the op) → per-head RMSNorm (plain w) ⊙
//! silu(z) → out_proj (+ the residual, fused).

use crate::error::Result;
use crate::graph::{DeltaCfg, GraphBuilder, Unary, Var};

use super::config::TextConfig;

/// `x + linear_attn(y)` for y = input_layernorm(x), both [B, L, H]; `pre` is the layer
/// prefix (`model.language_model.layers.{i}`).
pub fn gated_deltanet(b: &mut GraphBuilder, cfg: &TextConfig, pre: &str, y: Var, residual: Var) -> Result<Var> {
    let pre = format!("{pre}.linear_attn");
    let (h, nk, nv, dk, dv, kk) = (
        cfg.hidden_size,
        cfg.linear_num_key_heads,
        cfg.linear_num_value_heads,
        cfg.linear_key_head_dim,
        cfg.linear_value_head_dim,
        cfg.linear_conv_kernel_dim,
    );
    let c = cfg.conv_dim();
    b.scoped("linear_attn", |b| {
        // The four input projections as one linear (`linear_rows`): the conv, the GLU folded
        // into the norm and the delta rule read their column ranges of [qkv | z | b | a] in place.
        let names = ["in_proj_qkv", "in_proj_z", "in_proj_b", "in_proj_a"].map(|n| format!("{pre}.{n}"));
        let proj = b.linear_rows(y, &[&names[0], &names[1], &names[2], &names[3]], &[c, nv * dv, nv, nv], false)?;
        let qkv = b.slice(proj, 2, 0, c)?;
        let z = b.slice(proj, 2, c, nv * dv)?;
        let bb = b.slice(proj, 2, c + nv * dv, nv)?;
        let a = b.slice(proj, 2, c + nv * dv + nv, nv)?;
        let w = b.weight(&format!("{pre}.conv1d.weight"), &[c, 1, kk])?;
        let u = b.causal_conv1d(qkv, w, true)?;
        let a_log = b.weight(&format!("{pre}.A_log"), &[nv])?;
        let dt = b.weight(&format!("{pre}.dt_bias"), &[nv])?;
        let o = b.gated_delta_rule(u, a, bb, a_log, dt, DeltaCfg { n_k_heads: nk, n_v_heads: nv, k_dim: dk, v_dim: dv })?;
        let nw = b.weight(&format!("{pre}.norm.weight"), &[dv])?;
        let o = b.rms_norm(o, Some(nw), dv, cfg.rms_norm_eps, false)?;
        let o = b.glu(z, o, Unary::Silu)?;
        b.linear_res(o, &format!("{pre}.out_proj"), h, false, Some(residual))
    })
}
