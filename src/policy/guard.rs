//! What a control step refuses (docs/limits.md): requests whose work or memory has no sane
//! bound (instruction length, vision patches, step counts, guidance scale), a state far
//! outside the bundle's normalization statistics, graphs whose activations do not fit the
//! memory the system has, and actions that are non-finite or far outside the statistics —
//! the output drives a robot arm, so an implausible chunk is an error, never exit 0.
//!
//! Pure functions over the request, the bundle's statistics and the graphs; `Policy::infer`
//! calls them.

use crate::bail;
use crate::bundle::{Bundle, NormMode};
use crate::error::{Error, Result};
use crate::graph::{Graph, Op};
use crate::limits;
use crate::model::qwen3_5::preprocess::{smart_resize, PreprocessConfig};

use super::{InferOptions, Observation, Policy};

/// Checks everything about one request that can be checked before any model work: the
/// instruction (bytes, then planner and T5 tokens), each view's vision patch count, the step
/// count and guidance scale in force, and the state against the statistics.
pub fn check_request(p: &Policy, obs: &Observation, opts: &InferOptions) -> Result<()> {
    check_instruction(
        &obs.instruction,
        |t| Ok(p.tokenizer.encode(t)?.len()),
        |t| Ok(p.t5.tokenizer.pieces(t)?.len()),
        p.t5.cfg.max_length,
    )?;
    for (name, im) in &obs.images {
        check_vision_patches(&format!("view {name}"), im.h, im.w, &p.preprocess)?;
    }
    let steps = opts.num_steps.unwrap_or(p.bundle.sampler.num_steps);
    limits::check_steps("num_steps", steps)?;
    let w = opts.guidance_scale.unwrap_or(p.bundle.sampler.guidance_scale);
    limits::check_guidance("guidance scale", w as f64)?;
    if obs.state.len() == p.bundle.dims.state_dim {
        let normalized = p.bundle.normalize_state(&obs.state)?;
        check_state(&p.bundle, &obs.state, &normalized)?;
    }
    Ok(())
}

/// The instruction's limits: UTF-8 bytes first (cheap, and it bounds the tokenizers' time),
/// then planner tokens, then T5 pieces against what T5 reads (`max_length − 1` pieces and
/// EOS; longer instructions would be cut silently, changing what the robot is told).
pub fn check_instruction(
    text: &str,
    planner_tokens: impl Fn(&str) -> Result<usize>,
    t5_pieces: impl Fn(&str) -> Result<usize>,
    t5_max_length: usize,
) -> Result<()> {
    let max_bytes = limits::INSTRUCTION_BYTES.get_usize()?;
    if text.len() > max_bytes {
        return Err(limits::INSTRUCTION_BYTES.exceeded("instruction", text.len(), max_bytes));
    }
    let max_tokens = limits::INSTRUCTION_TOKENS.get_usize()?;
    let n = planner_tokens(text)?;
    if n > max_tokens {
        return Err(limits::INSTRUCTION_TOKENS.exceeded("instruction", n, max_tokens));
    }
    let pieces = t5_pieces(text)?;
    if pieces + 1 > t5_max_length {
        bail!(
            Input,
            "instruction: {pieces} T5 tokens, but the text encoder reads at most {} (its max_length {t5_max_length}, EOS included); shorten the instruction",
            t5_max_length.saturating_sub(1)
        );
    }
    Ok(())
}

/// Vision patches an `h × w` image becomes after the planner's resize, against
/// `limits::VISION_PATCHES` (the vision tower's attention time grows with their square).
pub fn check_vision_patches(what: &str, h: usize, w: usize, cfg: &PreprocessConfig) -> Result<usize> {
    let (th, tw) = if cfg.do_resize { smart_resize(h, w, cfg.factor(), cfg.min_pixels, cfg.max_pixels)? } else { (h, w) };
    let n = (th / cfg.patch_size).saturating_mul(tw / cfg.patch_size);
    let max = limits::VISION_PATCHES.get_usize()?;
    if n > max {
        return Err(limits::VISION_PATCHES.exceeded(
            &format!(
                "{what}: {h}×{w} image (resized to {th}×{tw}); send smaller frames or lower the bundle's preprocessor size.longest_edge"
            ),
            n,
            max,
        ));
    }
    Ok(n)
}

/// A state whose normalized value (quantile statistics map q01..q99 to ±1, mean/std one std
/// to ±1) lies far outside the statistics (`limits::STATE_NORMALIZED`)
/// is an error naming the dimension, the raw value and the statistics' range: the model never
/// saw such a state, so its actions would be a guess.
pub fn check_state(bundle: &Bundle, raw: &[f32], normalized: &[f32]) -> Result<()> {
    let max = limits::STATE_NORMALIZED.get()? as f32;
    let stats = &bundle.normalization().state;
    for (i, (&r, &x)) in raw.iter().zip(normalized).enumerate() {
        if !x.is_finite() {
            bail!(NonFinite, "state[{i}] = {r} normalizes to {x}");
        }
        if x.abs() > max {
            let range = match stats.mode {
                NormMode::Quantile => format!(
                    "q01..q99 = {}..{}",
                    stats.q01.as_ref().map_or(f64::NAN, |v| v[i]),
                    stats.q99.as_ref().map_or(f64::NAN, |v| v[i])
                ),
                NormMode::MeanStd => format!(
                    "mean {} ± std {}",
                    stats.mean.as_ref().map_or(f64::NAN, |v| v[i]),
                    stats.std.as_ref().map_or(f64::NAN, |v| v[i])
                ),
            };
            return Err(Error::Input(format!(
                "state[{i}] = {r} lies far outside the bundle's statistics ({range}): normalized {x:.3}, limit ±{max} \
                 (wrong units or joint order, or statistics of another robot?; set {} to allow it)",
                limits::STATE_NORMALIZED.env
            )));
        }
    }
    Ok(())
}

/// Model-space actions must be finite and within `limits::ACTION_NORMALIZED` of the
/// statistics' range; the error names the first bad value and the likely cause.
pub fn check_actions(actions_n: &[f32], action_dim: usize, guidance_scale: f32) -> Result<()> {
    let max = limits::ACTION_NORMALIZED.get()? as f32;
    let cause = if guidance_scale > 3.0 {
        format!("the guidance scale {guidance_scale} amplifies the guided − unguided difference; try a smaller one")
    } else {
        "check the bundle's weights and normalization statistics".to_string()
    };
    let at = |i: usize| format!("action [{}, {}]", i / action_dim.max(1), i % action_dim.max(1));
    if let Some(i) = actions_n.iter().position(|x| !x.is_finite()) {
        bail!(NonFinite, "the model produced a non-finite {} ({}): {cause}", at(i), actions_n[i]);
    }
    if let Some(i) = actions_n.iter().position(|x| x.abs() > max) {
        bail!(
            Input,
            "the model produced {} = {} in normalized units, beyond ±{max} of the statistics' range: {cause} (set {} to allow it)",
            at(i),
            actions_n[i],
            limits::ACTION_NORMALIZED.env
        );
    }
    Ok(())
}

/// Peak bytes of a graph's activations when each value is freed after its last use (the
/// CPU backend's schedule; the wgpu plan reuses slots at least as well). Weights and
/// constants are not counted: they are mapped or already resident.
pub fn activation_peak_bytes(g: &Graph) -> u64 {
    let last = g.last_uses();
    let mut frees: Vec<Vec<usize>> = vec![vec![]; g.nodes.len()];
    for (j, &l) in last.iter().enumerate() {
        if l < g.nodes.len() {
            frees[l].push(j);
        }
    }
    let bytes = |j: usize| -> u64 {
        let n = &g.nodes[j];
        if matches!(n.op, Op::Weight { .. } | Op::Constant { .. }) {
            return 0;
        }
        n.shape.iter().try_fold(n.dtype.size() as u64, |a, &d| a.checked_mul(d as u64)).unwrap_or(u64::MAX)
    };
    let (mut live, mut peak) = (0u64, 0u64);
    for (i, freed) in frees.iter().enumerate() {
        live = live.saturating_add(bytes(i));
        peak = peak.max(live);
        for &j in freed {
            live = live.saturating_sub(bytes(j));
        }
    }
    peak
}

/// Refuses to run `g` when its activation peak exceeds the memory available now, with
/// "needs X, have Y" naming `component`.
pub fn check_graph_memory(g: &Graph, component: &str) -> Result<()> {
    limits::check_memory(&format!("{component} graph activations"), activation_peak_bytes(g))
}
