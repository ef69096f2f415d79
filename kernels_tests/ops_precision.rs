//! Precision at T5-XXL widths (issue #15: "as accurate as PyTorch at full width").
//! The conformance tolerances (1e-4) hide how an f32 kernel sums: a linear that
//! adds K = 10240 products into one running f32 sum is ~4× less accurate than a
//! blocked one, and over a 24-layer encoder that decides whether wgpu meets 1e-3
//! against PyTorch. These cases run single ops at the encoder's widths on every
//! variant against the f64-accumulating CPU reference and bound both the max-norm
//! relative error and the NMSE, tightly enough that one long f32 chain fails.
//! `t5_xxl_ops_precision` (ignored: minutes on lavapipe) runs the real shapes;
//! the others are small in M and N but full length in the summed dimension.

use crate::harness::*;
use sgwam::graph::*;
use sgwam::tensor::{DType, ErrorStats, Tensor};
use sgwam::weights::WeightStore;

/// Runs `case` on every variant, prints the errors and asserts both bounds.
fn bound(case: &Case, max_rel: f64, nmse: f64) -> Vec<(String, ErrorStats)> {
    let errs = case.errors();
    println!(
        "{}: {}",
        case.name,
        errs.iter().map(|(v, e)| format!("[{v}] max_rel {:.2e} nmse {:.2e}", e.max_rel, e.nmse)).collect::<Vec<_>>().join(", ")
    );
    for (v, e) in &errs {
        assert!(
            !e.non_finite && e.max_rel <= max_rel && e.nmse <= nmse,
            "{} [{v}]: max_rel {:.3e} (bound {max_rel:.1e}), nmse {:.3e} (bound {nmse:.1e})",
            case.name,
            e.max_rel,
            e.nmse
        );
    }
    errs
}

fn linear_case(m: usize, k: usize, n: usize, dt: DType) -> Case {
    let name = format!("linear precision m{m} k{k} n{n} {}", dt.name());
    let mut ws = WeightStore::new();
    let mut rng = sgwam::tensor::Rng::new(hash(&name));
    rand_weight(&mut ws, &mut rng, "l.weight", &[n, k], dt, 1.0 / (k as f32).sqrt());
    Case::build(&name, 0.0, ws, |b, ins, rng| {
        let x = rand_input(b, ins, rng, "x", &[m, k], 1.0);
        let y = b.linear(x, "l", n, false).unwrap();
        b.output("y", y);
    })
}

/// Long-K linears (T5-XXL's wo has K = 10240, the attention projections K = 4096): every
/// variant and every row block the lowering picks for these m (1, 4, 16, 24 and 33 rows:
/// the small, middle and large subgroup blocks, the texture blocks), f32 and bf16 weights.
#[test]
fn linear_long_k_precision() {
    for k in [4096, 10240] {
        for m in [1, 4, 16, 24, 33] {
            for dt in [DType::F32, DType::BF16] {
                bound(&linear_case(m, k, 72, dt), LINEAR_MAX_REL, LINEAR_NMSE);
            }
        }
    }
}

/// Bounds of the long-K linear against the f64 reference. Every variant used to add all K
/// products into one running f32 sum: at K = 4096 max_rel 1.1e-6 to 1.7e-6 and nmse 3.4e-13 to
/// 8.2e-13 (m ≥ 4; lavapipe, every variant bitwise alike). Summed in blocks of 32 they measure
/// ≤ 4.0e-7 / 3.3e-14 at K = 4096 and ≤ 8.7e-7 / 1.2e-13 at K = 10240.
const LINEAR_MAX_REL: f64 = 1.2e-6;
const LINEAR_NMSE: f64 = 2.5e-13;

fn rms_case(rows: usize, d: usize) -> Case {
    let name = format!("rms_norm precision {rows}x{d}");
    let mut ws = WeightStore::new();
    let mut rng = sgwam::tensor::Rng::new(hash(&name));
    let w: Vec<f32> = (0..d).map(|_| 0.5 + rng.uniform()).collect();
    ws.insert_f32("n.weight", &[d], w);
    Case::build(&name, 0.0, ws, |b, ins, rng| {
        // T5's residual stream: a per-row scale that varies (the rows' rms differ).
        let data: Vec<f32> = (0..rows)
            .flat_map(|_| {
                let s = 0.5 + 4.0 * rng.uniform();
                (0..d).map(|_| s * rng.normal()).collect::<Vec<_>>()
            })
            .collect();
        ins.insert("x".into(), Tensor::new(&[rows, d], data).unwrap());
        let x = b.input("x", &[rows, d], DType::F32);
        let w = b.weight("n.weight", &[d]).unwrap();
        let y = b.rms_norm(x, Some(w), d, 1e-6, false).unwrap();
        b.output("y", y);
    })
}

/// RMSNorm over T5-XXL's 4096 (and d_ff's 10240) values a row.
#[test]
fn rms_norm_wide_precision() {
    for d in [4096, 10240] {
        bound(&rms_case(33, d), NORM_MAX_REL, NORM_NMSE);
    }
}

/// rms_row (the CPU-adapter tier) summed the 4096 squares of a row in one running f32 sum:
/// max_rel 1.2e-6 / nmse 4.0e-13; in blocks of 64 it measures 1.6e-7 / 9e-15, the workgroup
/// tree 0.8e-7 to 1.2e-7.
const NORM_MAX_REL: f64 = 3e-7;
const NORM_NMSE: f64 = 2e-14;

fn t5_attention_case(lq: usize, h: usize) -> Case {
    let d = 64;
    let name = format!("t5 attention precision lq{lq} h{h} d{d}");
    Case::build(&name, 0.0, WeightStore::new(), |b, ins, rng| {
        // As T5's q = h·Wq with Wq ~ N(0, (d_model·d_kv)^-½): logits O(1) without 1/√d.
        let q = rand_input(b, ins, rng, "q", &[1, lq, h * d], 1.0 / (d as f32).sqrt());
        let k = rand_input(b, ins, rng, "k", &[1, lq, h * d], 1.0);
        let v = rand_input(b, ins, rng, "v", &[1, lq, h * d], 1.0);
        let bias = rand_input(b, ins, rng, "bias", &[1, h, lq, lq], 1.0);
        let cfg =
            AttnCfg { n_heads: h, n_kv_heads: h, head_dim: d, scale: 1.0, causal: false, mask: MaskKind::HeadBias, two_segments: false };
        let y = b.attention_biased(q, k, v, None, bias, None, cfg).unwrap();
        b.output("y", y);
    })
}

/// T5's self-attention at L = 128, head_dim 64, relative position bias, no scaling.
#[test]
fn t5_attention_precision() {
    bound(&t5_attention_case(128, 4), ATTN_MAX_REL, ATTN_NMSE);
}

/// Measured 4.6e-7 to 5.0e-7 / 1.0e-13 to 1.4e-13 on every variant: the f32 logits' own
/// rounding (|s| of a few, exp turns their absolute error into relative error of p), which
/// PyTorch's f32 attention shares.
const ATTN_MAX_REL: f64 = 1e-6;
const ATTN_NMSE: f64 = 3e-13;

fn glu_case(rows: usize, d: usize) -> Case {
    let name = format!("gated gelu precision {rows}x{d}");
    Case::build(&name, 0.0, WeightStore::new(), |b, ins, rng| {
        let a = rand_input(b, ins, rng, "a", &[rows, d], 1.5);
        let g = rand_input(b, ins, rng, "g", &[rows, d], 1.0);
        let y = b.glu(a, g, Unary::GeluTanh).unwrap();
        b.output("y", y);
    })
}

/// T5's gated-GELU (gelu_new(h·wi_0) ⊙ h·wi_1) over d_ff = 10240.
#[test]
fn gated_gelu_precision() {
    bound(&glu_case(16, 10240), GLU_MAX_REL, GLU_NMSE);
}

/// Measured 1.4e-7 / 3e-15 on every variant.
const GLU_MAX_REL: f64 = 3e-7;
const GLU_NMSE: f64 = 1e-14;

/// The encoder's ops at their real T5-XXL shapes (128 tokens, d_model 4096, d_ff 10240,
/// 64 heads × 64): the attribution of wgpu's error on the full-width golden.
#[test]
#[ignore = "T5-XXL shapes: minutes on lavapipe; run with --ignored --nocapture"]
fn t5_xxl_ops_precision() {
    for (k, n) in [(4096, 4096), (4096, 10240), (10240, 4096)] {
        bound(&linear_case(128, k, n, DType::BF16), LINEAR_MAX_REL, LINEAR_NMSE);
    }
    bound(&rms_case(128, 4096), NORM_MAX_REL, NORM_NMSE);
    bound(&t5_attention_case(128, 64), ATTN_MAX_REL, ATTN_NMSE);
    bound(&glu_case(128, 10240), GLU_MAX_REL, GLU_NMSE);
}
