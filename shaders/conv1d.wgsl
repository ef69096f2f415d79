// Causal depthwise conv1d over time (Gated DeltaNet's short conv), SiLU fused
// optionally. x [B, L, C], w [C, K] (f32), y [B, L, C]:
// y[b, t, c] = Σ_j w[c, j]·x[b, t − (K−1) + j, c], zero before t = 0.
// One invocation per output value: the kernel is K ≤ a few taps wide and reads
// neighbouring channels with neighbouring invocations, so it needs no
// workgroup memory and serves every adapter.

// `CausalConv1dParams` in src/backend/wgpu/kernels/conv1d.rs.
struct CausalConv1dParams {
    // B·L·C
    n: u32,
    len: u32,
    channels: u32,
    k: u32,
    // 0 or 1
    silu: u32,
    // Row r (= b·L + t) of x starts at x_offset + r·x_stride: a view read in place (Qwen3.5's
    // qkv, sliced out of the Gated DeltaNet's one input projection), else 0 and channels. y is
    // plain.
    x_offset: u32,
    x_stride: u32,
}

@group(0) @binding(0) var<uniform> P: CausalConv1dParams;

@group(0) @binding(1) var<storage, read> X: array<f32>;
@group(0) @binding(2) var<storage, read> W: array<f32>;
@group(0) @binding(3) var<storage, read_write> Y: array<f32>;

@compute @workgroup_size(256)
fn conv1d_causal(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    if (i >= P.n) { return; }
    let L = P.len; let C = P.channels; let K = P.k;
    let c = i % C;
    let row = i / C;
    let t = row % L;
    let x0 = P.x_offset + (row - t) * P.x_stride + c; // row (b·L + 0), channel c
    var acc = 0.0;
    for (var j = 0u; j < K; j = j + 1u) {
        if (t + j + 1u >= K) {
            let tt = t + j + 1u - K;
            acc = acc + W[c * K + j] * X[x0 + tt * P.x_stride];
        }
    }
    if (P.silu != 0u) { acc = acc / (1.0 + exp(-acc)); }
    Y[i] = acc;
}

@group(0) @binding(4) var<storage, read> X4: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> Y4: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> W4: array<vec4<f32>>;

// conv1d_causal for C % 4 == 0: an invocation per 4 channels of one time step, the step the
// workgroup's (row = b·L + t from the grid's y), so the index arithmetic is uniform across the
// lanes (llvmpipe divides lane by lane) and x and y move as vec4s. Same sums in the same order.
// x's rows at x_offset + row·x_stride (both multiples of 4). Grid: (ceil(C / 4 / 64), B·L).
fn conv_x4(row: u32, c4: u32) -> vec4<f32> { return X4[(P.x_offset + row * P.x_stride) / 4u + c4]; }
@compute @workgroup_size(64)
fn conv1d_causal4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let C4 = P.channels / 4u; let K = P.k;
    let c4 = wid.x * 64u + lid;
    let row = wid.y;
    if (c4 >= C4) { return; }
    let t = row % P.len;
    let c = 4u * c4;
    var acc = vec4<f32>(0.0);
    if (K == 4u) {
        // Qwen3.5's 4 taps: the 4 channels' taps as 4 vec4 loads (a vec4 costs llvmpipe about
        // what a scalar does), taken apart per tap with constant indices, the taps written out
        // in the loop's order (a loop over j indexed the vec4s per lane and ran ~2x slower).
        let w0 = W4[c]; let w1 = W4[c + 1u]; let w2 = W4[c + 2u]; let w3 = W4[c + 3u];
        if (t >= 3u) { acc = acc + vec4<f32>(w0.x, w1.x, w2.x, w3.x) * conv_x4(row - 3u, c4); }
        if (t >= 2u) { acc = acc + vec4<f32>(w0.y, w1.y, w2.y, w3.y) * conv_x4(row - 2u, c4); }
        if (t >= 1u) { acc = acc + vec4<f32>(w0.z, w1.z, w2.z, w3.z) * conv_x4(row - 1u, c4); }
        acc = acc + vec4<f32>(w0.w, w1.w, w2.w, w3.w) * conv_x4(row, c4);
    } else {
        for (var j = 0u; j < K; j = j + 1u) {
            if (t + j + 1u >= K) {
                let w = vec4<f32>(W[c * K + j], W[(c + 1u) * K + j], W[(c + 2u) * K + j], W[(c + 3u) * K + j]);
                acc = acc + w * conv_x4(row + j + 1u - K, c4);
            }
        }
    }
    if (P.silu != 0u) { acc = acc / (1.0 + exp(-acc)); }
    Y4[row * C4 + c4] = acc;
}

@group(0) @binding(7) var XT: texture_storage_2d<rgba32float, read>;
@group(0) @binding(8) var WT4: texture_storage_2d<rgba32float, read>;

// conv1d_causal4 for 4 taps with x (texel (c4, row)) and w (texel c = channel c's taps, row 0)
// in textures that device copies filled: llvmpipe loads a texel for all lanes at once and a
// storage buffer lane by lane. A tap before t = 0 reads a row of the same sequence that it then
// leaves out by a select, not a branch: llvmpipe runs a branch on t under a lane mask.
// Grid: (ceil(C / 4 / 64), B·L).
@compute @workgroup_size(64)
fn conv1d_causal4_tex(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let C4 = P.channels / 4u;
    let c4 = wid.x * 64u + lid;
    let row = wid.y;
    if (c4 >= C4) { return; }
    let t = row % P.len;
    let c = 4u * c4;
    let w0 = textureLoad(WT4, vec2<u32>(c, 0u)); let w1 = textureLoad(WT4, vec2<u32>(c + 1u, 0u));
    let w2 = textureLoad(WT4, vec2<u32>(c + 2u, 0u)); let w3 = textureLoad(WT4, vec2<u32>(c + 3u, 0u));
    let zero = vec4<f32>(0.0);
    var acc = zero;
    acc = acc + select(zero, vec4<f32>(w0.x, w1.x, w2.x, w3.x) * textureLoad(XT, vec2<u32>(c4, row - min(t, 3u))), t >= 3u);
    acc = acc + select(zero, vec4<f32>(w0.y, w1.y, w2.y, w3.y) * textureLoad(XT, vec2<u32>(c4, row - min(t, 2u))), t >= 2u);
    acc = acc + select(zero, vec4<f32>(w0.z, w1.z, w2.z, w3.z) * textureLoad(XT, vec2<u32>(c4, row - min(t, 1u))), t >= 1u);
    acc = acc + vec4<f32>(w0.w, w1.w, w2.w, w3.w) * textureLoad(XT, vec2<u32>(c4, row));
    if (P.silu != 0u) { acc = acc / (1.0 + exp(-acc)); }
    Y4[row * C4 + c4] = acc;
}
