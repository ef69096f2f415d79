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

/// `[cos(t·f) | sin(t·f)]` per token of `rows × tokens`, `t = σ[step]·scale` (f32) except the
/// first `clean` tokens of each row (t = 0); the cosine and sine of the f32 argument are taken in
/// f64 and rounded once.
pub fn timestep_sinusoid(sigmas: &[f32], freqs: &[f32], step: usize, scale: f32, clean: usize, rows: usize, tokens: usize) -> Vec<f32> {
    let t_noisy = sigmas[step] * scale;
    let mut out = Vec::with_capacity(rows * tokens * 2 * freqs.len());
    for _ in 0..rows {
        for j in 0..tokens {
            let t = if j < clean { 0.0 } else { t_noisy };
            out.extend(freqs.iter().map(|&f| ((t * f) as f64).cos() as f32));
            out.extend(freqs.iter().map(|&f| ((t * f) as f64).sin() as f32));
        }
    }
    out
}
