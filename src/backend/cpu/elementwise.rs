//! Reference elementwise ops.

use crate::graph::builder::broadcast_strides;
use crate::graph::{Binary, Unary};

pub fn unary_f(u: Unary, x: f32) -> f32 {
    let v = x as f64;
    (match u {
        Unary::Silu => v / (1.0 + (-v).exp()),
        Unary::GeluTanh => 0.5 * v * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (v + 0.044715 * v * v * v)).tanh()),
        Unary::GeluErf => 0.5 * v * (1.0 + erf(v / std::f64::consts::SQRT_2)),
        Unary::Sigmoid => 1.0 / (1.0 + (-v).exp()),
        Unary::Exp => v.exp(),
        Unary::Softplus => {
            if v > 20.0 {
                v
            } else {
                v.exp().ln_1p()
            }
        }
        Unary::Relu => v.max(0.0),
        Unary::Neg => -v,
    }) as f32
}

/// erf by Abramowitz–Stegun 7.1.26 refined with a series: accurate to ~1e-12
/// where it matters, which is far below f32 resolution.
pub fn erf(x: f64) -> f64 {
    // Series for small |x|, continued fraction via erfc for large.
    if x.abs() < 2.5 {
        let mut sum = x;
        let mut term = x;
        let x2 = x * x;
        let mut n = 0.0;
        loop {
            n += 1.0;
            term *= -x2 / n;
            let t = term / (2.0 * n + 1.0);
            sum += t;
            if t.abs() < 1e-17 * sum.abs() {
                break;
            }
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    } else {
        // erfc(x) continued fraction (Lentz), x ≥ 2.5.
        let a = x.abs();
        let mut f = a;
        let mut c = a;
        let mut d = 0.0;
        for i in 1..200 {
            let an = i as f64 * 0.5;
            d = a + an * d;
            d = 1.0 / d;
            c = a + an / c;
            let delta = c * d;
            f *= delta;
            if (delta - 1.0).abs() < 1e-16 {
                break;
            }
        }
        let erfc = (-a * a).exp() / (f * std::f64::consts::PI.sqrt());
        (1.0 - erfc).copysign(x)
    }
}

pub fn unary(x: &[f32], u: Unary) -> Vec<f32> {
    x.iter().map(|&v| unary_f(u, v)).collect()
}

pub fn glu(a: &[f32], b: &[f32], act: Unary) -> Vec<f32> {
    a.iter().zip(b).map(|(&x, &y)| (unary_f(act, x) as f64 * y as f64) as f32).collect()
}

pub fn binary(a: &[f32], ashape: &[usize], b: &[f32], bshape: &[usize], out: &[usize], op: Binary) -> Vec<f32> {
    let sa = broadcast_strides(ashape, out);
    let sb = broadcast_strides(bshape, out);
    let n: usize = out.iter().product();
    let mut y = vec![0f32; n];
    let mut idx = vec![0usize; out.len()];
    for (i, o) in y.iter_mut().enumerate() {
        let mut rem = i;
        for d in (0..out.len()).rev() {
            idx[d] = rem % out[d];
            rem /= out[d];
        }
        let ia: usize = idx.iter().zip(&sa).map(|(i, s)| i * s).sum();
        let ib: usize = idx.iter().zip(&sb).map(|(i, s)| i * s).sum();
        let (x, z) = (a[ia] as f64, b[ib] as f64);
        *o = (match op {
            Binary::Add => x + z,
            Binary::Sub => x - z,
            Binary::Mul => x * z,
            Binary::Div => x / z,
        }) as f32;
    }
    y
}

pub fn affine(x: &[f32], mul: f32, add: f32) -> Vec<f32> {
    x.iter().map(|&v| (v as f64 * mul as f64 + add as f64) as f32).collect()
}

/// x + g ⊙ y with g broadcast as [B|1, R|1, D].
pub fn gated_residual(x: &[f32], xshape: &[usize], g: &[f32], gshape: &[usize], y: &[f32]) -> Vec<f32> {
    let (bn, rn, d) = (xshape[0], xshape[1], xshape[2]);
    let mut o = vec![0f32; x.len()];
    for b in 0..bn {
        for r in 0..rn {
            let gr = super::norm::row_of(g, gshape, b, r);
            let base = (b * rn + r) * d;
            for i in 0..d {
                o[base + i] = (x[base + i] as f64 + gr[i] as f64 * y[base + i] as f64) as f32;
            }
        }
    }
    o
}
