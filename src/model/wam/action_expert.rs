//! The action expert (`action_expert.*`, docs/sgwam_heads.md §7): a state token and H action
//! tokens, their own AdaLN-single from the action timestep, 1D rope, one block per video block
//! whose self-attention is the joint attention over [that layer's video K/V ; action K/V].

use crate::bail;
use crate::error::Result;
use crate::graph::{GraphBuilder, MaskKind, NormKind, RopeCfg, Var};
use crate::model::ltx::rope::{action_rope, action_rope_cfg};
use crate::model::ltx::timestep::{ada_values, ada_values_of_step, time_embed, TIMESTEP_SCALE};
use crate::model::ltx::transformer::{attn_cfg, feed_forward, output_head, output_head_of_step, self_qkv, BlockPre};

use super::WamConfig;

/// The values every action block reads.
#[derive(Clone, Copy, Debug)]
pub struct ActionStream {
    /// Tokens [B, 1 + H, D_a] (state first).
    pub x: Var,
    /// Embedded action timestep [B, 1, D_a] and its 6·D_a projection; with `temb_step`, both are
    /// every step's ([steps, 1, D_a], [steps, 1, 6·D_a]) and this stream is step `temb_step`'s:
    /// the blocks and the output head add their tables to all steps' rows once per chunk.
    pub e: Var,
    pub temb: Var,
    pub temb_step: Option<usize>,
    pub cos: Var,
    pub sin: Var,
    pub rope: RopeCfg,
}

/// What an action stream reads that does not change over the denoising steps: the state token
/// and the rope tables.
#[derive(Clone, Copy, Debug)]
pub struct ActionFixed {
    /// `state_in(state)` [B, 1, D_a].
    pub state: Var,
    pub cos: Var,
    pub sin: Var,
    pub rope: RopeCfg,
}

/// `state_in` over `state` [B, S] and the 1D rope tables.
pub fn prep_fixed(b: &mut GraphBuilder, cfg: &WamConfig, state: Var) -> Result<ActionFixed> {
    let a = &cfg.action_expert;
    let da = a.hidden_size;
    let ss = b.shape(state).to_vec();
    if ss.len() != 2 || ss[1] != a.state_dim {
        bail!(Shape, "action expert: state {ss:?} does not fit [B, {}]", a.state_dim);
    }
    let s = b.linear(state, "action_expert.state_in", da, true)?;
    let s = b.reshape(s, &[ss[0], 1, da])?;
    let (h, hd) = (cfg.transformer.num_attention_heads, cfg.transformer.attention_head_dim);
    let tables = action_rope(1 + a.action_horizon, hd, a.rope_theta as f32)?;
    let (cos, sin) = tables.constants(b, "action_rope")?;
    Ok(ActionFixed { state: s, cos, sin, rope: action_rope_cfg(h, hd) })
}

/// The embedded action timestep: `e` [B, 1, D_a] and its 6·D_a projection `temb`; with `step`,
/// every step's `e` and `temb` and the step to read ([`TimeEmbed::step`]).
#[derive(Clone, Copy, Debug)]
pub struct TimeEmbed {
    pub e: Var,
    pub temb: Var,
    pub step: Option<usize>,
}

/// `time_embed` of `tsin` [B, 1, 256].
pub fn time_embed_of(b: &mut GraphBuilder, cfg: &WamConfig, tsin: Var) -> Result<TimeEmbed> {
    let da = cfg.action_expert.hidden_size;
    let (e, temb) = b.scoped("action_expert.time_embed", |b| time_embed(b, tsin, "action_expert.time_embed", da))?;
    Ok(TimeEmbed { e, temb, step: None })
}

/// The action timestep embedding of every step of a denoising loop at once: it depends on the
/// σ table only, so its MLP runs as one batch of `steps` rows per chunk instead of once per step.
/// `sigmas` [steps + 1], `freqs` the sinusoid's frequencies → [steps, 1, ·]; [`TimeEmbed::step`]
/// takes one step's rows (read in place where the backend can).
pub fn time_embed_steps(b: &mut GraphBuilder, cfg: &WamConfig, sigmas: Var, freqs: Var, steps: usize) -> Result<TimeEmbed> {
    let ts = b.scoped("action_expert.time_embed", |b| b.timestep_sinusoid_steps(sigmas, freqs, 0, steps, TIMESTEP_SCALE))?;
    time_embed_of(b, cfg, ts)
}

impl TimeEmbed {
    /// Step `step` of a [`time_embed_steps`] embedding: `e` and `temb` whole, so that each
    /// block and the output head add their tables to all steps' rows once per chunk and read
    /// the step's rows of the sum ([`ada_values_of_step`], [`output_head_of_step`]).
    pub fn step(&self, b: &mut GraphBuilder, step: usize) -> Result<TimeEmbed> {
        let steps = b.shape(self.e)[0];
        if step >= steps {
            bail!(Shape, "action expert: step {step} of a timestep embedding of {steps} steps");
        }
        Ok(TimeEmbed { step: Some(step), ..*self })
    }
}

/// One step's action stream over the fixed part: `action_in` of `actions` [B, H, A] after the
/// state token, with the step's embedded timestep `t` ([B, 1, ·], or every step's [steps, 1, ·]
/// with `t.step`).
pub fn prep_step(b: &mut GraphBuilder, cfg: &WamConfig, fixed: &ActionFixed, actions: Var, t: TimeEmbed) -> Result<ActionStream> {
    let a = &cfg.action_expert;
    let da = a.hidden_size;
    let bs = b.shape(fixed.state)[0];
    let rows = if t.step.is_some() { b.shape(t.e)[0] } else { bs };
    if b.shape(actions) != [bs, a.action_horizon, a.action_dim] || b.shape(t.e) != [rows, 1, da] {
        bail!(
            Shape,
            "action expert: actions {:?}, embedded timestep {:?} do not fit [{bs}, {}, {}], [{rows}, 1, {da}]",
            b.shape(actions),
            b.shape(t.e),
            a.action_horizon,
            a.action_dim
        );
    }
    let x = b.linear(actions, "action_expert.action_in", da, true)?;
    let x = b.concat(&[fixed.state, x], 1)?;
    Ok(ActionStream { x, e: t.e, temb: t.temb, temb_step: t.step, cos: fixed.cos, sin: fixed.sin, rope: fixed.rope })
}

/// `state_in`, `action_in`, `time_embed`, the 1D rope. `state` [B, S], `actions` [B, H, A],
/// `tsin` [B, 1, 256].
pub fn prep(b: &mut GraphBuilder, cfg: &WamConfig, state: Var, actions: Var, tsin: Var) -> Result<ActionStream> {
    let fixed = prep_fixed(b, cfg, state)?;
    if b.shape(tsin).len() != 3 || b.shape(tsin)[..2] != [b.shape(fixed.state)[0], 1] {
        bail!(Shape, "action expert: timestep {:?} does not fit [{}, 1, 256]", b.shape(tsin), b.shape(fixed.state)[0]);
    }
    let t = time_embed_of(b, cfg, tsin)?;
    prep_step(b, cfg, &fixed, actions, t)
}

/// The stream as one batch of `branches` (CFG: the guided and the unguided pass): the tokens
/// repeated; the timestep embedding of batch 1 broadcasts.
pub fn branches(b: &mut GraphBuilder, s: &ActionStream, branches: usize) -> Result<ActionStream> {
    if branches == 1 {
        return Ok(*s);
    }
    if b.shape(s.x)[0] != 1 {
        bail!(Shape, "action stream of batch {:?}: only a batch-1 stream is repeated over CFG branches", b.shape(s.x));
    }
    let x = b.concat(&vec![s.x; branches], 0)?;
    Ok(ActionStream { x, ..*s })
}

/// Every action block against its layer's video K/V `[B, V·N, D]`, then the head → the velocity
/// [B, H, A].
pub fn layers(b: &mut GraphBuilder, cfg: &WamConfig, s: &ActionStream, video_kv: &[(Var, Var)]) -> Result<Var> {
    let mut x = s.x;
    for (i, &(k, v)) in video_kv.iter().enumerate() {
        let pre = block_pre(b, cfg, i, x, s)?;
        x = block_post(b, cfg, i, x, &pre, k, v)?;
    }
    head(b, cfg, x, s)
}

/// Block i's first half: modulation rows, `norm1` + modulate, attn1 q/k/v (D_a → D, qk-norm,
/// 1D rope).
pub fn block_pre(b: &mut GraphBuilder, cfg: &WamConfig, i: usize, x: Var, s: &ActionStream) -> Result<BlockPre> {
    let (da, d) = (cfg.action_expert.hidden_size, cfg.dim());
    let p = format!("action_expert.transformer_blocks.{i}");
    b.scoped(&p, |b| {
        let table = format!("{p}.scale_shift_table");
        let m = match s.temb_step {
            None => ada_values(b, &table, s.temb, 6, da)?,
            Some(step) => ada_values_of_step(b, &table, s.temb, step, 6, da)?,
        };
        let n = b.modulate(x, m[1], m[0], NormKind::Rms, cfg.action_expert.norm_eps as f32)?;
        let (q, k, v) = self_qkv(b, &format!("{p}.attn1"), n, d, Some((s.cos, s.sin, s.rope)), false)?;
        Ok(BlockPre { q, k, v, g1: m[2], sh2: m[3], sc2: m[4], g2: m[5] })
    })
}

/// Joint attention of the action queries `q_a` [B, 1+H, D]: one softmax over
/// `[k_video ; k_a]` with values `[v_video ; v_a]`, no mask. `k_video`/`v_video` [B, V·N, D]
/// are read in place as the first key segment of the fused attention op, the action keys as
/// its second: no concatenated copy is built.
pub fn joint_attention(b: &mut GraphBuilder, cfg: &WamConfig, q_a: Var, k_video: Var, v_video: Var, k_a: Var, v_a: Var) -> Result<Var> {
    let (h, hd) = (cfg.transformer.num_attention_heads, cfg.transformer.attention_head_dim);
    b.attention(q_a, k_video, v_video, Some((k_a, v_a)), None, attn_cfg(h, hd, MaskKind::None, true))
}

/// Block i's second half: joint attention against this layer's video K/V, gated residual,
/// gated FFN.
pub fn block_post(b: &mut GraphBuilder, cfg: &WamConfig, i: usize, x: Var, pre: &BlockPre, k_video: Var, v_video: Var) -> Result<Var> {
    let a = &cfg.action_expert;
    let da = a.hidden_size;
    let p = format!("action_expert.transformer_blocks.{i}");
    b.scoped(&p, |b| {
        let o = b.scoped("attn1", |b| joint_attention(b, cfg, pre.q, k_video, v_video, pre.k, pre.v))?;
        let o = b.linear(o, &format!("{p}.attn1.to_out.0"), da, true)?;
        let x = b.gated_residual(x, pre.g1, o)?;
        let n2 = b.modulate(x, pre.sc2, pre.sh2, NormKind::Rms, a.norm_eps as f32)?;
        let f = feed_forward(b, &format!("{p}.ff"), n2, da, a.ffn_mult * da)?;
        b.gated_residual(x, pre.g2, f)
    })
}

/// Output head: `(shift, scale) = action_expert.scale_shift_table + e`, LayerNorm₀, `action_out`;
/// the state token's row is dropped → [B, H, A].
pub fn head(b: &mut GraphBuilder, cfg: &WamConfig, x: Var, s: &ActionStream) -> Result<Var> {
    let a = &cfg.action_expert;
    let (table, proj) = ("action_expert.scale_shift_table", "action_expert.action_out");
    let out = match s.temb_step {
        Some(step) => output_head_of_step(b, table, s.e, step, x, proj, a.action_dim)?,
        None => output_head(b, table, s.e, x, proj, a.action_dim)?,
    };
    b.slice(out, 1, 1, a.action_horizon)
}
