//! Reference gated delta rule: the token-by-token recurrence of SPEC §2, in f64,
//! with the input preparation (`Op::GatedDeltaRule`) done per token the same way.

use crate::graph::DeltaCfg;

/// torch's softplus (beta 1, threshold 20).
pub fn softplus(x: f64) -> f64 {
    if x > 20.0 {
        x
    } else {
        x.exp().ln_1p()
    }
}

/// qkv [B, L, 2·nk·dk + nv·dv], a and b [B, L, nv], a_log and dt_bias [nv] → o [B, L, nv·dv].
// The CPU twin takes the operands and shapes as the kernel binds them, one argument each.
#[allow(clippy::too_many_arguments)]
pub fn gated_delta_rule(
    qkv: &[f32],
    a: &[f32],
    b: &[f32],
    a_log: &[f32],
    dt_bias: &[f32],
    batch: usize,
    len: usize,
    cfg: &DeltaCfg,
) -> Vec<f32> {
    let (nk, nv, dk, dv) = (cfg.n_k_heads, cfg.n_v_heads, cfg.k_dim, cfg.v_dim);
    let c = cfg.channels();
    let group = nv / nk;
    let mut out = vec![0f32; batch * len * nv * dv];
    let mut s = vec![0f64; dk * dv];
    let (mut q, mut k) = (vec![0f64; dk], vec![0f64; dk]);
    let q_scale = 1.0 / (dk as f64).sqrt();
    for bi in 0..batch {
        for h in 0..nv {
            let kh = h / group;
            s.iter_mut().for_each(|x| *x = 0.0);
            for t in 0..len {
                let row = &qkv[(bi * len + t) * c..][..c];
                let qr = &row[kh * dk..][..dk];
                let kr = &row[nk * dk + kh * dk..][..dk];
                let vr = &row[2 * nk * dk + h * dv..][..dv];
                let nq = 1.0 / (qr.iter().map(|&x| x as f64 * x as f64).sum::<f64>() + 1e-6).sqrt();
                let nkk = 1.0 / (kr.iter().map(|&x| x as f64 * x as f64).sum::<f64>() + 1e-6).sqrt();
                for d in 0..dk {
                    q[d] = qr[d] as f64 * nq * q_scale;
                    k[d] = kr[d] as f64 * nkk;
                }
                let gi = (bi * len + t) * nv + h;
                let beta = 1.0 / (1.0 + (-(b[gi] as f64)).exp());
                let g = -(a_log[h] as f64).exp() * softplus(a[gi] as f64 + dt_bias[h] as f64);
                let decay = g.exp();
                s.iter_mut().for_each(|x| *x *= decay);
                let o = &mut out[(bi * len + t) * nv * dv + h * dv..][..dv];
                for j in 0..dv {
                    // δ_j = β (v_j − Σ_d S[d, j] k_d); S[:, j] += k δ_j; o_j = Σ_d S[d, j] q_d.
                    let ks: f64 = (0..dk).map(|d| s[d * dv + j] * k[d]).sum();
                    let delta = beta * (vr[j] as f64 - ks);
                    let mut acc = 0f64;
                    for d in 0..dk {
                        s[d * dv + j] += k[d] * delta;
                        acc += s[d * dv + j] * q[d];
                    }
                    o[j] = acc as f32;
                }
            }
        }
    }
    out
}
