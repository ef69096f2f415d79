// Linear for CPU adapters (lavapipe/llvmpipe). llvmpipe runs 8 invocations as
// one SIMD row and, inside any loop, performs each storage load lane by lane;
// a vec4 load costs about what a scalar one does. So each invocation loads
// whole vec4s and reuses every loaded value in many FMAs: a 4×4 register block
// (f32 weights) or 2×8 (16-bit weights, 8 columns per vec4<u32>), no
// workgroup memory. Needs K % 4 == 0; weights [K, ldw] with ldw % 8 == 0.
// Blocked sums as in linear.wgsl: each 32 values of k (8 vec4 steps) go into
// fresh block sums (t*, u*), then into the accumulators.

override W_DTYPE: u32 = 0u; // 0 f32, 1 f16, 2 bf16

// LinearParams: shaders/linear_params.wgsl.
@group(0) @binding(0) var<uniform> P: LinearParams;

@group(0) @binding(1) var<storage, read> X4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> W4: array<vec4<u32>>;
@group(0) @binding(3) var<storage, read> B: array<f32>;
@group(0) @binding(4) var<storage, read> R: array<f32>;
@group(0) @binding(5) var<storage, read_write> Y: array<f32>;
@group(0) @binding(11) var<storage, read> GATE: array<f32>;

fn store(row: u32, c: u32, v: f32) {
    let M = P.m; let N = P.n; let n0 = P.n0; let nc = P.nc;
    if (row >= M || c >= nc) { return; }
    var o = v;
    if (P.has_bias != 0u) { o = o + B[n0 + c]; }
    if (EPI_ACT != 0u) { o = act(EPI_ACT - 1u, o); }
    let idx = row * N + n0 + c;
    if (EPI_GLU != 0u) {
        o = act(EPI_GLU - 1u, R[idx]) * o;
    } else if (EPI_GATE != 0u) {
        let g = P.gate_offset + (row / P.gate_len) * P.gate_stride_b + (row % P.gate_len) * P.gate_stride_r + n0 + c;
        o = R[idx] + GATE[g] * o;
    } else if (P.has_res != 0u) { o = o + R[idx]; }
    Y[idx] = o;
}

fn f32x4(w: vec4<u32>) -> vec4<f32> { return bitcast<vec4<f32>>(w); }

fn h16x8(w: vec4<u32>, hi: bool) -> vec4<f32> {
    // Columns 0..3 (hi = false) or 4..7 of the 8 packed in w.
    var a = w.x; var b = w.y;
    if (hi) { a = w.z; b = w.w; }
    return unpack_h16x4(a, b, W_DTYPE);
}

// f32 weights: invocation = 4 rows × 4 columns. Grid: (ceil(nc/4)/64, ceil(M/4)).
@compute @workgroup_size(64)
fn linear_rb_f32(@builtin(global_invocation_id) gid: vec3<u32>) {
    let M = P.m; let K = P.k; let ldw = P.ldw;
    let c = gid.x * 4u;
    let r0 = gid.y * 4u;
    if (c >= P.nc || r0 >= M) { return; }
    let k4 = K / 4u;
    let x0 = min(r0, M - 1u) * k4;
    let x1 = min(r0 + 1u, M - 1u) * k4;
    let x2 = min(r0 + 2u, M - 1u) * k4;
    let x3 = min(r0 + 3u, M - 1u) * k4;
    let lw = ldw / 4u;
    var a0 = vec4<f32>(0.0); var a1 = vec4<f32>(0.0); var a2 = vec4<f32>(0.0); var a3 = vec4<f32>(0.0);
    var wo = c / 4u;
    for (var kb = 0u; kb < k4; kb = kb + 8u) {
        let ke = min(kb + 8u, k4);
        var t0 = vec4<f32>(0.0); var t1 = vec4<f32>(0.0); var t2 = vec4<f32>(0.0); var t3 = vec4<f32>(0.0);
        for (var k = kb; k < ke; k = k + 1u) {
            let xa = X4[x0 + k]; let xb = X4[x1 + k]; let xc = X4[x2 + k]; let xd = X4[x3 + k];
            let w0 = f32x4(W4[wo]); let w1 = f32x4(W4[wo + lw]); let w2 = f32x4(W4[wo + 2u * lw]); let w3 = f32x4(W4[wo + 3u * lw]);
            wo = wo + 4u * lw;
            t0 = t0 + xa.x * w0 + xa.y * w1 + xa.z * w2 + xa.w * w3;
            t1 = t1 + xb.x * w0 + xb.y * w1 + xb.z * w2 + xb.w * w3;
            t2 = t2 + xc.x * w0 + xc.y * w1 + xc.z * w2 + xc.w * w3;
            t3 = t3 + xd.x * w0 + xd.y * w1 + xd.z * w2 + xd.w * w3;
        }
        a0 = a0 + t0; a1 = a1 + t1; a2 = a2 + t2; a3 = a3 + t3;
    }
    for (var j = 0u; j < 4u; j = j + 1u) {
        store(r0, c + j, a0[j]);
        store(r0 + 1u, c + j, a1[j]);
        store(r0 + 2u, c + j, a2[j]);
        store(r0 + 3u, c + j, a3[j]);
    }
}

// 16-bit weights: invocation = 2 rows × 8 columns. Grid: (ceil(nc/8)/64, ceil(M/2)).
@compute @workgroup_size(64)
fn linear_rb_h16(@builtin(global_invocation_id) gid: vec3<u32>) {
    let M = P.m; let K = P.k; let ldw = P.ldw;
    let c = gid.x * 8u;
    let r0 = gid.y * 2u;
    if (c >= P.nc || r0 >= M) { return; }
    let k4 = K / 4u;
    let x0 = min(r0, M - 1u) * k4;
    let x1 = min(r0 + 1u, M - 1u) * k4;
    let lw = ldw / 8u;
    var a0 = vec4<f32>(0.0); var a1 = vec4<f32>(0.0); var b0 = vec4<f32>(0.0); var b1 = vec4<f32>(0.0);
    var wo = c / 8u;
    for (var kb = 0u; kb < k4; kb = kb + 8u) {
        let ke = min(kb + 8u, k4);
        var t0 = vec4<f32>(0.0); var t1 = vec4<f32>(0.0); var u0 = vec4<f32>(0.0); var u1 = vec4<f32>(0.0);
        for (var k = kb; k < ke; k = k + 1u) {
            let xa = X4[x0 + k]; let xb = X4[x1 + k];
            let q0 = W4[wo]; let q1 = W4[wo + lw]; let q2 = W4[wo + 2u * lw]; let q3 = W4[wo + 3u * lw];
            wo = wo + 4u * lw;
            let l0 = h16x8(q0, false); let l1 = h16x8(q1, false); let l2 = h16x8(q2, false); let l3 = h16x8(q3, false);
            let h0 = h16x8(q0, true); let h1 = h16x8(q1, true); let h2 = h16x8(q2, true); let h3 = h16x8(q3, true);
            t0 = t0 + xa.x * l0 + xa.y * l1 + xa.z * l2 + xa.w * l3;
            u0 = u0 + xa.x * h0 + xa.y * h1 + xa.z * h2 + xa.w * h3;
            t1 = t1 + xb.x * l0 + xb.y * l1 + xb.z * l2 + xb.w * l3;
            u1 = u1 + xb.x * h0 + xb.y * h1 + xb.z * h2 + xb.w * h3;
        }
        a0 = a0 + t0; b0 = b0 + u0; a1 = a1 + t1; b1 = b1 + u1;
    }
    for (var j = 0u; j < 4u; j = j + 1u) {
        store(r0, c + j, a0[j]);
        store(r0, c + 4u + j, b0[j]);
        store(r0 + 1u, c + j, a1[j]);
        store(r0 + 1u, c + 4u + j, b1[j]);
    }
}
