//! Reference causal depthwise conv1d over time (Gated DeltaNet's short conv).

/// x [B, L, C], w [C, K] → y [B, L, C]: y[b,t,c] = Σ_j w[c,j]·x[b, t−(K−1)+j, c], zero
/// before t = 0; then SiLU when `silu`. f64 accumulation.
pub fn causal_conv1d(x: &[f32], w: &[f32], batch: usize, len: usize, c: usize, k: usize, silu: bool) -> Vec<f32> {
    let mut y = vec![0f32; batch * len * c];
    for b in 0..batch {
        for t in 0..len {
            for ch in 0..c {
                let mut acc = 0f64;
                for j in 0..k {
                    // Source time t − (K−1) + j; negative times are the zero padding.
                    if t + j + 1 >= k {
                        let tt = t + j + 1 - k;
                        acc += w[ch * k + j] as f64 * x[(b * len + tt) * c + ch] as f64;
                    }
                }
                if silu {
                    acc /= 1.0 + (-acc).exp();
                }
                y[(b * len + t) * c + ch] = acc as f32;
            }
        }
    }
    y
}
