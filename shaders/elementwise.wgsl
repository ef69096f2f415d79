// Elementwise ops over flat index spaces: unary activations, GLU, affine,
// broadcast binary, gated residual. 256 invocations a group, 2-D grid. The
// parameter structs mirror src/backend/wgpu/kernels/elementwise.rs.

@group(0) @binding(1) var<storage, read> A: array<f32>;
@group(0) @binding(2) var<storage, read> BV: array<f32>;
@group(0) @binding(3) var<storage, read_write> Y: array<f32>;
@group(0) @binding(4) var<storage, read> G: array<f32>;

fn flat_index(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return flat_group(wid, nwg) * 256u + lid;
}

// n values; op as `act`'s codes.
struct UnaryParams {
    n: u32,
    op: u32,
}
@group(0) @binding(0) var<uniform> UN: UnaryParams;

@compute @workgroup_size(256)
fn unary(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_index(wid, nwg, lid);
    if (i >= UN.n) { return; }
    Y[i] = act(UN.op, A[i]);
}

// act(a) ⊙ b.
@compute @workgroup_size(256)
fn glu(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_index(wid, nwg, lid);
    if (i >= UN.n) { return; }
    Y[i] = act(UN.op, A[i]) * BV[i];
}

// a · mul + add.
struct AffineParams {
    n: u32,
    mul: f32,
    add: f32,
}
@group(0) @binding(0) var<uniform> AF: AffineParams;

@compute @workgroup_size(256)
fn affine(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_index(wid, nwg, lid);
    if (i >= AF.n) { return; }
    Y[i] = A[i] * AF.mul + AF.add;
}

// Broadcast binary, rank ≤ 6: out shape and the operands' strides per axis ax
// at [ax >> 2u][ax & 3u].
struct BinaryParams {
    n: u32,
    // 0 add, 1 sub, 2 mul, 3 div
    op: u32,
    rank: u32,
    // element offsets of the operands in their buffers (views read in place)
    a_offset: u32,
    shape: array<vec4<u32>, 2>,
    a_strides: array<vec4<u32>, 2>,
    b_strides: array<vec4<u32>, 2>,
    b_offset: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}
@group(0) @binding(0) var<uniform> BIN: BinaryParams;

@compute @workgroup_size(256)
fn binary(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_index(wid, nwg, lid);
    if (i >= BIN.n) { return; }
    let rank = BIN.rank;
    var rem = i;
    var ia = BIN.a_offset;
    var ib = BIN.b_offset;
    for (var d = 0u; d < rank; d = d + 1u) {
        let ax = rank - 1u - d;
        let n = BIN.shape[ax >> 2u][ax & 3u];
        let ix = rem % n;
        rem = rem / n;
        ia = ia + ix * BIN.a_strides[ax >> 2u][ax & 3u];
        ib = ib + ix * BIN.b_strides[ax >> 2u][ax & 3u];
    }
    let a = A[ia];
    let b = BV[ib];
    switch BIN.op {
        case 0u: { Y[i] = a + b; }
        case 1u: { Y[i] = a - b; }
        case 2u: { Y[i] = a * b; }
        default: { Y[i] = a / b; }
    }
}

// x + g ⊙ y, x [B, len, d], g [B|1, len|1, d] read at an offset by batch/row strides.
struct GatedResidualParams {
    n: u32,
    len: u32,
    d: u32,
    gate_stride_b: u32,
    gate_stride_r: u32,
    // g's element offset in its buffer (a row of the stacked AdaLN values, read in place)
    gate_offset: u32,
}
@group(0) @binding(0) var<uniform> GR: GatedResidualParams;

@compute @workgroup_size(256)
fn gated_residual(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_index(wid, nwg, lid);
    if (i >= GR.n) { return; }
    let D = GR.d;
    let row = i / D;
    let c = i % D;
    let b = row / GR.len;
    let r = row % GR.len;
    Y[i] = A[i] + G[GR.gate_offset + b * GR.gate_stride_b + r * GR.gate_stride_r + c] * BV[i];
}
