//! The Euler step folded into the linear that makes its velocity (`epilogue.rs`, `EulerFold`; the
//! GPU tiling alone): the action expert's output head, every denoising step without CFG.
//! `linear_tiled` stores `x + (σ[step + 1] − σ[step])·v` for v's values alone (the head's action
//! rows, past the state row), at v's own indices; the step runs nothing.

use crate::harness::*;
use sgwam::tensor::{DType, Rng};
use sgwam::weights::WeightStore;

/// `steps` Euler steps, each `x ← x + dt·v` with v the rows `lead..` of a linear over an input
/// (lead 0: the linear's whole output), for one or more batches (without CFG), against the CPU reference on every variant (TOL_F32 for
/// f32 weights, TOL_16 for bf16). Each step's x is the last step's output, so the folded steps
/// read what an earlier dispatch stored. Rows past one 64-row tile, columns past one 64-column
/// tile, several lead rows and steps of the σ table.
#[test]
fn an_euler_step_folds_into_the_linear_that_makes_its_velocity() {
    // (batch, lead rows, action rows, k, action dims, weight dtype, first step, steps)
    let cases = [
        (1, 1, 36, 64, 32, DType::BF16, 3, 2),
        (1, 0, 9, 20, 70, DType::F32, 0, 1),
        (2, 2, 70, 16, 8, DType::F32, 1, 3),
        (3, 1, 5, 12, 20, DType::F32, 0, 1),
    ];
    for (bn, lead, h, k, a, dt, first, steps) in cases {
        let name = format!("euler into linear b{bn} lead{lead} h{h} k{k} a{a} {} steps{first}+{steps}", dt.name());
        let mut ws = WeightStore::new();
        let mut rng = Rng::new(hash(&name) ^ 61);
        rand_weight(&mut ws, &mut rng, "head.weight", &[a, k], dt, 1.0 / (k as f32).sqrt());
        rand_weight(&mut ws, &mut rng, "head.bias", &[a], DType::F32, 0.5);
        let tol = if dt == DType::F32 { TOL_F32 } else { TOL_16 };
        let case = Case::build(&name, tol, ws, |b, ins, rng| {
            let sigma = rand_input(b, ins, rng, "sigma", &[first + steps + 1], 1.0);
            let mut x = rand_input(b, ins, rng, "x", &[bn, h, a], 1.0);
            for s in 0..steps {
                let hid = rand_input(b, ins, rng, &format!("hidden{s}"), &[bn, lead + h, k], 1.0);
                let y = b.linear(hid, "head", a, true).unwrap();
                let v = if lead > 0 { b.slice(y, 1, lead, h).unwrap() } else { y };
                x = b.euler_step(x, v, sigma, None, first + s).unwrap();
            }
            b.output("x", x);
        });
        case.check();
        // The GPU tiling: one linear a step; apart, each step's Euler step is a dispatch too.
        for v in variants() {
            let (fused, apart) = fused_and_apart(&case, v);
            if v.fuses_linears() {
                assert!(fused == steps && apart == 2 * steps, "{name} [{}]: {fused} dispatches ({apart} apart)", v.describe());
            } else {
                assert_eq!(fused, apart, "{name} [{}]", v.describe());
            }
        }
    }
}

/// With CFG the step combines rows of two branches, which different workgroups of the linear
/// hold; a velocity also read by another op must be stored whole. Both stay apart, right on
/// every variant.
#[test]
fn an_euler_step_with_cfg_or_a_shared_velocity_stays_apart() {
    let (lead, h, k, a) = (1, 12, 32, 24);
    for kind in ["cfg", "velocity also read"] {
        let name = format!("euler apart: {kind}");
        let mut ws = WeightStore::new();
        let mut rng = Rng::new(hash(&name));
        rand_weight(&mut ws, &mut rng, "head.weight", &[a, k], DType::F32, 1.0 / (k as f32).sqrt());
        let case = Case::build(&name, TOL_F32, ws, |b, ins, rng| {
            let sigma = rand_input(b, ins, rng, "sigma", &[3], 1.0);
            let x = rand_input(b, ins, rng, "x", &[1, h, a], 1.0);
            let branches = if kind == "cfg" { 2 } else { 1 };
            let hid = rand_input(b, ins, rng, "hidden", &[branches, lead + h, k], 1.0);
            let y = b.linear(hid, "head", a, false).unwrap();
            let v = b.slice(y, 1, lead, h).unwrap();
            let w = (kind == "cfg").then(|| rand_input(b, ins, rng, "w", &[1], 1.0));
            let x = b.euler_step(x, v, sigma, w, 1).unwrap();
            let out = if kind == "cfg" { x } else { b.add(x, v).unwrap() };
            b.output("x", out);
        });
        case.check();
        for v in variants().into_iter().filter(|v| v.fuses_linears()) {
            let (fused, apart) = fused_and_apart(&case, v);
            assert_eq!(fused, apart, "{name} [{}]: nothing folds", v.describe());
        }
    }
}
