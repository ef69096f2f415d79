//! Reference attention: scores, mask, softmax in f64, weighted sum. It
//! materializes the score row on purpose: it is the definition, not a kernel.

use crate::graph::{AttnCfg, MaskKind};

pub struct AttnShapes {
    pub batch: usize,
    pub lq: usize,
    /// Key lengths of the (one or two) segments.
    pub lk: [usize; 2],
}

/// q [B, Lq, H·d]; segs: (k, v) [B, Lk_s, Hkv·d] per segment; mask per `cfg.mask`.
pub fn attention(
    q: &[f32],
    segs: &[(&[f32], &[f32])],
    mask: Option<&[f32]>,
    mask_batched: bool,
    s: &AttnShapes,
    cfg: &AttnCfg,
) -> Vec<f32> {
    attention_masked(q, segs, mask, None, mask_batched, s, cfg)
}

/// As `attention`, with the key mask [B, Lk_total] that `MaskKind::HeadBiasKeys` adds on
/// top of the per-head bias `mask` [B|1, H, Lq, Lk_total].
pub fn attention_masked(
    q: &[f32],
    segs: &[(&[f32], &[f32])],
    mask: Option<&[f32]>,
    key_mask: Option<&[f32]>,
    mask_batched: bool,
    s: &AttnShapes,
    cfg: &AttnCfg,
) -> Vec<f32> {
    let (h, hk, d) = (cfg.n_heads, cfg.n_kv_heads, cfg.head_dim);
    let group = h / hk;
    let lt: usize = s.lk[..segs.len()].iter().sum();
    let mut out = vec![0f32; s.batch * s.lq * h * d];
    let mut scores = vec![0f64; lt];
    for b in 0..s.batch {
        for hi in 0..h {
            let kh = hi / group;
            for i in 0..s.lq {
                let qrow = &q[(b * s.lq + i) * h * d + hi * d..][..d];
                // Scores over the concatenated keys.
                let mut j = 0;
                for (si, (k, _)) in segs.iter().enumerate() {
                    for jj in 0..s.lk[si] {
                        let krow = &k[(b * s.lk[si] + jj) * hk * d + kh * d..][..d];
                        let dot: f64 = qrow.iter().zip(krow).map(|(&a, &c)| a as f64 * c as f64).sum();
                        let mut sc = dot * cfg.scale as f64;
                        sc += match cfg.mask {
                            MaskKind::None => 0.0,
                            MaskKind::Full => {
                                let mb = if mask_batched { b } else { 0 };
                                mask.unwrap()[(mb * s.lq + i) * lt + j] as f64
                            }
                            MaskKind::Keys => mask.unwrap()[b * lt + j] as f64,
                            MaskKind::HeadBias | MaskKind::HeadBiasKeys => {
                                let mb = if mask_batched { b } else { 0 };
                                let hb = mask.unwrap()[((mb * h + hi) * s.lq + i) * lt + j] as f64;
                                let km = if cfg.mask == MaskKind::HeadBiasKeys { key_mask.unwrap()[b * lt + j] as f64 } else { 0.0 };
                                hb + km
                            }
                        };
                        if cfg.causal && j > i + (lt - s.lq) {
                            sc = f64::NEG_INFINITY;
                        }
                        scores[j] = sc;
                        j += 1;
                    }
                }
                let mx = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let mut sum = 0f64;
                for sc in scores.iter_mut() {
                    *sc = if mx == f64::NEG_INFINITY { 0.0 } else { (*sc - mx).exp() };
                    sum += *sc;
                }
                let orow = &mut out[(b * s.lq + i) * h * d + hi * d..][..d];
                let mut acc = vec![0f64; d];
                let mut j = 0;
                for (si, (_, v)) in segs.iter().enumerate() {
                    for jj in 0..s.lk[si] {
                        let p = scores[j] / sum.max(f64::MIN_POSITIVE);
                        let vrow = &v[(b * s.lk[si] + jj) * hk * d + kh * d..][..d];
                        for t in 0..d {
                            acc[t] += p * vrow[t] as f64;
                        }
                        j += 1;
                    }
                }
                for t in 0..d {
                    orow[t] = acc[t] as f32;
                }
            }
        }
    }
    out
}
