// Linear y = x Wᵀ (+ b) (+ residual). x [M, K] f32. The weight is stored
// transposed, [K, ldw] (ldw = chunk columns padded to 8), as u32 words:
// f32 one word per value, f16/bf16 two values per word (low half first).
// A weight larger than one binding is split into column chunks; each chunk is
// one dispatch writing columns [n0, n0 + nc) of y.
//
// Blocked sums (issue #15): every kernel sums KB = 32 values of k into a fresh
// block sum and adds that to the running total, so no f32 sum is longer than
// KB + K/KB additions (at K = 10240, T5-XXL's wo, a single running sum had ~4x
// the rounding error of PyTorch's blocked GEMM).
const KB: u32 = 32u;

// W_DTYPE, load_w4, load_w1: shaders/weights.wgsl; LinearParams: shaders/linear_params.wgsl.

struct MatmulParams {
    batch: u32,
    m: u32,
    k: u32,
    n: u32,
    trans_b: u32,
}

@group(0) @binding(0) var<uniform> P: LinearParams;
@group(0) @binding(0) var<uniform> MM: MatmulParams;

@group(0) @binding(1) var<storage, read> X: array<f32>;
@group(0) @binding(2) var<storage, read> W: array<u32>;
@group(0) @binding(3) var<storage, read> B: array<f32>;
@group(0) @binding(4) var<storage, read> R: array<f32>;
@group(0) @binding(5) var<storage, read_write> Y: array<f32>;
@group(0) @binding(11) var<storage, read> GATE: array<f32>;
@group(0) @binding(12) var<storage, read> SC: array<f32>;
@group(0) @binding(13) var<storage, read> SH: array<f32>;
@group(0) @binding(14) var<storage, read> OTHER: array<f32>;

// Adds bias, the fused activation and residual, stores one value if in range.
fn store(row: u32, c: u32, v: f32) {
    let M = P.m; let N = P.n; let n0 = P.n0; let nc = P.nc;
    if (row >= M || c >= nc) { return; }
    var o = v;
    if (P.has_bias != 0u) { o = o + B[n0 + c]; }
    if (EPI_ACT != 0u) { o = act(EPI_ACT - 1u, o); }
    var idx = row * N + n0 + c;
    if (EPI_CAT != 0u) { idx = cat_row(row) * N + n0 + c; }
    if (EPI_EULER != 0u) {
        // Only the values of v (runs of euler_run, euler_stride apart, from euler_offset), stored
        // at v's own index j: x + dt·v with x in R and the σ table in GATE.
        if (idx < P.euler_offset) { return; }
        let q = idx - P.euler_offset;
        let r = q % P.euler_stride;
        if (r >= P.euler_run) { return; }
        let j = (q / P.euler_stride) * P.euler_run + r;
        Y[j] = R[j] + (GATE[P.euler_step + 1u] - GATE[P.euler_step]) * o;
        return;
    }
    if (EPI_GLU != 0u) {
        o = act(EPI_GLU - 1u, R[idx]) * o;
    } else if (EPI_GATE != 0u) {
        let g = P.gate_offset + (row / P.gate_len) * P.gate_stride_b + (row % P.gate_len) * P.gate_stride_r + n0 + c;
        o = R[idx] + GATE[g] * o;
    } else if (P.has_res != 0u) { o = o + R[idx]; }
    Y[idx] = o;
}

// The output row of y's row `row` in the folded concat (EPI_CAT).
fn cat_row(row: u32) -> u32 {
    return (row / P.cat_rows) * (P.cat_lead + P.cat_rows) + P.cat_lead + row % P.cat_rows;
}

// The folded concat's other rows (EPI_CAT), columns c0 .. c0 + 63 of this chunk: row q of other
// (batch q / cat_lead) goes before that batch's rows of y.
fn cat_other(c0: u32, lid: u32) {
    let N = P.n; let n0 = P.n0;
    for (var e = lid; e < P.cat_other_rows * TILE; e = e + 256u) {
        let q = e / TILE;
        let c = c0 + e % TILE;
        if (c < P.nc) {
            let orow = (q / P.cat_lead) * (P.cat_lead + P.cat_rows) + q % P.cat_lead;
            Y[orow * N + n0 + c] = OTHER[q * N + n0 + c];
        }
    }
}

// Baseline: one invocation per output value.
@compute @workgroup_size(64)
fn linear_naive(@builtin(global_invocation_id) gid: vec3<u32>) {
    let K = P.k; let ldw = P.ldw;
    let c = gid.x;
    let row = gid.y;
    if (c >= P.nc || row >= P.m) { return; }
    var acc = 0.0;
    for (var k0 = 0u; k0 < K; k0 = k0 + KB) {
        let k1 = min(k0 + KB, K);
        var t = 0.0;
        for (var k = k0; k < k1; k = k + 1u) {
            t = t + X[row * K + k] * load_w1(k, c, ldw);
        }
        acc = acc + t;
    }
    store(row, c, acc);
}

// GPUs: 64×64 output tile per workgroup of 256, 16-deep k slices staged in
// workgroup memory, 4×4 register block per invocation.
const TILE: u32 = 64u;
const BK: u32 = 16u;
var<workgroup> AS: array<array<f32, 64>, 16>; // [k][m]
var<workgroup> BS: array<array<f32, 64>, 16>; // [k][n]

// The folded modulate's row statistics (PRO_MOD): the tile's 64 rows, 4 invocations a row.
var<workgroup> ROW_PART: array<f32, 256>;
var<workgroup> ROW_MEAN: array<f32, 64>;
var<workgroup> ROW_RSTD: array<f32, 64>;

// The sum of the 4 partial sums of row r (each invocation's sum over k = q, q + 4, ...).
fn row_total(r: u32) -> f32 {
    return (ROW_PART[4u * r] + ROW_PART[4u * r + 1u]) + (ROW_PART[4u * r + 2u] + ROW_PART[4u * r + 3u]);
}

// The modulate kernel's statistics (norm.wgsl's modulate_wg) for the tile's rows m0 .. m0 + 63:
// the mean (LayerNorm; 0 for RMSNorm), then inverseSqrt(mean of squared deviations + eps).
// Called from uniform control flow (PRO_MOD is a pipeline constant).
fn modulate_stats(m0: u32, lid: u32) {
    let M = P.m; let K = P.k;
    let r = lid / 4u;
    let q = lid % 4u;
    let row = m0 + r;
    var mean = 0.0;
    if (PRO_MOD == 2u) {
        var s = 0.0;
        if (row < M) {
            for (var k0 = q; k0 < K; k0 = k0 + 4u * KB) {
                var t = 0.0;
                for (var k = k0; k < min(k0 + 4u * KB, K); k = k + 4u) { t = t + X[row * K + k]; }
                s = s + t;
            }
        }
        ROW_PART[lid] = s;
        workgroupBarrier();
        mean = row_total(r) / f32(K);
        workgroupBarrier();
    }
    var v = 0.0;
    if (row < M) {
        for (var k0 = q; k0 < K; k0 = k0 + 4u * KB) {
            var t = 0.0;
            for (var k = k0; k < min(k0 + 4u * KB, K); k = k + 4u) { let e = X[row * K + k] - mean; t = t + e * e; }
            v = v + t;
        }
    }
    ROW_PART[lid] = v;
    workgroupBarrier();
    if (q == 0u) {
        ROW_MEAN[r] = mean;
        ROW_RSTD[r] = inverseSqrt(row_total(r) / f32(K) + P.mod_eps);
    }
    workgroupBarrier();
}

// x[row, k] normalised, r the row within the tile: (x − mean)·rstd, then scaled (PRO_SCALE 1:
// · (1 + scale), 2: · scale) and shifted (PRO_SHIFT 1: + shift); a modulate takes both (the
// defaults), a norm its weight (and bias) with strides 0.
fn modulated(row: u32, r: u32, k: u32, v: f32) -> f32 {
    let b = row / P.mod_len;
    let t = row % P.mod_len;
    var y = (v - ROW_MEAN[r]) * ROW_RSTD[r];
    if (PRO_SCALE != 0u) {
        let sc = SC[P.scale_offset + b * P.scale_stride_b + t * P.scale_stride_r + k];
        if (PRO_SCALE == 1u) { y = y * (1.0 + sc); } else { y = y * sc; }
    }
    if (PRO_SHIFT != 0u) { y = y + SH[P.shift_offset + b * P.shift_stride_b + t * P.shift_stride_r + k]; }
    return y;
}

// The x tile of slice k0: 64 rows × 16 k into AS, 4 values per invocation (modulated as they
// are loaded where a modulate is folded in).
fn stage_x(m0: u32, k0: u32, lid: u32) {
    let M = P.m; let K = P.k;
    for (var t = 0u; t < 4u; t = t + 1u) {
        let e = lid * 4u + t;
        let r = e / BK;
        let kk = e % BK;
        let row = m0 + r;
        let k = k0 + kk;
        var v = 0.0;
        if (row < M && k < K) {
            v = X[row * K + k];
            if (PRO_MOD != 0u) { v = modulated(row, r, k, v); }
        }
        AS[kk][r] = v;
    }
}

// The weight tile of slice k0: 16 k × 64 columns of W into BS, one vec4 per invocation.
fn stage_w(c0: u32, k0: u32, lid: u32) {
    let kk = lid / 16u;
    let cc = (lid % 16u) * 4u;
    let k = k0 + kk;
    var w = vec4<f32>(0.0);
    if (k < P.k && c0 + cc < P.ldw) { w = load_w4(k, c0 + cc, P.ldw); }
    BS[kk][cc] = w.x; BS[kk][cc + 1u] = w.y; BS[kk][cc + 2u] = w.z; BS[kk][cc + 3u] = w.w;
}

// The 4 rows of x (invocation row ty) and the 4 columns of W (column group tx) at k slice row kk.
fn as4(kk: u32, ty: u32) -> vec4<f32> {
    return vec4<f32>(AS[kk][ty * 4u], AS[kk][ty * 4u + 1u], AS[kk][ty * 4u + 2u], AS[kk][ty * 4u + 3u]);
}
fn bs4(kk: u32, tx: u32) -> vec4<f32> {
    return vec4<f32>(BS[kk][tx * 4u], BS[kk][tx * 4u + 1u], BS[kk][tx * 4u + 2u], BS[kk][tx * 4u + 3u]);
}

@compute @workgroup_size(256)
fn linear_tiled(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let K = P.k;
    let m0 = wid.y * TILE;
    let c0 = wid.x * TILE;
    let tx = lid % 16u;
    let ty = lid / 16u;
    // acc: the running sums; t: the block sums of KB = 2 BK values of k.
    var acc: array<vec4<f32>, 4>;
    var t: array<vec4<f32>, 4>;
    for (var i = 0u; i < 4u; i = i + 1u) { acc[i] = vec4<f32>(0.0); t[i] = vec4<f32>(0.0); }
    if (PRO_MOD != 0u) { modulate_stats(m0, lid); }
    for (var k0 = 0u; k0 < K; k0 = k0 + BK) {
        stage_x(m0, k0, lid);
        stage_w(c0, k0, lid);
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk = kk + 1u) {
            let a = as4(kk, ty);
            let b = bs4(kk, tx);
            t[0] = t[0] + a.x * b;
            t[1] = t[1] + a.y * b;
            t[2] = t[2] + a.z * b;
            t[3] = t[3] + a.w * b;
        }
        if ((k0 + BK) % KB == 0u || k0 + BK >= K) {
            for (var i = 0u; i < 4u; i = i + 1u) { acc[i] = acc[i] + t[i]; t[i] = vec4<f32>(0.0); }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i = i + 1u) {
        for (var j = 0u; j < 4u; j = j + 1u) {
            store(m0 + ty * 4u + i, c0 + tx * 4u + j, acc[i][j]);
        }
    }
    if (EPI_CAT != 0u && wid.y == 0u) { cat_other(c0, lid); }
}

// A GLU's two linears over the same x in one dispatch (src/backend/wgpu/glu_pair.rs; the GPU
// tiling alone): W and B are the GLU's b linear (its up projection), W2 and B2 its a linear
// (the gate) with the same columns, and y = act(x W2ᵀ + b2) ⊙ (x Wᵀ + b), what linear_tiled's
// GLU epilogue stores after the gate's own dispatch. Each x tile is loaded once for both.
@group(0) @binding(15) var<storage, read> W2: array<u32>;
@group(0) @binding(16) var<storage, read> B2: array<f32>;
var<workgroup> BS2: array<array<f32, 64>, 16>; // [k][n] of W2

// As load_w4 (weights.wgsl), from W2.
fn load_w2_4(k: u32, c: u32, ldw: u32) -> vec4<f32> {
    let e = k * ldw + c;
    if (W_DTYPE == 0u) {
        return vec4<f32>(bitcast<f32>(W2[e]), bitcast<f32>(W2[e + 1u]), bitcast<f32>(W2[e + 2u]), bitcast<f32>(W2[e + 3u]));
    }
    return unpack_h16x4(W2[e >> 1u], W2[(e >> 1u) + 1u], W_DTYPE);
}

// As stage_w, W2's tile into BS2.
fn stage_w2(c0: u32, k0: u32, lid: u32) {
    let kk = lid / 16u;
    let cc = (lid % 16u) * 4u;
    let k = k0 + kk;
    var w = vec4<f32>(0.0);
    if (k < P.k && c0 + cc < P.ldw) { w = load_w2_4(k, c0 + cc, P.ldw); }
    BS2[kk][cc] = w.x; BS2[kk][cc + 1u] = w.y; BS2[kk][cc + 2u] = w.z; BS2[kk][cc + 3u] = w.w;
}

// As bs4, from W2's tile.
fn bs2_4(kk: u32, tx: u32) -> vec4<f32> {
    return vec4<f32>(BS2[kk][tx * 4u], BS2[kk][tx * 4u + 1u], BS2[kk][tx * 4u + 2u], BS2[kk][tx * 4u + 3u]);
}

// Stores act(a + b2) ⊙ (v + b) if in range (EPI_GLU: 1 + the activation code).
fn store_pair(row: u32, c: u32, v: f32, a: f32) {
    let n0 = P.n0;
    if (row >= P.m || c >= P.nc) { return; }
    var o = v;
    var g = a;
    if (P.has_bias != 0u) { o = o + B[n0 + c]; g = g + B2[n0 + c]; }
    Y[row * P.n + n0 + c] = act(EPI_GLU - 1u, g) * o;
}

@compute @workgroup_size(256)
fn linear_tiled_pair(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let K = P.k;
    let m0 = wid.y * TILE;
    let c0 = wid.x * TILE;
    let tx = lid % 16u;
    let ty = lid / 16u;
    // As linear_tiled's, for W (acc, t) and W2 (acc2, t2).
    var acc: array<vec4<f32>, 4>;
    var t: array<vec4<f32>, 4>;
    var acc2: array<vec4<f32>, 4>;
    var t2: array<vec4<f32>, 4>;
    for (var i = 0u; i < 4u; i = i + 1u) {
        acc[i] = vec4<f32>(0.0); t[i] = vec4<f32>(0.0); acc2[i] = vec4<f32>(0.0); t2[i] = vec4<f32>(0.0);
    }
    if (PRO_MOD != 0u) { modulate_stats(m0, lid); }
    for (var k0 = 0u; k0 < K; k0 = k0 + BK) {
        stage_x(m0, k0, lid);
        stage_w(c0, k0, lid);
        stage_w2(c0, k0, lid);
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk = kk + 1u) {
            let a = as4(kk, ty);
            let b = bs4(kk, tx);
            let b2 = bs2_4(kk, tx);
            t[0] = t[0] + a.x * b; t2[0] = t2[0] + a.x * b2;
            t[1] = t[1] + a.y * b; t2[1] = t2[1] + a.y * b2;
            t[2] = t[2] + a.z * b; t2[2] = t2[2] + a.z * b2;
            t[3] = t[3] + a.w * b; t2[3] = t2[3] + a.w * b2;
        }
        if ((k0 + BK) % KB == 0u || k0 + BK >= K) {
            for (var i = 0u; i < 4u; i = i + 1u) {
                acc[i] = acc[i] + t[i]; t[i] = vec4<f32>(0.0);
                acc2[i] = acc2[i] + t2[i]; t2[i] = vec4<f32>(0.0);
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i = i + 1u) {
        for (var j = 0u; j < 4u; j = j + 1u) {
            store_pair(m0 + ty * 4u + i, c0 + tx * 4u + j, acc[i][j], acc2[i][j]);
        }
    }
}

// Batched matmul C[b] = A[b] [M,K] × B[b] ([K,N], or [N,K] when trans_b), naive.
// Parameters MM. Bindings: X = A, R = B, Y = C
// (the auto layout holds only the bindings an entry point uses).
@compute @workgroup_size(64)
fn matmul_naive(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let M = MM.m; let K = MM.k; let N = MM.n; let tb = MM.trans_b;
    let n = gid.x;
    let bm = gid.y + gid.z * nwg.y;
    if (n >= N || bm >= MM.batch * M) { return; }
    let b = bm / M;
    let m = bm % M;
    var acc = 0.0;
    for (var k0 = 0u; k0 < K; k0 = k0 + KB) {
        let k1 = min(k0 + KB, K);
        var t = 0.0;
        for (var k = k0; k < k1; k = k + 1u) {
            var bv: f32;
            if (tb != 0u) { bv = R[b * N * K + n * K + k]; } else { bv = R[b * K * N + k * N + n]; }
            t = t + X[b * M * K + m * K + k] * bv;
        }
        acc = acc + t;
    }
    Y[bm * N + n] = acc;
}
