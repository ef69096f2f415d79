//! Gated fusion of the resampler maps into the guidance tokens Z
//! (docs/sgwam_heads.md §5):
//! `Z[v,k,p] = proj_tg(F_tg) + sigmoid(gate)·proj_spa(F_spa) + PE(k, p div gw, p mod gw)`,
//! tokens ordered view-major → keyframe → grid cell: index (v·K + k)·P + p.

use super::config::HeadsConfig;
use crate::bail;
use crate::error::Result;
use crate::graph::{GraphBuilder, Unary, Var};

/// The fixed sinusoidal PE table `[K·gh·gw, D]`, rows (k, r, c): h = D div 6 frequencies
/// w_j = exp(−ln θ · j / h) per axis, `axis(x) = [sin(x·w) | cos(x·w)]`,
/// `PE = [axis(k) | axis(r) | axis(c) | 0…]` (D mod 6 zero channels at the end).
/// Computed in f64 and rounded to f32, as the reference does.
pub fn fusion_pe(k: usize, gh: usize, gw: usize, d: usize, theta: f64) -> Vec<f32> {
    let h = d / 6;
    let w: Vec<f64> = (0..h).map(|j| (-theta.ln() * j as f64 / h as f64).exp()).collect();
    let mut out = vec![0f32; k * gh * gw * d];
    let mut row = 0;
    for kk in 0..k {
        for r in 0..gh {
            for c in 0..gw {
                let o = &mut out[row * d..(row + 1) * d];
                for (a, pos) in [kk, r, c].into_iter().enumerate() {
                    for j in 0..h {
                        let ang = pos as f64 * w[j];
                        o[a * 2 * h + j] = ang.sin() as f32;
                        o[a * 2 * h + h + j] = ang.cos() as f32;
                    }
                }
                row += 1;
            }
        }
    }
    out
}

/// The PE table of a config (`[K·P, D]`).
pub fn fusion_pe_for(cfg: &HeadsConfig) -> Vec<f32> {
    fusion_pe(cfg.num_keyframes, cfg.grid[0], cfg.grid[1], cfg.video_width, cfg.pe_theta)
}

/// Z from the two maps: `f_tg` `[V·K, P, d_tg]` (or `[V, K, P, d_tg]`), `f_spa` likewise
/// with d_spa, batch row v·K + k with K = `cfg.num_keyframes` (or the rank-4 shape's K).
/// Returns Z `[1, V·K·P, D]`.
pub fn fusion(b: &mut GraphBuilder, cfg: &HeadsConfig, f_tg: Var, f_spa: Var) -> Result<Var> {
    b.scoped("fusion", |b| {
        let (st, ss) = (b.shape(f_tg).to_vec(), b.shape(f_spa).to_vec());
        let p = cfg.num_grid();
        let (bk, k) = match st.as_slice() {
            [v, k, pp, _] if *pp == p => (v * k, *k),
            [bk, pp, _] if *pp == p => (*bk, cfg.num_keyframes),
            _ => bail!(Shape, "fusion: F_tg {st:?} is not [V·K, {p}, d_tg] or [V, K, {p}, d_tg]"),
        };
        if st.last() != Some(&cfg.out_dim_tg) || ss.last() != Some(&cfg.out_dim_spa) || ss[..ss.len() - 1] != st[..st.len() - 1] {
            bail!(Shape, "fusion: F_tg {st:?} and F_spa {ss:?} must share [.., P] with widths {} and {}", cfg.out_dim_tg, cfg.out_dim_spa);
        }
        if k == 0 || bk % k != 0 {
            bail!(Shape, "fusion: batch {bk} is not views × {k} keyframes");
        }
        let (v, d) = (bk / k, cfg.video_width);
        let ft = b.reshape(f_tg, &[bk, p, cfg.out_dim_tg])?;
        let fs = b.reshape(f_spa, &[bk, p, cfg.out_dim_spa])?;
        let spa = b.linear(fs, "sgwam.fusion.proj_spa", d, true)?;
        let g = b.weight("sgwam.fusion.gate", &[1])?;
        let sg = b.unary(g, Unary::Sigmoid);
        let spa = b.mul(spa, sg)?;
        let z = b.linear_res(ft, "sgwam.fusion.proj_tg", d, true, Some(spa))?;
        let z = b.reshape(z, &[v, k * p, d])?;
        let pe = b.constant("pe", &[k * p, d], fusion_pe(k, cfg.grid[0], cfg.grid[1], d, cfg.pe_theta))?;
        let z = b.add(z, pe)?;
        b.reshape(z, &[1, v * k * p, d])
    })
}
