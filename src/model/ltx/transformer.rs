//! The LTX-Video DiT (diffusers `LTXVideoTransformer3DModel`) as a graph, plus
//! the building blocks SG-WAM reuses (block halves, attentions, FFN, heads).
//! The walkthrough these follow op by op is `docs/golden/ltx_transformer.md`.

use crate::bail;
use crate::error::Result;
use crate::graph::{AttnCfg, Graph, GraphBuilder, MaskKind, NormKind, RopeCfg, Unary, Var};
use crate::tensor::DType;
use crate::weights::WeightStore;

use super::config::LtxConfig;
use super::rope::{video_rope, video_rope_cfg, VideoCoords, VideoGrid};
use super::timestep::{ada_values, time_embed, SINUSOID_DIM};

/// qk RMSNorm eps inside every LTX attention (fixed by diffusers, not `norm_eps`).
pub const QK_NORM_EPS: f32 = 1e-5;
/// The output LayerNorm's eps (fixed 1e-6 in diffusers).
pub const OUT_NORM_EPS: f32 = 1e-6;
/// Additive bias of a masked text key.
pub const MASK_BIAS: f32 = -10000.0;

/// Multi-head attention config with LTX's SDPA scale 1/√head_dim.
pub fn attn_cfg(heads: usize, head_dim: usize, mask: MaskKind, two_segments: bool) -> AttnCfg {
    AttnCfg { n_heads: heads, n_kv_heads: heads, head_dim, scale: 1.0 / (head_dim as f32).sqrt(), causal: false, mask, two_segments }
}

/// `(1 − m)·(−10000)` from a 0/1 mask (exact in f32).
pub fn mask_to_bias(b: &mut GraphBuilder, mask: Var) -> Var {
    b.affine(mask, -MASK_BIAS, MASK_BIAS)
}

/// q, k, v of an `LTXAttention` for self-attention: `to_{q,k,v}` (with bias) into width `d`,
/// RMSNorm across all heads (weight `norm_{q,k}.weight` [d], eps 1e-5) on q and k, then rope
/// on q and k when tables are given. `prefix` is the attention module (`…attn1`). The three
/// projections run as one linear (`linear_rows`) whose [q | k | v] output the norms and the
/// attention read in place (`backend/wgpu/views.rs`). The two norms run as one over q's and k's
/// rows ([.., 2, d], their weights stacked: `weight_rows`), and so does the rope (q and k as the
/// two "heads" of a [.., 2·d] row), where the store has both norm weights in one dtype and
/// `k_leaves` is false. Where k leaves the graph (the video pass's K/V), the norms run apart:
/// a slice of the joint norm's output would be one more copy.
pub fn self_qkv(
    b: &mut GraphBuilder,
    prefix: &str,
    x: Var,
    d: usize,
    rope: Option<(Var, Var, RopeCfg)>,
    k_leaves: bool,
) -> Result<(Var, Var, Var)> {
    let (pq, pk, pv) = (format!("{prefix}.to_q"), format!("{prefix}.to_k"), format!("{prefix}.to_v"));
    let qkv = b.linear_rows(x, &[&pq, &pk, &pv], &[d, d, d], true)?;
    let shape = b.shape(qkv).to_vec();
    let last = shape.len() - 1;
    let v = b.slice(qkv, last, 2 * d, d)?;
    let norms = [format!("{prefix}.norm_q.weight"), format!("{prefix}.norm_k.weight")];
    let joint = if k_leaves { None } else { b.weight_rows(&norms, d)? };
    if let Some(w) = joint {
        let qk = b.slice(qkv, last, 0, 2 * d)?;
        let rows = [&shape[..last], &[2, d]].concat();
        let qk = b.reshape(qk, &rows)?;
        let qk = b.rms_norm(qk, Some(w), d, QK_NORM_EPS, false)?;
        let mut qk = b.reshape(qk, &[&shape[..last], &[2 * d]].concat())?;
        if let Some((c, s, cfg)) = rope {
            qk = b.rope(qk, c, s, RopeCfg { n_heads: 2 * cfg.n_heads, ..cfg })?;
        }
        return Ok((b.slice(qk, last, 0, d)?, b.slice(qk, last, d, d)?, v));
    }
    let (q, k) = (b.slice(qkv, last, 0, d)?, b.slice(qkv, last, d, d)?);
    let wq = b.weight(&norms[0], &[d])?;
    let wk = b.weight(&norms[1], &[d])?;
    let q = b.rms_norm(q, Some(wq), d, QK_NORM_EPS, false)?;
    let k = b.rms_norm(k, Some(wk), d, QK_NORM_EPS, false)?;
    let (q, k) = match rope {
        Some((c, s, cfg)) => (b.rope(q, c, s, cfg)?, b.rope(k, c, s, cfg)?),
        None => (q, k),
    };
    Ok((q, k, v))
}

/// `residual + to_out.0(MHA(norm_q(to_q(x)), norm_k(to_k(kv)), to_v(kv)))` for an un-roped
/// cross-attention module `prefix` (`attn2`, `attn_guid`); `bias` [Bk, Lk] is an additive key
/// bias. `x` [B, N, d]; `kv` [Bk, Lk, d_kv] with Bk = B, or Bk = 1 shared by the whole batch (then
/// the queries of all batch rows are attended as one row: the same keys, the same result).
// The diffusers module's inputs as they are (query, context, bias, head layout, residual).
#[allow(clippy::too_many_arguments)]
pub fn cross_attention(
    b: &mut GraphBuilder,
    prefix: &str,
    x: Var,
    kv: Var,
    bias: Option<Var>,
    heads: usize,
    head_dim: usize,
    residual: Var,
) -> Result<Var> {
    let ctx = cross_kv(b, prefix, kv, heads * head_dim)?;
    cross_attention_kv(b, prefix, x, ctx, bias, heads, head_dim, Some(residual))
}

/// Projected keys (after `norm_k`) and values of a cross-attention's context: what depends only
/// on the context, so a sampler can compute it once per chunk rather than once per step.
#[derive(Clone, Copy, Debug)]
pub struct CrossKv {
    /// `[B|1, L, D]`.
    pub k: Var,
    pub v: Var,
}

/// `to_k` + `norm_k` and `to_v` of `{prefix}` over `kv` `[B|1, L, ·]`: the two projections as one
/// linear (`linear_rows`) whose [k | v] the norm and the attention read in place.
pub fn cross_kv(b: &mut GraphBuilder, prefix: &str, kv: Var, d: usize) -> Result<CrossKv> {
    let kvp = b.linear_rows(kv, &[&format!("{prefix}.to_k"), &format!("{prefix}.to_v")], &[d, d], true)?;
    let last = b.shape(kvp).len() - 1;
    let (k, v) = (b.slice(kvp, last, 0, d)?, b.slice(kvp, last, d, d)?);
    let wk = b.weight(&format!("{prefix}.norm_k.weight"), &[d])?;
    let k = b.rms_norm(k, Some(wk), d, QK_NORM_EPS, false)?;
    Ok(CrossKv { k, v })
}

/// The query side of a cross-attention against projected context K/V (`+ residual` when given).
#[allow(clippy::too_many_arguments)]
pub fn cross_attention_kv(
    b: &mut GraphBuilder,
    prefix: &str,
    x: Var,
    ctx: CrossKv,
    bias: Option<Var>,
    heads: usize,
    head_dim: usize,
    residual: Option<Var>,
) -> Result<Var> {
    let d = heads * head_dim;
    let (xs, ks) = (b.shape(x).to_vec(), b.shape(ctx.k).to_vec());
    if xs.len() != 3 || ks.len() != 3 || (ks[0] != xs[0] && ks[0] != 1) || ks[2] != d {
        bail!(Shape, "{prefix}: queries {xs:?} and keys/values {ks:?} must be [B, N, ·] and [B|1, L, {d}]");
    }
    let q = b.linear(x, &format!("{prefix}.to_q"), d, true)?;
    let wq = b.weight(&format!("{prefix}.norm_q.weight"), &[d])?;
    let q = b.rms_norm(q, Some(wq), d, QK_NORM_EPS, false)?;
    let shared = ks[0] == 1 && xs[0] > 1;
    let q = if shared { b.reshape(q, &[1, xs[0] * xs[1], d])? } else { q };
    let kind = if bias.is_some() { MaskKind::Keys } else { MaskKind::None };
    let o = b.attention(q, ctx.k, ctx.v, None, bias, attn_cfg(heads, head_dim, kind, false))?;
    let o = if shared { b.reshape(o, &[xs[0], xs[1], d])? } else { o };
    b.linear_res(o, &format!("{prefix}.to_out.0"), xs[2], true, residual)
}

/// Block i's cross-attention contexts: the text (`attn2`) and, for SG-WAM, the guidance tokens
/// (`attn_guid`), each raw (projected inside the block) or already projected.
#[derive(Clone, Copy, Debug)]
pub enum Context {
    Raw(Var),
    Projected(CrossKv),
}

/// The per-layer context K/V of a whole stack, for `block_post_ctx`.
pub fn block_contexts(
    b: &mut GraphBuilder,
    cfg: &LtxConfig,
    i: usize,
    text: Var,
    guidance: Option<Var>,
) -> Result<(CrossKv, Option<CrossKv>)> {
    let p = format!("transformer_blocks.{i}");
    let d = cfg.dim();
    let t = b.scoped(&format!("{p}.attn2"), |b| cross_kv(b, &format!("{p}.attn2"), text, d))?;
    let g = match guidance {
        Some(z) => Some(b.scoped(&format!("{p}.attn_guid"), |b| cross_kv(b, &format!("{p}.attn_guid"), z, d))?),
        None => None,
    };
    Ok((t, g))
}

/// `ff.net.2(gelu_tanh(ff.net.0.proj(x)))` (diffusers `FeedForward`, GELU-tanh).
pub fn feed_forward(b: &mut GraphBuilder, prefix: &str, x: Var, d: usize, inner: usize) -> Result<Var> {
    let h = b.linear(x, &format!("{prefix}.net.0.proj"), inner, true)?;
    let h = b.unary(h, Unary::GeluTanh);
    b.linear(h, &format!("{prefix}.net.2"), d, true)
}

/// The output head: `(shift, scale) = table[2, d] + e`, `LayerNorm₀(x)·(1 + scale) + shift`,
/// then `proj`. `e` [B, T, d] (the embedded timestep, not silu'd).
pub fn output_head(b: &mut GraphBuilder, table: &str, e: Var, x: Var, proj: &str, out: usize) -> Result<Var> {
    let es = b.shape(e).to_vec();
    let d = es[2];
    let w = b.weight(table, &[2, d])?;
    let e4 = b.reshape(e, &[es[0], es[1], 1, d])?;
    let ss = b.add(e4, w)?;
    head_of_sum(b, ss, x, proj, out)
}

/// The output head after its table add: (shift, scale) rows 0 and 1 of `ss` [B, T, 2, d], the
/// modulated LayerNorm₀ of x, then `proj`.
fn head_of_sum(b: &mut GraphBuilder, ss: Var, x: Var, proj: &str, out: usize) -> Result<Var> {
    let s = b.shape(ss).to_vec();
    let rows = [s[0], s[1], s[3]];
    let shift = b.slice(ss, 2, 0, 1)?;
    let shift = b.reshape(shift, &rows)?;
    let scale = b.slice(ss, 2, 1, 1)?;
    let scale = b.reshape(scale, &rows)?;
    let h = b.modulate(x, scale, shift, NormKind::Layer, OUT_NORM_EPS)?;
    b.linear(h, proj, out, true)
}

/// [`output_head`] of step `step` of a denoising loop whose every step's embedded timestep is
/// `e_steps` [steps, 1, d]: the table is added to all steps' rows once per graph (as
/// [`ada_values_of_step`](super::timestep::ada_values_of_step) does for the blocks' tables), and
/// each step slices its (shift, scale) rows out of the sum, where a dispatch a step added them.
pub fn output_head_of_step(b: &mut GraphBuilder, table: &str, e_steps: Var, step: usize, x: Var, proj: &str, out: usize) -> Result<Var> {
    let es = b.shape(e_steps).to_vec();
    if es.len() != 3 || es[1] != 1 || step >= es[0] {
        crate::bail!(Shape, "{table}: embedded timesteps {es:?} are not [steps > {step}, 1, d]");
    }
    let (steps, d) = (es[0], es[2]);
    let ss = b.once(format!("output_head_of_step {table} {}", e_steps.0), |b| {
        let w = b.weight(table, &[2, d])?;
        let e4 = b.reshape(e_steps, &[steps, 1, 1, d])?;
        b.add(e4, w)
    })?;
    let ss = b.slice(ss, 0, step, 1)?;
    head_of_sum(b, ss, x, proj, out)
}

/// What the first half of a block leaves for the second: self-attention q/k/v (k after
/// qk-norm and rope: the values SG-WAM's action expert reads) and the remaining modulation.
#[derive(Clone, Copy, Debug)]
pub struct BlockPre {
    pub q: Var,
    pub k: Var,
    pub v: Var,
    pub g1: Var,
    pub sh2: Var,
    pub sc2: Var,
    pub g2: Var,
}

/// The values every video block reads.
#[derive(Clone, Copy, Debug)]
pub struct VideoStream {
    /// Hidden states after `proj_in` [B, N, D].
    pub x: Var,
    /// Embedded timestep e [B, T, D] and its 6D projection temb [B, T, 6D] (T = 1 or N).
    pub e: Var,
    pub temb: Var,
    /// Rope tables (constants) and the op config.
    pub cos: Var,
    pub sin: Var,
    pub rope: RopeCfg,
    /// Projected caption [Bt, L, D] (None where the blocks get projected text K/V instead) and
    /// its additive key bias [Bt, L].
    pub ctx: Option<Var>,
    pub bias: Var,
}

impl LtxConfig {
    /// `transformer_blocks.{i}` first half: modulation rows, `norm1` + modulate, attn1 q/k/v;
    /// `k_leaves` where the caller outputs k (`self_qkv`).
    pub fn block_pre(&self, b: &mut GraphBuilder, i: usize, x: Var, s: &VideoStream, k_leaves: bool) -> Result<BlockPre> {
        let d = self.dim();
        let p = format!("transformer_blocks.{i}");
        b.scoped(&p, |b| {
            let m = ada_values(b, &format!("{p}.scale_shift_table"), s.temb, 6, d)?;
            let n = b.modulate(x, m[1], m[0], NormKind::Rms, self.norm_eps as f32)?;
            let (q, k, v) = self_qkv(b, &format!("{p}.attn1"), n, d, Some((s.cos, s.sin, s.rope)), k_leaves)?;
            Ok(BlockPre { q, k, v, g1: m[2], sh2: m[3], sc2: m[4], g2: m[5] })
        })
    }

    /// `transformer_blocks.{i}` second half: gated self-attention output, text cross-attention
    /// and (SG-WAM) the parallel guidance branch `attn_guid` over `guidance` [1|B, Nz, D] when
    /// given (both read the same x; no norm, no gate), then the gated FFN.
    pub fn block_post(
        &self,
        b: &mut GraphBuilder,
        i: usize,
        x: Var,
        pre: &BlockPre,
        s: &VideoStream,
        guidance: Option<Var>,
    ) -> Result<Var> {
        let Some(ctx) = s.ctx else { bail!(Shape, "transformer_blocks.{i}: no text context (embedded without the caption)") };
        self.block_post_ctx(b, i, x, pre, s, Context::Raw(ctx), guidance.map(Context::Raw), None)
    }

    /// `block_post` with the text and guidance contexts given raw or already projected.
    /// `guidance_gate` [B, 1, D] (1 on guided rows, 0 elsewhere) adds the guidance branch to the
    /// guided rows only: CFG's guided and unguided passes as one batch.
    #[allow(clippy::too_many_arguments)]
    pub fn block_post_ctx(
        &self,
        b: &mut GraphBuilder,
        i: usize,
        x: Var,
        pre: &BlockPre,
        s: &VideoStream,
        text: Context,
        guidance: Option<Context>,
        guidance_gate: Option<Var>,
    ) -> Result<Var> {
        let p = format!("transformer_blocks.{i}");
        let p = p.as_str();
        let (d, h, hd) = (self.dim(), self.num_attention_heads, self.attention_head_dim);
        b.scoped(p, |b| {
            let o = b.scoped("attn1", |b| b.attention(pre.q, pre.k, pre.v, None, None, attn_cfg(h, hd, MaskKind::None, false)))?;
            let a = b.linear(o, &format!("{p}.attn1.to_out.0"), d, true)?;
            let x = b.gated_residual(x, pre.g1, a)?;
            let cross = |b: &mut GraphBuilder, name: &str, ctx: Context, bias: Option<Var>, res: Option<Var>| -> Result<Var> {
                let pre = format!("{p}.{name}");
                b.scoped(name, |b| {
                    let kv = match ctx {
                        Context::Raw(c) => cross_kv(b, &pre, c, d)?,
                        Context::Projected(kv) => kv,
                    };
                    cross_attention_kv(b, &pre, x, kv, bias, h, hd, res)
                })
            };
            let mut y = cross(b, "attn2", text, Some(s.bias), Some(x))?;
            if let Some(z) = guidance {
                y = match guidance_gate {
                    None => cross(b, "attn_guid", z, None, Some(y))?,
                    Some(g) => {
                        let o = cross(b, "attn_guid", z, None, None)?;
                        b.gated_residual(y, g, o)?
                    }
                };
            }
            let n2 = b.modulate(y, pre.sc2, pre.sh2, NormKind::Rms, self.norm_eps as f32)?;
            let f = feed_forward(b, &format!("{p}.ff"), n2, d, 4 * d)?;
            b.gated_residual(y, pre.g2, f)
        })
    }

    /// `proj_in`, `time_embed`, `caption_projection`, the text bias and the rope tables.
    /// `latents` [B, N, C_in], `tsin` [B, T, 256] (sinusoid of σ·1000, T = 1 or N),
    /// `text` [Bt, L, C_cap], `mask` [Bt, L] (1 keep / 0 pad).
    // The transformer's forward inputs before the blocks, as diffusers takes them.
    #[allow(clippy::too_many_arguments)]
    pub fn embed(
        &self,
        b: &mut GraphBuilder,
        latents: Var,
        tsin: Var,
        text: Var,
        mask: Var,
        grid: VideoGrid,
        coords: &VideoCoords,
    ) -> Result<VideoStream> {
        let ctx = self.caption_projection(b, text)?;
        self.embed_video(b, latents, tsin, Some(ctx), mask, grid, coords)
    }

    /// `caption_projection`: T5 states `[Bt, L, C_cap]` → `[Bt, L, D]`.
    pub fn caption_projection(&self, b: &mut GraphBuilder, text: Var) -> Result<Var> {
        let d = self.dim();
        let c = b.linear(text, "caption_projection.linear_1", d, true)?;
        let c = b.unary(c, Unary::GeluTanh);
        b.linear(c, "caption_projection.linear_2", d, true)
    }

    /// `embed` with the caption already projected (or left out: `ctx` None).
    #[allow(clippy::too_many_arguments)]
    pub fn embed_video(
        &self,
        b: &mut GraphBuilder,
        latents: Var,
        tsin: Var,
        ctx: Option<Var>,
        mask: Var,
        grid: VideoGrid,
        coords: &VideoCoords,
    ) -> Result<VideoStream> {
        let d = self.dim();
        let x = b.linear(latents, "proj_in", d, true)?;
        let (e, temb) = b.scoped("time_embed", |b| time_embed(b, tsin, "time_embed", d))?;
        let bias = mask_to_bias(b, mask);
        let tables = video_rope(d, grid, coords)?;
        let (cos, sin) = tables.constants(b, "video_rope")?;
        Ok(VideoStream { x, e, temb, cos, sin, rope: video_rope_cfg(d), ctx, bias })
    }
}

/// Shapes of one LTX transformer graph.
#[derive(Clone, Debug, PartialEq)]
pub struct LtxSpec {
    pub batch: usize,
    pub grid: VideoGrid,
    pub coords: VideoCoords,
    /// Per-token timesteps `[B, N]` (image-to-video: clean tokens at 0) instead of one per sample.
    pub per_token_timestep: bool,
    pub text_len: usize,
    /// 1 (one caption shared by the batch) or `batch`.
    pub text_batch: usize,
    /// Also output `embedded_timestep` and `temb`.
    pub debug_outputs: bool,
}

/// Graph input names of [`build_ltx_graph`].
pub mod names {
    pub const HIDDEN_STATES: &str = "hidden_states";
    pub const TIMESTEP_PROJ: &str = "timestep_proj";
    pub const ENCODER_HIDDEN_STATES: &str = "encoder_hidden_states";
    pub const ENCODER_ATTENTION_MASK: &str = "encoder_attention_mask";
    pub const SAMPLE: &str = "sample";
    pub const EMBEDDED_TIMESTEP: &str = "embedded_timestep";
    pub const TEMB: &str = "temb";
}

/// The full `LTXVideoTransformer3DModel` forward.
///
/// Inputs: `hidden_states` [B, N, C_in] (packed latents), `timestep_proj` [B, T, 256]
/// (`timestep::sinusoid` of σ·1000; T = N when `per_token_timestep`, else 1),
/// `encoder_hidden_states` [Bt, L, caption_channels], `encoder_attention_mask` [Bt, L] (f32 1/0).
/// Output: `sample` [B, N, C_out] (+ `embedded_timestep` [B, T, D], `temb` [B, T, 6D]).
pub fn build_ltx_graph(cfg: &LtxConfig, weights: &WeightStore, spec: &LtxSpec) -> Result<Graph> {
    let mut b = GraphBuilder::new(weights);
    build_ltx_into(&mut b, cfg, spec)?;
    Ok(b.finish())
}

/// As [`build_ltx_graph`], into a given builder (e.g. a recording one).
pub fn build_ltx_into(b: &mut GraphBuilder, cfg: &LtxConfig, spec: &LtxSpec) -> Result<()> {
    if spec.batch == 0 || spec.text_len == 0 || (spec.text_batch != 1 && spec.text_batch != spec.batch) {
        bail!(
            Shape,
            "ltx graph: batch {}, text batch {} (must be 1 or the batch), text length {}",
            spec.batch,
            spec.text_batch,
            spec.text_len
        );
    }
    let n = spec.grid.tokens();
    let t = if spec.per_token_timestep { n } else { 1 };
    let lat = b.input(names::HIDDEN_STATES, &[spec.batch, n, cfg.in_channels], DType::F32);
    let ts = b.input(names::TIMESTEP_PROJ, &[spec.batch, t, SINUSOID_DIM], DType::F32);
    let text = b.input(names::ENCODER_HIDDEN_STATES, &[spec.text_batch, spec.text_len, cfg.caption_channels], DType::F32);
    let mask = b.input(names::ENCODER_ATTENTION_MASK, &[spec.text_batch, spec.text_len], DType::F32);
    let s = cfg.embed(b, lat, ts, text, mask, spec.grid, &spec.coords)?;
    let mut x = s.x;
    for i in 0..cfg.num_layers {
        let pre = cfg.block_pre(b, i, x, &s, false)?;
        x = cfg.block_post(b, i, x, &pre, &s, None)?;
    }
    let out = output_head(b, "scale_shift_table", s.e, x, "proj_out", cfg.out_channels)?;
    b.output(names::SAMPLE, out);
    if spec.debug_outputs {
        b.output(names::EMBEDDED_TIMESTEP, s.e);
        b.output(names::TEMB, s.temb);
    }
    Ok(())
}
