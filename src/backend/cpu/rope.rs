//! Reference rotary embedding: rotates pairs of dims by per-(token, pair) angles.

use crate::graph::{RopeCfg, RopePairing};

/// x [B, L, H·d]; cos/sin [B|1, L, rot/2].
pub fn rope(x: &[f32], batch: usize, len: usize, cos: &[f32], sin: &[f32], cs_batched: bool, c: &RopeCfg) -> Vec<f32> {
    let mut y = x.to_vec();
    let half = c.rot_dims / 2;
    for b in 0..batch {
        for l in 0..len {
            let cb = if cs_batched { b } else { 0 };
            let t = (cb * len + l) * half;
            for h in 0..c.n_heads {
                let base = (b * len + l) * c.n_heads * c.head_dim + h * c.head_dim + c.rot_offset;
                for i in 0..half {
                    let (i0, i1) = match c.pairing {
                        RopePairing::Half => (base + i, base + i + half),
                        RopePairing::Interleaved => (base + 2 * i, base + 2 * i + 1),
                    };
                    let (co, si) = (cos[t + i] as f64, sin[t + i] as f64);
                    let (a, bb) = (x[i0] as f64, x[i1] as f64);
                    y[i0] = (a * co - bb * si) as f32;
                    y[i1] = (bb * co + a * si) as f32;
                }
            }
        }
    }
    y
}
