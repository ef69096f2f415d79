//! Attention with a per-head additive bias (`MaskKind::HeadBias`, T5's
//! relative position bias) alone or with a key mask on top
//! (`MaskKind::HeadBiasKeys`), on every kernel variant: odd lengths, length 1,
//! more keys than one 64-wide tile, a broadcast and a batched bias, GQA,
//! causal, two key segments, scale 1 (T5) and 1/√d.

use crate::harness::*;
use sgwam::graph::*;
use sgwam::tensor::{DType, Tensor};
use sgwam::weights::WeightStore;

struct BiasCase {
    b: usize,
    lq: usize,
    lk: usize,
    lk2: usize,
    h: usize,
    hk: usize,
    d: usize,
    causal: bool,
    /// The bias has batch B (else 1, broadcast).
    batched: bool,
    keys: bool,
    /// 1.0 as in T5, else 1/√d.
    unscaled: bool,
}

fn bias_case(c: BiasCase) {
    let name = format!(
        "attention head-bias b{} lq{} lk{}+{} h{}/{} d{} causal{} batched{} keys{} unscaled{}",
        c.b, c.lq, c.lk, c.lk2, c.h, c.hk, c.d, c.causal, c.batched, c.keys, c.unscaled
    );
    let case = Case::build(&name, TOL_F32, WeightStore::new(), |b, ins, rng| {
        // q, k scaled so that unscaled (T5) logits stay O(1).
        let qstd = if c.unscaled { 1.0 / (c.d as f32).sqrt() } else { 1.0 };
        let q = rand_input(b, ins, rng, "q", &[c.b, c.lq, c.h * c.d], qstd);
        let k = rand_input(b, ins, rng, "k", &[c.b, c.lk, c.hk * c.d], 1.0);
        let v = rand_input(b, ins, rng, "v", &[c.b, c.lk, c.hk * c.d], 1.0);
        let kv2 = if c.lk2 > 0 {
            Some((
                rand_input(b, ins, rng, "k2", &[c.b, c.lk2, c.hk * c.d], 1.0),
                rand_input(b, ins, rng, "v2", &[c.b, c.lk2, c.hk * c.d], 1.0),
            ))
        } else {
            None
        };
        let lt = c.lk + c.lk2;
        let bb = if c.batched { c.b } else { 1 };
        // A bias of N(0, 1.5) with a few strongly negative entries (not −∞: a row may stay visible).
        let n = bb * c.h * c.lq * lt;
        let data: Vec<f32> = (0..n).map(|_| if rng.uniform() < 0.1 { -1.0e4 } else { 1.5 * rng.normal() }).collect();
        ins.insert("bias".into(), Tensor::new(&[bb, c.h, c.lq, lt], data).unwrap());
        let bias = b.input("bias", &[bb, c.h, c.lq, lt], DType::F32);
        let key_mask = if c.keys {
            // T5's key padding: 0 for visible keys, f32::MIN (torch's finfo.min) for padded ones;
            // the first key always visible.
            let mut m = vec![0f32; c.b * lt];
            for bi in 0..c.b {
                let keep = 1 + rng.below(lt);
                for j in keep..lt {
                    m[bi * lt + j] = f32::MIN;
                }
            }
            ins.insert("km".into(), Tensor::new(&[c.b, lt], m).unwrap());
            Some(b.input("km", &[c.b, lt], DType::F32))
        } else {
            None
        };
        let cfg = AttnCfg {
            n_heads: c.h,
            n_kv_heads: c.hk,
            head_dim: c.d,
            scale: if c.unscaled { 1.0 } else { 1.0 / (c.d as f32).sqrt() },
            causal: c.causal,
            mask: MaskKind::None, // set by attention_biased
            two_segments: c.lk2 > 0,
        };
        let y = b.attention_biased(q, k, v, kv2, bias, key_mask, cfg).unwrap();
        b.output("y", y);
    });
    let want = if c.keys { MaskKind::HeadBiasKeys } else { MaskKind::HeadBias };
    let attn = case.graph.nodes.iter().find_map(|n| if let Op::Attention(a) = &n.op { Some(*a) } else { None }).unwrap();
    assert_eq!(attn.mask, want, "{name}: attention_biased set the mask kind");
    let r = case.check();
    eprintln!("{}: {:?}", case.name, r);
}

fn base() -> BiasCase {
    BiasCase { b: 1, lq: 1, lk: 1, lk2: 0, h: 1, hk: 1, d: 8, causal: false, batched: false, keys: false, unscaled: true }
}

#[test]
fn head_bias_t5_self_attention() {
    // The T5 encoder pattern: Lq = Lk, scale 1, bias broadcast over batch, with and without key padding.
    for &(l, h, d) in &[(1, 1, 8), (40, 4, 8), (65, 6, 64), (130, 3, 24)] {
        for keys in [false, true] {
            bias_case(BiasCase { b: 2, lq: l, lk: l, h, hk: h, d, keys, ..base() });
        }
    }
}

#[test]
fn head_bias_batched_gqa_causal_scaled() {
    bias_case(BiasCase { b: 3, lq: 17, lk: 17, h: 4, hk: 2, d: 32, batched: true, ..base() });
    bias_case(BiasCase { b: 2, lq: 9, lk: 70, h: 8, hk: 1, d: 16, batched: true, keys: true, unscaled: false, ..base() });
    // Causal over a cached prefix: 5 new queries see 31 old keys plus themselves.
    bias_case(BiasCase { b: 1, lq: 5, lk: 36, h: 2, hk: 1, d: 100, causal: true, keys: true, ..base() });
    bias_case(BiasCase { b: 2, lq: 1, lk: 1, h: 2, hk: 2, d: 256, batched: true, keys: true, unscaled: false, ..base() });
}

#[test]
fn head_bias_two_segments() {
    bias_case(BiasCase { b: 1, lq: 9, lk: 31, lk2: 9, h: 4, hk: 4, d: 16, ..base() });
    bias_case(BiasCase { b: 2, lq: 37, lk: 67, lk2: 37, h: 2, hk: 1, d: 64, batched: true, keys: true, unscaled: false, ..base() });
    // Past one query block (the GPU tiling's attn_flash).
    bias_case(BiasCase { b: 1, lq: 70, lk: 50, lk2: 30, h: 2, hk: 1, d: 32, batched: true, keys: true, unscaled: false, ..base() });
}

/// The builder names the node and the expected shape when a bias or key mask does not fit.
#[test]
fn head_bias_shape_errors() {
    let ws = WeightStore::new();
    let mut b = GraphBuilder::new(&ws);
    let q = b.input("q", &[2, 7, 4 * 8], DType::F32);
    let k = b.input("k", &[2, 5, 4 * 8], DType::F32);
    let v = b.input("v", &[2, 5, 4 * 8], DType::F32);
    let cfg = AttnCfg { n_heads: 4, n_kv_heads: 4, head_dim: 8, scale: 1.0, causal: false, mask: MaskKind::HeadBias, two_segments: false };
    let bad_heads = b.input("b1", &[1, 3, 7, 5], DType::F32);
    let e = b.attention_biased(q, k, v, None, bad_heads, None, cfg).unwrap_err().to_string();
    assert!(e.contains("head bias [1, 3, 7, 5]") && e.contains("[B|1, 4, 7, 5]"), "{e}");
    let bad_batch = b.input("b2", &[3, 4, 7, 5], DType::F32);
    assert!(b.attention_biased(q, k, v, None, bad_batch, None, cfg).is_err());
    let ok = b.input("b3", &[2, 4, 7, 5], DType::F32);
    let bad_keys = b.input("km", &[2, 7], DType::F32);
    let e = b.attention_biased(q, k, v, None, ok, Some(bad_keys), cfg).unwrap_err().to_string();
    assert!(e.contains("key mask [2, 7]") && e.contains("[2, 5]"), "{e}");
    // HeadBiasKeys through the one-mask constructor is refused with a pointer to the right one.
    let e = b.attention(q, k, v, None, Some(ok), AttnCfg { mask: MaskKind::HeadBiasKeys, ..cfg }).unwrap_err().to_string();
    assert!(e.contains("attention_biased"), "{e}");
    assert!(b.attention(q, k, v, None, Some(ok), cfg).is_ok());
}
