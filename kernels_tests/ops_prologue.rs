//! Row norms folded into the linears that read them (`prologue.rs`): the GPU tiling's
//! `linear_tiled` (and `linear_tiled_pair`) normalises x's rows as it loads them, scaled and
//! shifted as the AdaLN modulate, the RMSNorm or the LayerNorm does; the norm runs nothing.

use crate::harness::*;
use sgwam::graph::*;
use sgwam::tensor::{DType, Rng, Tensor};
use sgwam::weights::WeightStore;

/// How a case's scale and shift are laid out.
#[derive(Clone, Copy, Debug)]
enum Ada {
    /// Rows of one [B, 1, 6·D] AdaLN table (as `ada_values` cuts them), read in place at offsets
    /// j·D and a batch stride of 6·D.
    TableRows,
    /// Inputs of their own, [1, 1, D]: one row for every batch and token.
    Shared,
    /// Per token, [B, R, D], cut from one [B, R, 2·D] input: a row stride of 2·D.
    PerToken,
    /// Per token and shared by the batches, [1, R, D].
    PerTokenShared,
}

/// modulate → linear (bias, a fused activation or gated residual after it) against the CPU
/// reference on every variant, tolerance TOL_F32. x's rows get random offsets of up to ±3, so a
/// LayerNorm that does not subtract its mean is far off. Rows past one 64-row tile, k off
/// multiples of the 16-deep k slices and of 4, columns off the 64-column tile.
#[test]
fn modulate_folds_into_the_linear_that_reads_it() {
    // (batch, len, d, n, norm, scale and shift, bias, after)
    let cases = [
        (2, 9, 64, 96, NormKind::Rms, Ada::TableRows, true, "gelu"),
        (1, 70, 100, 70, NormKind::Layer, Ada::Shared, false, "none"),
        (2, 37, 48, 130, NormKind::Layer, Ada::PerToken, true, "gated residual"),
        (3, 5, 30, 8, NormKind::Rms, Ada::PerTokenShared, true, "none"),
        (1, 1, 1024, 40, NormKind::Layer, Ada::TableRows, true, "none"),
    ];
    for (bn, l, d, n, norm, ada, bias, after) in cases {
        let name = format!("modulate {norm:?} -> linear b{bn} l{l} d{d} n{n} {ada:?} bias{bias} then {after}");
        let mut ws = WeightStore::new();
        let mut rng = Rng::new(hash(&name) ^ 43);
        rand_weight(&mut ws, &mut rng, "l.weight", &[n, d], DType::F32, 1.0 / (d as f32).sqrt());
        rand_weight(&mut ws, &mut rng, "l.bias", &[n], DType::F32, 0.5);
        let case = Case::build(&name, TOL_F32, ws, |b, ins, rng| {
            let mut vals = rng.normal_vec(bn * l * d, 1.0);
            for row in vals.chunks_mut(d) {
                let off = 3.0 * rng.normal_vec(1, 1.0)[0].clamp(-1.0, 1.0);
                row.iter_mut().for_each(|v| *v += off);
            }
            ins.insert("x".into(), Tensor::new(&[bn, l, d], vals).unwrap());
            let x = b.input("x", &[bn, l, d], DType::F32);
            let (scale, shift) = match ada {
                Ada::TableRows => {
                    let t = rand_input(b, ins, rng, "ada", &[bn, 1, 6 * d], 0.5);
                    (b.slice(t, 2, d, d).unwrap(), b.slice(t, 2, 0, d).unwrap())
                }
                Ada::Shared => (rand_input(b, ins, rng, "scale", &[1, 1, d], 0.5), rand_input(b, ins, rng, "shift", &[1, 1, d], 0.5)),
                Ada::PerToken => {
                    let t = rand_input(b, ins, rng, "ada", &[bn, l, 2 * d], 0.5);
                    (b.slice(t, 2, d, d).unwrap(), b.slice(t, 2, 0, d).unwrap())
                }
                Ada::PerTokenShared => {
                    (rand_input(b, ins, rng, "scale", &[1, l, d], 0.5), rand_input(b, ins, rng, "shift", &[1, l, d], 0.5))
                }
            };
            let m = b.modulate(x, scale, shift, norm, 1e-6).unwrap();
            let y = b.linear(m, "l", n, bias).unwrap();
            let y = match after {
                "gelu" => b.unary(y, Unary::GeluTanh),
                "gated residual" => {
                    let r = rand_input(b, ins, rng, "r", &[bn, l, n], 1.0);
                    let g = rand_input(b, ins, rng, "g", &[bn, 1, n], 1.0);
                    b.gated_residual(r, g, y).unwrap()
                }
                _ => y,
            };
            b.output("y", y);
        });
        case.check();
        // One dispatch fewer where the variant folds it (the GPU tiling), the same elsewhere.
        for v in variants() {
            let (fused, apart) = fused_and_apart(&case, v);
            assert_eq!(apart - fused, usize::from(v.fuses_linears()), "{name} [{}]: the modulate runs inside the linear", v.describe());
        }
    }
}

/// A modulate read by two linears folds into both; one also read by another op stays a dispatch
/// of its own. The values are right on every variant either way.
#[test]
fn a_modulate_read_by_two_linears_folds_into_both() {
    let (bn, l, d) = (2, 7, 32);
    for also_added in [false, true] {
        let name = format!("modulate read by two linears, also added {also_added}");
        let mut ws = WeightStore::new();
        let mut rng = Rng::new(hash(&name));
        for p in ["a", "b"] {
            rand_weight(&mut ws, &mut rng, &format!("{p}.weight"), &[d, d], DType::F32, 1.0 / (d as f32).sqrt());
        }
        let case = Case::build(&name, TOL_F32, ws, |b, ins, rng| {
            let x = rand_input(b, ins, rng, "x", &[bn, l, d], 1.0);
            let sc = rand_input(b, ins, rng, "scale", &[bn, 1, d], 0.5);
            let sh = rand_input(b, ins, rng, "shift", &[bn, 1, d], 0.5);
            let m = b.modulate(x, sc, sh, NormKind::Layer, 1e-6).unwrap();
            let ya = b.linear(m, "a", d, false).unwrap();
            let yb = b.linear(m, "b", d, false).unwrap();
            let y = b.add(ya, yb).unwrap();
            let y = if also_added { b.add(y, m).unwrap() } else { y };
            b.output("y", y);
        });
        case.check();
        for v in variants() {
            let fewer = usize::from(v.fuses_linears() && !also_added);
            let (fused, apart) = fused_and_apart(&case, v);
            assert_eq!(fused, apart - fewer, "{name} [{}]: {fused} dispatches ({apart} apart)", v.describe());
        }
    }
}

/// An RMSNorm (times 1 + w as Qwen3.5's, times w as T5's, or no weight) or a LayerNorm (with w
/// and b as the vision tower's, or none) over whole rows, read by one linear, by two, or by a
/// GLU's gate and up linears (`glu_pair.rs`: then the norm, the gate and the GLU all run inside
/// one dispatch), against the CPU reference on every variant (TOL_F32). x's rows get random
/// offsets of up to ±3, so a LayerNorm that does not subtract its mean is far off. Rows past one
/// 64-row tile, k off the 16-deep k slices.
#[test]
fn a_norm_folds_into_the_linears_that_read_it() {
    #[derive(Clone, Copy, Debug, PartialEq)]
    enum Norm {
        RmsOnePlus,
        RmsPlain,
        Rms,
        LayerAffine,
        Layer,
    }
    #[derive(Clone, Copy, Debug, PartialEq)]
    enum Readers {
        One,
        Two,
        GluPair,
    }
    // (rows, k, n, norm, readers)
    let cases = [
        (37, 64, 96, Norm::RmsOnePlus, Readers::GluPair),
        (70, 40, 24, Norm::RmsPlain, Readers::Two),
        (9, 20, 70, Norm::Rms, Readers::One),
        (65, 48, 32, Norm::LayerAffine, Readers::One),
        (5, 16, 130, Norm::Layer, Readers::Two),
        (12, 36, 40, Norm::LayerAffine, Readers::GluPair),
    ];
    for (rows, k, n, norm, readers) in cases {
        let name = format!("norm into linears rows{rows} k{k} n{n} {norm:?} {readers:?}");
        let mut ws = WeightStore::new();
        let mut rng = Rng::new(hash(&name) ^ 59);
        for p in ["a", "b"] {
            rand_weight(&mut ws, &mut rng, &format!("{p}.weight"), &[n, k], DType::F32, 1.0 / (k as f32).sqrt());
            rand_weight(&mut ws, &mut rng, &format!("{p}.bias"), &[n], DType::F32, 0.5);
        }
        rand_weight(&mut ws, &mut rng, "norm.weight", &[k], DType::F32, 0.5);
        rand_weight(&mut ws, &mut rng, "norm.bias", &[k], DType::F32, 0.5);
        let case = Case::build(&name, TOL_F32, ws, |b, ins, rng| {
            let x = rand_input(b, ins, rng, "x", &[rows, k], 1.0);
            let off = rand_input(b, ins, rng, "offset", &[rows, 1], 3.0);
            let x = b.add(x, off).unwrap();
            let w = b.weight("norm.weight", &[k]).unwrap();
            let y = match norm {
                Norm::RmsOnePlus => b.rms_norm(x, Some(w), k, 1e-6, true).unwrap(),
                Norm::RmsPlain => b.rms_norm(x, Some(w), k, 1e-6, false).unwrap(),
                Norm::Rms => b.rms_norm(x, None, k, 1e-5, false).unwrap(),
                Norm::LayerAffine => {
                    let bias = b.weight("norm.bias", &[k]).unwrap();
                    b.layer_norm(x, Some((w, bias)), 1e-5).unwrap()
                }
                Norm::Layer => b.layer_norm(x, None, 1e-6).unwrap(),
            };
            let ya = b.linear(y, "a", n, true).unwrap();
            let out = match readers {
                Readers::One => ya,
                Readers::Two => {
                    let yb = b.linear(y, "b", n, false).unwrap();
                    b.add(ya, yb).unwrap()
                }
                Readers::GluPair => {
                    let yb = b.linear(y, "b", n, true).unwrap();
                    b.glu(ya, yb, Unary::Silu).unwrap()
                }
            };
            b.output("y", out);
        });
        case.check();
        // The GPU tiling: the norm runs inside each linear (and the gate inside the up linear).
        for v in variants() {
            let (fused, apart) = fused_and_apart(&case, v);
            let want = match readers {
                Readers::One => 2,
                Readers::Two => 4,
                Readers::GluPair => 2,
            };
            if v.fuses_linears() {
                assert!(fused == want && apart > fused, "{name} [{}]: {fused} dispatches, {want} wanted ({apart} apart)", v.describe());
            } else {
                assert_eq!(fused, apart, "{name} [{}]", v.describe());
            }
        }
    }
}

/// A norm whose x is read in place from a wider value (a slice of its columns, at an offset,
/// through a reshape too) stays apart where the slice is elided: the tiled linear reads x from the
/// start of its buffer. The values are right on every variant (TOL_F32).
#[test]
fn a_norm_of_a_slice_read_in_place_stays_right() {
    let (rows, k, n) = (9, 32, 40);
    for reshaped in [false, true] {
        let name = format!("norm of a column slice, reshaped {reshaped}");
        let mut ws = WeightStore::new();
        let mut rng = Rng::new(hash(&name));
        rand_weight(&mut ws, &mut rng, "l.weight", &[n, k], DType::F32, 1.0 / (k as f32).sqrt());
        rand_weight(&mut ws, &mut rng, "norm.weight", &[k], DType::F32, 0.5);
        let case = Case::build(&name, TOL_F32, ws, |b, ins, rng| {
            let wide = rand_input(b, ins, rng, "wide", &[1, rows, 3 * k], 1.0);
            let x = b.slice(wide, 2, k, k).unwrap();
            let x = if reshaped { b.reshape(x, &[rows, k]).unwrap() } else { x };
            let w = b.weight("norm.weight", &[k]).unwrap();
            let h = b.rms_norm(x, Some(w), k, 1e-6, true).unwrap();
            let y = b.linear(h, "l", n, false).unwrap();
            b.output("y", y);
        });
        case.check();
    }
}

/// Computed scale and shift, and values made between the modulate and its linear: the linear
/// reads scale and shift where the graph has the modulate read them, so the memory plan keeps
/// them alive until the linear (`late_reads`); the values made in between must not take their
/// buffers.
#[test]
fn the_folded_modulates_scale_and_shift_live_until_the_linear() {
    let (bn, l, d) = (2, 5, 16);
    let name = "modulate of computed scale and shift, values made before its linear";
    let mut ws = WeightStore::new();
    let mut rng = Rng::new(hash(name));
    rand_weight(&mut ws, &mut rng, "l.weight", &[d, d], DType::F32, 1.0 / (d as f32).sqrt());
    let case = Case::build(name, TOL_F32, ws, |b, ins, rng| {
        let x = rand_input(b, ins, rng, "x", &[bn, l, d], 1.0);
        let e = rand_input(b, ins, rng, "e", &[bn, 1, d], 1.0);
        let sc = b.unary(e, Unary::Silu);
        let sh = b.unary(e, Unary::Neg);
        let m = b.modulate(x, sc, sh, NormKind::Rms, 1e-6).unwrap();
        // Same size as scale and shift, made after their last reader in the graph.
        let z1 = b.unary(e, Unary::Sigmoid);
        let z2 = b.unary(z1, Unary::Relu);
        let y = b.linear(m, "l", d, false).unwrap();
        let y = b.add(y, z2).unwrap();
        b.output("y", y);
    });
    case.check();
}
