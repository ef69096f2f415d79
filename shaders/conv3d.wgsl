// 3-D convolution over channels-last activations (LTX-Video VAE).
// X [F, H, W, Cin] f32, Y [Fo, Ho, Wo, Cout] f32. The weight [Cout, Cin, kt, kh, kw]
// is stored like a linear weight: transposed to [K, ldw] u32 words (K = Cin·T rows in
// checkpoint order ci·T + tap, T = kt·kh·kw taps; f32 one word per value, f16/bf16 two);
// a weight larger than one binding is split into column chunks, one dispatch each,
// writing output channels [n0, n0 + nc). Time is padded by replicating the first/last
// frame (the frame index is clamped), space by zeros (pad_h rows above, pad_w columns
// left; what lies below/right of the input is zero as well).

// W_DTYPE, load_w4, load_w1: shaders/weights.wgsl.

// `Conv3dParams` in src/backend/wgpu/kernels/conv3d.rs; flags are 0 or 1.
struct Conv3dParams {
    f: u32,
    h: u32,
    w: u32,
    cin: u32,
    fo: u32,
    ho: u32,
    wo: u32,
    cout: u32,
    kt: u32,
    kh: u32,
    kw: u32,
    stride_t: u32,
    stride_h: u32,
    stride_w: u32,
    pad_t: u32,
    pad_h: u32,
    pad_w: u32,
    n0: u32,
    nc: u32,
    ldw: u32,
    has_bias: u32,
    has_res: u32,
    // Fo·Ho·Wo
    m: u32,
    // kt·kh·kw
    taps: u32,
    // conv_im2col only: the first output pixel of the chunk, texels per texture row
    m0: u32,
    k4p: u32,
}

@group(0) @binding(0) var<uniform> P: Conv3dParams;

@group(0) @binding(1) var<storage, read> X: array<f32>;
@group(0) @binding(2) var<storage, read> W: array<u32>;
@group(0) @binding(3) var<storage, read> B: array<f32>;
@group(0) @binding(4) var<storage, read> R: array<f32>;
@group(0) @binding(5) var<storage, read_write> Y: array<f32>;

// Output pixel m as (fo, yo, xo).
fn pixel(m: u32) -> vec3<u32> {
    let Ho = P.ho; let Wo = P.wo;
    return vec3<u32>(m / (Ho * Wo), (m / Wo) % Ho, m % Wo);
}

// Tap index as (dt, dy, dx).
fn tap3(tap: u32) -> vec3<u32> {
    let kh = P.kh; let kw = P.kw;
    return vec3<u32>(tap / (kh * kw), (tap / kw) % kh, tap % kw);
}

// Element index of channel 0 of the input pixel that output pixel p reads at tap d,
// or -1 where that pixel is zero padding.
fn tap_base(p: vec3<u32>, d: vec3<u32>) -> i32 {
    let F = i32(P.f); let H = i32(P.h); let Wd = i32(P.w);
    let f = clamp(i32(p.x * P.stride_t + d.x) - i32(P.pad_t), 0, F - 1);
    let y = i32(p.y * P.stride_h + d.y) - i32(P.pad_h);
    let x = i32(p.z * P.stride_w + d.z) - i32(P.pad_w);
    if (y < 0 || y >= H || x < 0 || x >= Wd) { return -1; }
    return ((f * H + y) * Wd + x) * i32(P.cin);
}

// Adds bias and residual, stores one value if in range.
fn store(m: u32, c: u32, v: f32) {
    let M = P.m; let N = P.cout; let n0 = P.n0; let nc = P.nc;
    if (m >= M || c >= nc) { return; }
    var o = v;
    if (P.has_bias != 0u) { o = o + B[n0 + c]; }
    let idx = m * N + n0 + c;
    if (P.has_res != 0u) { o = o + R[idx]; }
    Y[idx] = o;
}

// Baseline: one invocation per output value.
@compute @workgroup_size(64)
fn conv_naive(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let nc = P.nc; let Cin = P.cin; let T = P.taps; let ldw = P.ldw;
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= P.m * nc) { return; }
    let c = i % nc;
    let m = i / nc;
    let p = pixel(m);
    var acc = 0.0;
    for (var tap = 0u; tap < T; tap = tap + 1u) {
        let base = tap_base(p, tap3(tap));
        if (base < 0) { continue; }
        for (var ci = 0u; ci < Cin; ci = ci + 1u) {
            acc = acc + X[u32(base) + ci] * load_w1(ci * T + tap, c, ldw);
        }
    }
    store(m, c, acc);
}

// CPU adapters: each invocation owns 4 output pixels × 4 output channels, no
// workgroup memory. x of the workgroup walks channel groups (contiguous weight
// loads across lanes), y walks pixel groups; z folds grids over the y limit. The
// workgroup is 8×8, 4×16, 2×32 or 1×64 (entries conv_rb8/4/2/1) so that layers
// with few output channels do not leave lanes idle.
fn conv_rb(gid: vec3<u32>, rows_per_z: u32) {
    let M = P.m; let Cin = P.cin; let T = P.taps; let ldw = P.ldw;
    let c = gid.x * 4u;
    let m0 = (gid.y + gid.z * rows_per_z) * 4u;
    if (c >= P.nc || m0 >= M) { return; }
    let p0 = pixel(m0);
    let p1 = pixel(min(m0 + 1u, M - 1u));
    let p2 = pixel(min(m0 + 2u, M - 1u));
    let p3 = pixel(min(m0 + 3u, M - 1u));
    var a0 = vec4<f32>(0.0); var a1 = vec4<f32>(0.0); var a2 = vec4<f32>(0.0); var a3 = vec4<f32>(0.0);
    for (var tap = 0u; tap < T; tap = tap + 1u) {
        let d = tap3(tap);
        let b0 = tap_base(p0, d); let b1 = tap_base(p1, d); let b2 = tap_base(p2, d); let b3 = tap_base(p3, d);
        if (max(max(b0, b1), max(b2, b3)) < 0) { continue; }
        // Padding reads channel 0 of pixel 0 (always in range) and weighs it by 0.
        let v0 = select(0.0, 1.0, b0 >= 0); let v1 = select(0.0, 1.0, b1 >= 0);
        let v2 = select(0.0, 1.0, b2 >= 0); let v3 = select(0.0, 1.0, b3 >= 0);
        let o0 = u32(max(b0, 0)); let o1 = u32(max(b1, 0)); let o2 = u32(max(b2, 0)); let o3 = u32(max(b3, 0));
        for (var ci = 0u; ci < Cin; ci = ci + 1u) {
            let w = load_w4(ci * T + tap, c, ldw);
            a0 = a0 + (X[o0 + ci] * v0) * w;
            a1 = a1 + (X[o1 + ci] * v1) * w;
            a2 = a2 + (X[o2 + ci] * v2) * w;
            a3 = a3 + (X[o3 + ci] * v3) * w;
        }
    }
    for (var j = 0u; j < 4u; j = j + 1u) {
        store(m0, c + j, a0[j]);
        store(m0 + 1u, c + j, a1[j]);
        store(m0 + 2u, c + j, a2[j]);
        store(m0 + 3u, c + j, a3[j]);
    }
}

@compute @workgroup_size(8, 8)
fn conv_rb8(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) { conv_rb(gid, nwg.y * 8u); }
@compute @workgroup_size(4, 16)
fn conv_rb4(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) { conv_rb(gid, nwg.y * 16u); }
@compute @workgroup_size(2, 32)
fn conv_rb2(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) { conv_rb(gid, nwg.y * 32u); }
@compute @workgroup_size(1, 64)
fn conv_rb1(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) { conv_rb(gid, nwg.y * 64u); }

// GPUs: implicit GEMM. 64 pixels × 64 channels per workgroup of 256, the
// reduction (taps-major, K' = tap·Cin + ci) in 16-deep slices staged in
// workgroup memory, 4×4 register block per invocation.
const TILE: u32 = 64u;
const BK: u32 = 16u;
var<workgroup> AS: array<array<f32, 64>, 16>; // [k][m]
var<workgroup> BS: array<array<f32, 64>, 16>; // [k][n]

@compute @workgroup_size(256)
fn conv_tiled(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let M = P.m; let Cin = P.cin; let T = P.taps; let ldw = P.ldw;
    let K = Cin * T;
    let m0 = (wid.y + wid.z * nwg.y) * TILE;
    let c0 = wid.x * TILE;
    let tx = lid % 16u;
    let ty = lid / 16u;
    // The x tile row this invocation loads (fixed for the whole reduction).
    let ar = lid / 4u;
    let ak = (lid % 4u) * 4u;
    let am = m0 + ar;
    let ap = pixel(min(am, M - 1u));
    var acc: array<vec4<f32>, 4>;
    for (var i = 0u; i < 4u; i = i + 1u) { acc[i] = vec4<f32>(0.0); }
    for (var k0 = 0u; k0 < K; k0 = k0 + BK) {
        for (var t = 0u; t < 4u; t = t + 1u) {
            let k = k0 + ak + t;
            var v = 0.0;
            if (am < M && k < K) {
                let tap = k / Cin;
                let base = tap_base(ap, tap3(tap));
                if (base >= 0) { v = X[u32(base) + k % Cin]; }
            }
            AS[ak + t][ar] = v;
        }
        {
            let kk = lid / 16u;
            let cc = (lid % 16u) * 4u;
            let k = k0 + kk;
            var w = vec4<f32>(0.0);
            if (k < K && c0 + cc < ldw) { w = load_w4((k % Cin) * T + k / Cin, c0 + cc, ldw); }
            BS[kk][cc] = w.x; BS[kk][cc + 1u] = w.y; BS[kk][cc + 2u] = w.z; BS[kk][cc + 3u] = w.w;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk = kk + 1u) {
            let a = vec4<f32>(AS[kk][ty * 4u], AS[kk][ty * 4u + 1u], AS[kk][ty * 4u + 2u], AS[kk][ty * 4u + 3u]);
            let b = vec4<f32>(BS[kk][tx * 4u], BS[kk][tx * 4u + 1u], BS[kk][tx * 4u + 2u], BS[kk][tx * 4u + 3u]);
            acc[0] = acc[0] + a.x * b;
            acc[1] = acc[1] + a.y * b;
            acc[2] = acc[2] + a.z * b;
            acc[3] = acc[3] + a.w * b;
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i = i + 1u) {
        for (var j = 0u; j < 4u; j = j + 1u) {
            store(m0 + ty * 4u + i, c0 + tx * 4u + j, acc[i][j]);
        }
    }
}
