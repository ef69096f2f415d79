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
    let t = (i / C) % L;
    let t0 = i - t * C; // (b·L + 0)·C + c
    var acc = 0.0;
    for (var j = 0u; j < K; j = j + 1u) {
        if (t + j + 1u >= K) {
            let tt = t + j + 1u - K;
            acc = acc + W[c * K + j] * X[t0 + tt * C];
        }
    }
    if (P.silu != 0u) { acc = acc / (1.0 + exp(-acc)); }
    Y[i] = acc;
}
