// Elementwise ops over flat index spaces: unary activations, GLU, affine,
// broadcast binary, gated residual. 256 invocations a group, 2-D grid.

@group(0) @binding(1) var<storage, read> A: array<f32>;
@group(0) @binding(2) var<storage, read> BV: array<f32>;
@group(0) @binding(3) var<storage, read_write> Y: array<f32>;
@group(0) @binding(4) var<storage, read> G: array<f32>;

fn flat_index(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return flat_group(wid, nwg) * 256u + lid;
}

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

// params: 0 n, 1 op
@compute @workgroup_size(256)
fn unary(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_index(wid, nwg, lid);
    if (i >= pu(0u)) { return; }
    Y[i] = act(pu(1u), A[i]);
}

// act(a) ⊙ b. params: 0 n, 1 op
@compute @workgroup_size(256)
fn glu(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_index(wid, nwg, lid);
    if (i >= pu(0u)) { return; }
    Y[i] = act(pu(1u), A[i]) * BV[i];
}

// params: 0 n, 1 mul, 2 add
@compute @workgroup_size(256)
fn affine(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_index(wid, nwg, lid);
    if (i >= pu(0u)) { return; }
    Y[i] = A[i] * pf(1u) + pf(2u);
}

// Broadcast binary, rank ≤ 6. params: 0 n, 1 op (add, sub, mul, div), 2 rank,
// 3..8 out shape, 9..14 a strides, 15..20 b strides
@compute @workgroup_size(256)
fn binary(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_index(wid, nwg, lid);
    if (i >= pu(0u)) { return; }
    let rank = pu(2u);
    var rem = i;
    var ia = 0u;
    var ib = 0u;
    for (var d = 0u; d < rank; d = d + 1u) {
        let ax = rank - 1u - d;
        let n = pu(3u + ax);
        let ix = rem % n;
        rem = rem / n;
        ia = ia + ix * pu(9u + ax);
        ib = ib + ix * pu(15u + ax);
    }
    let a = A[ia];
    let b = BV[ib];
    switch pu(1u) {
        case 0u: { Y[i] = a + b; }
        case 1u: { Y[i] = a - b; }
        case 2u: { Y[i] = a * b; }
        default: { Y[i] = a / b; }
    }
}

// x + g ⊙ y, x [B, R, D], g [B|1, R|1, D]. params: 0 n, 1 R, 2 D, 3 g batch stride, 4 g row stride
@compute @workgroup_size(256)
fn gated_residual(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_index(wid, nwg, lid);
    if (i >= pu(0u)) { return; }
    let D = pu(2u);
    let row = i / D;
    let c = i % D;
    let b = row / pu(1u);
    let r = row % pu(1u);
    Y[i] = A[i] + G[b * pu(3u) + r * pu(4u) + c] * BV[i];
}
