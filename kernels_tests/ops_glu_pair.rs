//! A GLU's gate linear computed inside the linear that makes its `b` (`glu_pair.rs`; the GPU
//! tiling alone): Qwen3.5's SwiGLU MLP `silu(gate_proj(x)) ⊙ up_proj(x)` and T5's gated GELU.
//! `linear_tiled_pair` multiplies each x tile by both weights and stores `act(a) ⊙ b`; the gate
//! linear runs nothing and has no buffer.

use crate::harness::*;
use sgwam::graph::*;
use sgwam::tensor::{DType, Rng};
use sgwam::weights::WeightStore;

/// x (a SiLU of an input, so computed) → act(x W_aᵀ (+ b_a)) ⊙ (x W_bᵀ (+ b_b)) → a down linear
/// with x as its residual, as the MLP runs it, against the CPU reference on every variant
/// (TOL_F32 for f32 weights, TOL_16 for 16-bit ones). Columns past one 64-column tile, rows past
/// one 64-row tile, k off the 16-deep slices, both activations and biases.
#[test]
fn a_glu_gate_linear_runs_inside_its_up_linear() {
    // (batch, rows a batch, k, n, weight dtype, bias, the GLU's activation)
    let cases = [
        (1, 37, 64, 96, DType::F32, false, Unary::Silu),
        (2, 9, 20, 70, DType::BF16, true, Unary::GeluTanh),
        (1, 70, 48, 130, DType::F32, true, Unary::Silu),
        (3, 5, 16, 8, DType::F16, false, Unary::GeluErf),
    ];
    for (bn, rows, k, n, dt, bias, act) in cases {
        let name = format!("glu pair b{bn} rows{rows} k{k} n{n} {} bias{bias} {act:?}", dt.name());
        let mut ws = WeightStore::new();
        let mut rng = Rng::new(hash(&name) ^ 53);
        for part in ["gate", "up"] {
            rand_weight(&mut ws, &mut rng, &format!("{part}.weight"), &[n, k], dt, 1.0 / (k as f32).sqrt());
            rand_weight(&mut ws, &mut rng, &format!("{part}.bias"), &[n], DType::F32, 0.5);
        }
        rand_weight(&mut ws, &mut rng, "down.weight", &[k, n], dt, 1.0 / (n as f32).sqrt());
        let tol = if dt == DType::F32 { TOL_F32 } else { TOL_16 };
        let case = Case::build(&name, tol, ws, |b, ins, rng| {
            let x0 = rand_input(b, ins, rng, "x", &[bn, rows, k], 1.0);
            let x = b.unary(x0, Unary::Silu);
            let a = b.linear(x, "gate", n, bias).unwrap();
            let u = b.linear(x, "up", n, bias).unwrap();
            let y = b.glu(a, u, act).unwrap();
            let out = b.linear_res(y, "down", k, false, Some(x)).unwrap();
            b.output("y", out);
        });
        case.check();
        // The GPU tiling: the SiLU, the pair and the down linear; the gate linear is a dispatch
        // of its own with the fusions off and on the other tilings.
        for v in variants() {
            let (fused, apart) = fused_and_apart(&case, v);
            if v.fuses_linears() {
                assert!(fused == 3 && apart == 4, "{name} [{}]: the gate runs inside the up linear: {fused} ({apart} apart)", v.describe());
            } else {
                assert!(fused >= 4 && fused == apart, "{name} [{}]: {fused} dispatches ({apart} apart)", v.describe());
            }
        }
    }
}

/// Where the two linears cannot run as one, each runs alone and the values hold: weights stored
/// in different dtypes (their chunks and unpacking differ), a gate that another op also reads,
/// a gate over another x.
#[test]
fn a_glu_pair_that_cannot_fold_stays_two_linears() {
    let (rows, k, n) = (12, 32, 80);
    for kind in ["dtypes", "gate read twice", "another x"] {
        let name = format!("glu pair apart: {kind}");
        let mut ws = WeightStore::new();
        let mut rng = Rng::new(hash(&name));
        let gate_dt = if kind == "dtypes" { DType::BF16 } else { DType::F32 };
        rand_weight(&mut ws, &mut rng, "gate.weight", &[n, k], gate_dt, 0.2);
        rand_weight(&mut ws, &mut rng, "up.weight", &[n, k], DType::F32, 0.2);
        let case = Case::build(&name, TOL_16, ws, |b, ins, rng| {
            let x = rand_input(b, ins, rng, "x", &[1, rows, k], 1.0);
            let x2 = rand_input(b, ins, rng, "x2", &[1, rows, k], 1.0);
            let a = b.linear(x, "gate", n, false).unwrap();
            let u = b.linear(if kind == "another x" { x2 } else { x }, "up", n, false).unwrap();
            let y = b.glu(a, u, Unary::Silu).unwrap();
            let y = if kind == "gate read twice" { b.add(y, a).unwrap() } else { y };
            b.output("y", y);
        });
        case.check();
        for v in variants().into_iter().filter(|v| v.fuses_linears()) {
            let (fused, apart) = fused_and_apart(&case, v);
            assert_eq!(fused, apart, "{name} [{}]: nothing folds", v.describe());
        }
    }
}

/// Weights over the device's binding limit go as column chunks, one dispatch each; the pair's
/// dispatch for a chunk reads the same columns of both weights and of both biases. The GPU
/// tiling against the CPU reference, TOL_F32.
#[test]
fn a_chunked_glu_pair_reads_each_chunks_columns_of_both_weights() {
    // 137 MiB of f32 weight each, N = 4200 rows × K = 8192: just over lavapipe's 128 MiB binding,
    // so two chunks there.
    let (n, k, rows) = (4200usize, 8192usize, 3usize);
    let name = "glu pair, chunked";
    let mut ws = WeightStore::new();
    let mut rng = Rng::new(hash(name));
    for part in ["gate", "up"] {
        rand_weight(&mut ws, &mut rng, &format!("{part}.weight"), &[n, k], DType::F32, 0.01);
        rand_weight(&mut ws, &mut rng, &format!("{part}.bias"), &[n], DType::F32, 0.5);
    }
    let be = gpu_tiling();
    assert!(ws.get("up.weight").unwrap().nbytes() as u64 > be.gpu.max_binding(), "{name}: needs a weight over the binding limit");
    let case = Case::build(name, TOL_F32, ws, |b, ins, rng| {
        let x = rand_input(b, ins, rng, "x", &[1, rows, k], 1.0);
        let a = b.linear(x, "gate", n, true).unwrap();
        let u = b.linear(x, "up", n, true).unwrap();
        let y = b.glu(a, u, Unary::Silu).unwrap();
        b.output("y", y);
    });
    let want = sgwam::backend::Backend::compile(&sgwam::backend::cpu::CpuBackend, &case.graph, &case.weights)
        .and_then(|mut e| e.run(&case.inputs))
        .unwrap();
    let mut exec = be.compile_exec(&case.graph, &case.weights).unwrap();
    let chunks = exec.stats.dispatches;
    assert!(chunks >= 2, "{name}: one dispatch per chunk of both weights, got {chunks}");
    exec.poison();
    let got = sgwam::backend::Executable::run(&mut exec, &case.inputs).unwrap();
    assert_outputs(&case, &format!("{name} [{}], {chunks} chunks", be.variants.describe()), &got, &want);
}
