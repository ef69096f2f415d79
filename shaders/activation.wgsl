// Activations by code, shared by the unary/GLU kernels and the linears' fused epilogue (so a
// fused activation rounds exactly as the unary kernel would).

fn erf_approx(x: f32) -> f32 {
    // Abramowitz–Stegun 7.1.26 (|error| < 1.5e-7).
    let s = sign(x);
    let a = abs(x);
    let t = 1.0 / (1.0 + 0.3275911 * a);
    let y = 1.0 - (((((1.061405429 * t - 1.453152027) * t) + 1.421413741) * t - 0.284496736) * t + 0.254829592) * t * exp(-a * a);
    return s * y;
}

// Op codes match `graph::Unary` order: Silu, GeluTanh, GeluErf, Sigmoid, Exp, Softplus, Relu, Neg.
fn act(op: u32, x: f32) -> f32 {
    switch op {
        case 0u: { return x / (1.0 + exp(-x)); }
        case 1u: {
            let u = 0.7978845608028654 * (x + 0.044715 * x * x * x);
            // tanh via exp, clamped so exp never overflows.
            let e = exp(-2.0 * abs(clamp(u, -15.0, 15.0)));
            let th = sign(u) * (1.0 - e) / (1.0 + e);
            return 0.5 * x * (1.0 + th);
        }
        case 2u: { return 0.5 * x * (1.0 + erf_approx(x * 0.7071067811865476)); }
        case 3u: { return 1.0 / (1.0 + exp(-x)); }
        case 4u: { return exp(x); }
        case 5u: {
            if (x > 20.0) { return x; }
            return log(1.0 + exp(x));
        }
        case 6u: { return max(x, 0.0); }
        default: { return -x; }
    }
}
