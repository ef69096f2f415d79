//! The concat folded into the linear that makes its last part (`epilogue.rs`, `ConcatFold`; the
//! GPU tiling alone): the action stream's `[state ; action_in(actions)]`, rebuilt every
//! denoising step. `linear_tiled` writes its rows into the concat's buffer after each batch's
//! lead rows and copies the other part's rows before them; the concat runs nothing.

use crate::harness::*;
use sgwam::graph::*;
use sgwam::tensor::{DType, Rng};
use sgwam::weights::WeightStore;

/// `[other ; linear(x)]` along each batch's rows, then a consumer, against the CPU reference on
/// every variant (TOL_F32 for f32 weights, TOL_16 for bf16). The other part is computed (a SiLU
/// of an input), so it must live until the linear copies it. Columns past one 64-column tile,
/// rows past one 64-row tile, several lead rows and batches.
#[test]
fn a_concat_folds_into_the_linear_that_makes_its_last_part() {
    // (batch, lead rows, linear rows a batch, k, n, dtype, bias)
    let cases = [
        (1, 1, 36, 32, 64, DType::F32, true),
        (2, 1, 9, 20, 70, DType::BF16, true),
        (1, 3, 70, 16, 24, DType::F32, false),
        (3, 2, 5, 12, 130, DType::F32, true),
    ];
    for (bn, lead, rows, k, n, dt, bias) in cases {
        let name = format!("concat [other ; linear] b{bn} lead{lead} rows{rows} k{k} n{n} {} bias{bias}", dt.name());
        let mut ws = WeightStore::new();
        let mut rng = Rng::new(hash(&name) ^ 47);
        rand_weight(&mut ws, &mut rng, "l.weight", &[n, k], dt, 1.0 / (k as f32).sqrt());
        rand_weight(&mut ws, &mut rng, "l.bias", &[n], DType::F32, 0.5);
        let tol = if dt == DType::F32 { TOL_F32 } else { TOL_16 };
        let case = Case::build(&name, tol, ws, |b, ins, rng| {
            let o = rand_input(b, ins, rng, "o", &[bn, lead, n], 1.0);
            let other = b.unary(o, Unary::Silu);
            let x = rand_input(b, ins, rng, "x", &[bn, rows, k], 1.0);
            let y = b.linear(x, "l", n, bias).unwrap();
            let c = b.concat(&[other, y], 1).unwrap();
            let out = b.affine(c, 2.0, 0.5);
            b.output("y", out);
        });
        case.check();
        // The GPU tiling: the SiLU, the linear with the concat and the affine; with the fusions off
        // the concat is work of its own (one dispatch for parts of whole vec4 rows, else one a
        // part), as it is on the other tilings (or device copies).
        for v in variants() {
            let (fused, apart) = fused_and_apart(&case, v);
            if v.fuses_linears() {
                assert!(
                    fused == 3 && apart > fused,
                    "{name} [{}]: the concat runs inside the linear: {fused} ({apart} apart)",
                    v.describe()
                );
            } else {
                assert!(fused >= 4 && fused == apart, "{name} [{}]: {fused} dispatches ({apart} apart)", v.describe());
            }
        }
    }
}

/// A weight over the device's binding limit goes as column chunks, one dispatch each
/// (`engine::weight_over_the_binding_limit_is_split`); with a concat folded in, each chunk's
/// dispatch writes its columns of y and copies its columns of the other part. The GPU tiling
/// against the CPU reference, TOL_F32.
#[test]
fn a_concat_folded_into_a_chunked_linear_copies_every_chunks_columns() {
    // 137 MiB of f32 weight, N = 4200 rows × K = 8192: just over lavapipe's 128 MiB binding, so two
    // chunks there.
    let (n, k, rows) = (4200usize, 8192usize, 3usize);
    let name = "concat [other ; chunked linear]";
    let mut ws = WeightStore::new();
    let mut rng = Rng::new(hash(name));
    rand_weight(&mut ws, &mut rng, "big.weight", &[n, k], DType::F32, 0.01);
    let be = gpu_tiling();
    assert!(ws.get("big.weight").unwrap().nbytes() as u64 > be.gpu.max_binding(), "{name}: needs a weight over the binding limit");
    let case = Case::build(name, TOL_F32, ws, |b, ins, rng| {
        let other = rand_input(b, ins, rng, "other", &[1, 1, n], 1.0);
        let x = rand_input(b, ins, rng, "x", &[1, rows, k], 1.0);
        let y = b.linear(x, "big", n, false).unwrap();
        let c = b.concat(&[other, y], 1).unwrap();
        let out = b.affine(c, 2.0, 0.5);
        b.output("y", out);
    });
    let want = sgwam::backend::Backend::compile(&sgwam::backend::cpu::CpuBackend, &case.graph, &case.weights)
        .and_then(|mut e| e.run(&case.inputs))
        .unwrap();
    let mut exec = be.compile_exec(&case.graph, &case.weights).unwrap();
    let chunks = exec.stats.dispatches - 1;
    assert!(chunks >= 2, "{name}: one dispatch per chunk and the affine, got {}", exec.stats.dispatches);
    exec.poison();
    let got = sgwam::backend::Executable::run(&mut exec, &case.inputs).unwrap();
    assert_outputs(&case, &format!("{name} [{}], {chunks} chunks", be.variants.describe()), &got, &want);
}
