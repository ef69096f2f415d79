//! Timestep conditioning (diffusers `Timesteps(256, flip_sin_to_cos=True,
//! downscale_freq_shift=0)` + `TimestepEmbedding` + `AdaLayerNormSingle`).
//!
//! The 256-channel sinusoid of a timestep either enters a graph as an input computed on the
//! host ([`sinusoid`]), or is computed in the graph from the sampler's σ table
//! ([`sinusoid_of_step`], the device-resident denoising loop); the MLP and the 6-way modulation
//! projection are graph ops.

use crate::error::Result;
use crate::graph::{GraphBuilder, Unary, Var};

/// The model's timestep is `τ·1000` (diffusers' `num_train_timesteps`).
pub const TIMESTEP_SCALE: f32 = 1000.0;

/// Channels of the timestep sinusoid.
pub const SINUSOID_DIM: usize = 256;

/// `[cos(t·f_0..127) | sin(t·f_0..127)]` per timestep, `f_k = exp(−ln(10000)·k/128)`,
/// evaluated in f32 in torch's order (exponent, divide, exp, product; the cos/sin of
/// the f32 argument rounded once). Returns `t.len() × 256` values, row-major.
pub fn sinusoid(t: &[f32]) -> Vec<f32> {
    let freqs = sinusoid_freqs();
    let mut out = Vec::with_capacity(t.len() * SINUSOID_DIM);
    for &tv in t {
        let args: Vec<f32> = freqs.iter().map(|&f| tv * f).collect();
        out.extend(args.iter().map(|&a| (a as f64).cos() as f32));
        out.extend(args.iter().map(|&a| (a as f64).sin() as f32));
    }
    out
}

/// The sinusoid's 128 frequencies `f_k = exp(−ln(10000)·k/128)` in f32 (torch's order).
pub fn sinusoid_freqs() -> Vec<f32> {
    let half = SINUSOID_DIM / 2;
    let neg_ln = -(10000f64.ln()) as f32;
    (0..half).map(|k| ((neg_ln * k as f32) / half as f32).exp()).collect()
}

/// The frequencies as a graph constant, for [`sinusoid_of_step`].
pub fn sinusoid_freqs_constant(b: &mut GraphBuilder) -> Result<Var> {
    b.constant("timestep_freqs", &[SINUSOID_DIM / 2], sinusoid_freqs())
}

/// [`sinusoid`] of `σ[step]·1000` computed in the graph from the σ table `sigmas` [N + 1]:
/// `[rows, tokens, 256]`, the first `clean` tokens of each row at t = 0 (joint mode's
/// conditioning frame). `freqs` is [`sinusoid_freqs_constant`].
pub fn sinusoid_of_step(b: &mut GraphBuilder, sigmas: Var, freqs: Var, step: usize, rows_tokens: [usize; 2], clean: usize) -> Result<Var> {
    b.timestep_sinusoid(sigmas, freqs, step, TIMESTEP_SCALE, rows_tokens, clean)
}

/// `AdaLayerNormSingle` under `prefix` (e.g. `time_embed`): from the sinusoid `s`
/// `[B, T, 256]` returns `(e, temb)`: `e = linear_2(silu(linear_1(s)))` `[B, T, d]`
/// (the embedded timestep) and `temb = linear(silu(e))` `[B, T, 6d]`.
pub fn time_embed(b: &mut GraphBuilder, s: Var, prefix: &str, d: usize) -> Result<(Var, Var)> {
    let h = b.linear(s, &format!("{prefix}.emb.timestep_embedder.linear_1"), d, true)?;
    let h = b.unary(h, Unary::Silu);
    let e = b.linear(h, &format!("{prefix}.emb.timestep_embedder.linear_2"), d, true)?;
    let se = b.unary(e, Unary::Silu);
    let temb = b.linear(se, &format!("{prefix}.linear"), 6 * d, true)?;
    Ok((e, temb))
}

/// `n` modulation rows `table[j] + temb[.., j·d..(j+1)·d]` from a `[n, d]` weight and
/// `temb` `[B, T, n·d]`: one broadcast add, then one slice per row (each `[B, T, d]`).
pub fn ada_values(b: &mut GraphBuilder, table: &str, temb: Var, n: usize, d: usize) -> Result<Vec<Var>> {
    let ts = b.shape(temb).to_vec();
    if ts.len() != 3 || ts[2] != n * d {
        crate::bail!(Shape, "{table}: modulation input {ts:?} is not [B, T, {n}·{d}]");
    }
    let w = b.weight(table, &[n, d])?;
    let t4 = b.reshape(temb, &[ts[0], ts[1], n, d])?;
    let sum = b.add(t4, w)?;
    let mut out = Vec::with_capacity(n);
    for j in 0..n {
        let s = b.slice(sum, 2, j, 1)?;
        out.push(b.reshape(s, &[ts[0], ts[1], d])?);
    }
    Ok(out)
}

/// [`ada_values`] of row `step` of `temb_steps` `[steps, 1, n·d]` (every step's timestep
/// embedding of an unrolled loop): the table is added to all steps' rows once per graph
/// ([`GraphBuilder::once`]), and each step slices its `n` rows `[1, 1, d]` out of that sum, so
/// the loop runs one add per table instead of one per step.
pub fn ada_values_of_step(b: &mut GraphBuilder, table: &str, temb_steps: Var, step: usize, n: usize, d: usize) -> Result<Vec<Var>> {
    let ts = b.shape(temb_steps).to_vec();
    if ts.len() != 3 || ts[1] != 1 || ts[2] != n * d || step >= ts[0] {
        crate::bail!(Shape, "{table}: modulation input {ts:?} is not [steps > {step}, 1, {n}·{d}]");
    }
    let steps = ts[0];
    let sum = b.once(format!("ada_values_of_step {table} {}", temb_steps.0), |b| {
        let w = b.weight(table, &[n, d])?;
        let t = b.reshape(temb_steps, &[steps, n, d])?;
        let sum = b.add(t, w)?;
        b.reshape(sum, &[steps * n, 1, d])
    })?;
    (0..n).map(|j| b.slice(sum, 0, step * n + j, 1)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sinusoid_layout_cos_first() {
        let s = sinusoid(&[0.0, 700.0]);
        assert_eq!(s.len(), 512);
        // t = 0: cos = 1, sin = 0.
        assert!(s[..128].iter().all(|&c| c == 1.0));
        assert!(s[128..256].iter().all(|&x| x == 0.0));
        // k = 0 has frequency 1: cos(700), sin(700).
        assert!((s[256] - 700f64.cos() as f32).abs() < 1e-6);
        assert!((s[256 + 128] - 700f64.sin() as f32).abs() < 1e-6);
        // The last frequency is exp(−ln(1e4)·127/128), not 1e-4 (divides by 128, not 127).
        let f127 = (-(10000f64.ln()) * 127.0 / 128.0).exp();
        assert!((s[256 + 127] - (700.0 * f127).cos() as f32).abs() < 1e-5);
    }
}
