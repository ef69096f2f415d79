//! The Qwen3.5 text decoder (`model.language_model.*`): token embedding, image
//! rows spliced into the pad positions, and the hybrid stack of Gated DeltaNet and
//! gated full-attention layers with (1 + w) RMSNorms and SwiGLU MLPs, batch B ≥ 1.

use crate::bail;
use crate::error::Result;
use crate::graph::{AttnCfg, GraphBuilder, MaskKind, RopeCfg, RopePairing, Unary, Var};

use super::config::{LayerType, TextConfig};
use super::deltanet::gated_deltanet;
use super::positions::{text_rope_tables, Positions};

fn p(cfg: &TextConfig, name: &str) -> String {
    format!("{}.{name}", cfg.prefix)
}

/// Token embeddings of `ids` [B, L] (i32) from the packed table → [B, L, H].
pub fn embed_tokens(b: &mut GraphBuilder, cfg: &TextConfig, ids: Var) -> Result<Var> {
    let table = b.weight_packed(&p(cfg, "embed_tokens.weight"), &[cfg.vocab_size, cfg.hidden_size])?;
    b.scoped("embed_tokens", |b| b.gather(table, ids))
}

/// Replaces the rows of `embeds` [B, L, H] where `is_pad[bi][t]` holds, in order (batch
/// row by batch row), by the rows of `image_embeds` [R, H]; R must equal the pad count.
pub fn splice_images(b: &mut GraphBuilder, embeds: Var, image_embeds: Var, is_pad: &[Vec<bool>]) -> Result<Var> {
    let es = b.shape(embeds).to_vec();
    let is = b.shape(image_embeds).to_vec();
    if es.len() != 3 || is_pad.len() != es[0] || is_pad.iter().any(|r| r.len() != es[1]) {
        bail!(Shape, "splice_images: embeds {es:?} vs a pad mask of {} rows of {:?}", is_pad.len(), is_pad.first().map(|r| r.len()));
    }
    let total: usize = is_pad.iter().map(|r| r.iter().filter(|&&x| x).count()).sum();
    if is.len() != 2 || is[1] != es[2] || is[0] != total {
        bail!(Shape, "splice_images: {total} image pad tokens but image embeddings {is:?} (hidden {})", es[2]);
    }
    if total == 0 {
        return Ok(embeds);
    }
    let (bn, h) = (es[0], es[2]);
    b.scoped("splice", |b| {
        // Runs of (is_pad, start, len) per batch row.
        let runs = |row: &[bool]| {
            let mut r: Vec<(bool, usize, usize)> = vec![];
            for (t, &x) in row.iter().enumerate() {
                match r.last_mut() {
                    Some(last) if last.0 == x => last.2 += 1,
                    _ => r.push((x, t, 1)),
                }
            }
            r
        };
        let img3 = b.reshape(image_embeds, &[1, total, h])?;
        if is_pad.iter().all(|r| r == &is_pad[0]) {
            // Same layout in every batch row: splice all rows at once.
            let per = total / bn;
            let img = b.reshape(img3, &[bn, per, h])?;
            let mut parts = vec![];
            let mut k = 0;
            for (pad, start, len) in runs(&is_pad[0]) {
                parts.push(if pad {
                    let s = if len == per { img } else { b.slice(img, 1, k, len)? };
                    k += len;
                    s
                } else {
                    b.slice(embeds, 1, start, len)?
                });
            }
            return if parts.len() == 1 { Ok(parts[0]) } else { b.concat(&parts, 1) };
        }
        let mut rows = vec![];
        let mut k = 0;
        for (bi, row) in is_pad.iter().enumerate() {
            let mut parts = vec![];
            for (pad, start, len) in runs(row) {
                parts.push(if pad {
                    let s = b.slice(img3, 1, k, len)?;
                    k += len;
                    s
                } else {
                    let e = b.slice(embeds, 0, bi, 1)?;
                    b.slice(e, 1, start, len)?
                });
            }
            rows.push(if parts.len() == 1 { parts[0] } else { b.concat(&parts, 1)? });
        }
        if rows.len() == 1 {
            Ok(rows[0])
        } else {
            b.concat(&rows, 0)
        }
    })
}

/// `x + self_attn(y)` for y = input_layernorm(x): gated attention with q_norm/k_norm
/// (1 + w), partial M-RoPE (rotate-half over the first rd dims), GQA, causal.
fn full_attention(b: &mut GraphBuilder, cfg: &TextConfig, pre: &str, y: Var, x: Var, cos: Var, sin: Var) -> Result<Var> {
    let pre = format!("{pre}.self_attn");
    let (nh, nkv, hd) = (cfg.num_attention_heads, cfg.num_key_value_heads, cfg.head_dim);
    let s = b.shape(y).to_vec();
    let (bn, l) = (s[0], s[1]);
    let bias = cfg.attention_bias;
    b.scoped("self_attn", |b| {
        // q_proj, k_proj and v_proj as one linear (`linear_rows`): [q·gate | k | v] per token,
        // which the norms (q's rows at two levels of strides: heads 2·hd apart, tokens a whole
        // row apart) and the attention read in place.
        let (pq, pk, pv) = (format!("{pre}.q_proj"), format!("{pre}.k_proj"), format!("{pre}.v_proj"));
        let qkv = b.linear_rows(y, &[&pq, &pk, &pv], &[nh * 2 * hd, nkv * hd, nkv * hd], bias)?;
        let qg = b.slice(qkv, 2, 0, nh * 2 * hd)?;
        let qg = b.reshape(qg, &[bn, l, nh, 2 * hd])?;
        let q = b.slice(qg, 3, 0, hd)?;
        let gate = b.slice(qg, 3, hd, hd)?;
        let gate = b.reshape(gate, &[bn, l, nh * hd])?;
        // q_norm per head on [B, L, H, hd] itself, then back to [B, L, H·hd]: a backend can
        // read the norm's rows (hd values, 2·hd apart within a token) in place.
        let qn = b.weight(&format!("{pre}.q_norm.weight"), &[hd])?;
        let q = b.rms_norm(q, Some(qn), hd, cfg.rms_norm_eps, true)?;
        let q = b.reshape(q, &[bn, l, nh * hd])?;
        let k = b.slice(qkv, 2, nh * 2 * hd, nkv * hd)?;
        let kn = b.weight(&format!("{pre}.k_norm.weight"), &[hd])?;
        let k = b.rms_norm(k, Some(kn), hd, cfg.rms_norm_eps, true)?;
        let v = b.slice(qkv, 2, (nh * 2 + nkv) * hd, nkv * hd)?;
        let rd = cfg.rotary_dim();
        let q = b.rope(q, cos, sin, RopeCfg { pairing: RopePairing::Half, n_heads: nh, head_dim: hd, rot_offset: 0, rot_dims: rd })?;
        let k = b.rope(k, cos, sin, RopeCfg { pairing: RopePairing::Half, n_heads: nkv, head_dim: hd, rot_offset: 0, rot_dims: rd })?;
        let acfg = AttnCfg {
            n_heads: nh,
            n_kv_heads: nkv,
            head_dim: hd,
            scale: (hd as f32).powf(-0.5),
            causal: true,
            mask: MaskKind::None,
            two_segments: false,
        };
        let o = b.attention(q, k, v, None, None, acfg)?;
        let o = b.glu(gate, o, Unary::Sigmoid)?;
        b.linear_res(o, &format!("{pre}.o_proj"), cfg.hidden_size, bias, Some(x))
    })
}

/// The decoder over `embeds` [B, L, H] at positions `pos` (3 × L, shared by the
/// batch rows) → the hidden states after the final norm [B, L, H].
pub fn decoder(b: &mut GraphBuilder, cfg: &TextConfig, embeds: Var, pos: &Positions) -> Result<Var> {
    Ok(decoder_full(b, cfg, embeds, pos)?.0)
}

/// `decoder`, also returning every layer's output (the residual stream before the
/// final norm, upstream's `hidden_states[i + 1]`).
pub fn decoder_full(b: &mut GraphBuilder, cfg: &TextConfig, embeds: Var, pos: &Positions) -> Result<(Var, Vec<Var>)> {
    let s = b.shape(embeds).to_vec();
    if s.len() != 3 || s[2] != cfg.hidden_size || s[1] != pos.len() || s[1] == 0 {
        bail!(Shape, "decoder: embeds {s:?}, expected [B, {}, {}] (positions for {} tokens)", pos.len(), cfg.hidden_size, pos.len());
    }
    let (h, l) = (cfg.hidden_size, s[1]);
    b.scoped("language_model", |b| {
        let needs_rope = cfg.layer_types.contains(&LayerType::Full);
        let (cos, sin) = if needs_rope {
            let rd = cfg.rotary_dim();
            let (c, sn) = text_rope_tables(cfg, pos);
            (Some(b.constant("mrope_cos", &[1, l, rd / 2], c)?), Some(b.constant("mrope_sin", &[1, l, rd / 2], sn)?))
        } else {
            (None, None)
        };
        let mut x = embeds;
        let mut states = vec![];
        for (i, &lt) in cfg.layer_types.iter().enumerate() {
            let pre = p(cfg, &format!("layers.{i}"));
            x = b.scoped(&format!("layers.{i}"), |b| {
                let w = b.weight(&format!("{pre}.input_layernorm.weight"), &[h])?;
                let y = b.rms_norm(x, Some(w), h, cfg.rms_norm_eps, true)?;
                let x = match lt {
                    LayerType::Linear => gated_deltanet(b, cfg, &pre, y, x)?,
                    LayerType::Full => full_attention(b, cfg, &pre, y, x, cos.unwrap(), sin.unwrap())?,
                };
                let w = b.weight(&format!("{pre}.post_attention_layernorm.weight"), &[h])?;
                let y = b.rms_norm(x, Some(w), h, cfg.rms_norm_eps, true)?;
                b.scoped("mlp", |b| {
                    let g = b.linear(y, &format!("{pre}.mlp.gate_proj"), cfg.intermediate_size, false)?;
                    let u = b.linear(y, &format!("{pre}.mlp.up_proj"), cfg.intermediate_size, false)?;
                    let a = b.glu(g, u, Unary::Silu)?;
                    b.linear_res(a, &format!("{pre}.mlp.down_proj"), h, false, Some(x))
                })
            })?;
            states.push(x);
        }
        let w = b.weight(&p(cfg, "norm.weight"), &[h])?;
        let out = b.rms_norm(x, Some(w), h, cfg.rms_norm_eps, true)?;
        Ok((out, states))
    })
}
