//! Reference flow-matching sampler ops: the Euler step fused with the CFG combine and the
//! timestep sinusoid from the σ table. f32 in the host sampler's order (`sampler::cfg_combine`,
//! `sampler::euler_step`, `model::ltx::timestep::sinusoid`), so the device loop on this backend
//! gives the host loop's bits.

/// `x + (σ[step + 1] − σ[step])·(v_u + w·(v_c − v_u))` per element; `v` holds `v_c` then, with
/// `w`, `v_u` (each `x.len()` values).
pub fn euler_step(x: &[f32], v: &[f32], sigmas: &[f32], w: Option<f32>, step: usize) -> Vec<f32> {
    let n = x.len();
    let dt = sigmas[step + 1] - sigmas[step];
    let (vc, vu) = v.split_at(n);
    x.iter()
        .enumerate()
        .map(|(i, &xi)| {
            let vel = match w {
                Some(w) => vu[i] + w * (vc[i] - vu[i]),
                None => vc[i],
            };
            xi + dt * vel
        })
        .collect()
}

/// `Op::TimestepSinusoid`'s fields.
#[derive(Clone, Copy, Debug)]
pub struct Sinusoid {
    pub step: usize,
    pub scale: f32,
    pub clean: usize,
    pub row_steps: bool,
}

/// `[cos(t·f) | sin(t·f)]` per token of `rows × tokens`, `t = σ[step]·scale` (f32; row b
/// `σ[step + b]·scale` with `row_steps`) except the first `clean` tokens of each row (t = 0);
/// the cosine and sine of the f32 argument are taken in f64 and rounded once.
pub fn timestep_sinusoid(sigmas: &[f32], freqs: &[f32], s: Sinusoid, rows: usize, tokens: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(rows * tokens * 2 * freqs.len());
    for row in 0..rows {
        let t_noisy = sigmas[s.step + if s.row_steps { row } else { 0 }] * s.scale;
        for j in 0..tokens {
            let t = if j < s.clean { 0.0 } else { t_noisy };
            out.extend(freqs.iter().map(|&f| ((t * f) as f64).cos() as f32));
            out.extend(freqs.iter().map(|&f| ((t * f) as f64).sin() as f32));
        }
    }
    out
}
