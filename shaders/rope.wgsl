// Rotary position embedding: x [B, L, H·d]; cos/sin [B|1, L, rot/2] hold one
// angle per (token, pair). Pairs are (i, i + rot/2) ("rotate half") or
// (2i, 2i + 1) (interleaved), inside [rot_offset, rot_offset + rot) of each
// head; other dims pass through. The angle tables are built on the host.

// `RopeParams` in src/backend/wgpu/kernels/rope.rs; flags are 0 or 1.
struct RopeParams {
    n: u32,
    len: u32,
    n_heads: u32,
    head_dim: u32,
    rot_offset: u32,
    // rot / 2
    half_rot: u32,
    interleaved: u32,
    // cos/sin per batch row ([B, L, rot/2]) rather than shared ([1, L, rot/2])
    batched: u32,
    // Token row r of x starts at x_offset + r·x_stride (a view read in place); 0 and H·d for a
    // plain x. y is plain.
    x_offset: u32,
    x_stride: u32,
}

@group(0) @binding(0) var<uniform> P: RopeParams;

@group(0) @binding(1) var<storage, read> X: array<f32>;
@group(0) @binding(2) var<storage, read> COS: array<f32>;
@group(0) @binding(3) var<storage, read> SIN: array<f32>;
@group(0) @binding(4) var<storage, read_write> Y: array<f32>;

@compute @workgroup_size(256)
fn rope(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let e = flat_group(wid, nwg) * 256u + lid;
    if (e >= P.n) { return; }
    let L = P.len; let H = P.n_heads; let d = P.head_dim;
    let off = P.rot_offset; let half = P.half_rot;
    let t = e % d;
    let tok = e / (H * d); // b * L + l
    // x's index of e (its partner lies in the same token row, as far from it in x as in y).
    let xe = P.x_offset + tok * P.x_stride + (e - tok * H * d);
    let x = X[xe];
    if (t < off || t >= off + 2u * half) { Y[e] = x; return; }
    let tt = t - off;
    var pair: u32;
    var partner: u32;
    var first: bool;
    if (P.interleaved != 0u) {
        pair = tt / 2u;
        first = (tt % 2u) == 0u;
        if (first) { partner = e + 1u; } else { partner = e - 1u; }
    } else {
        first = tt < half;
        if (first) { pair = tt; partner = e + half; } else { pair = tt - half; partner = e - half; }
    }
    var row = tok;
    if (P.batched == 0u) { row = tok % L; }
    let c = COS[row * half + pair];
    let s = SIN[row * half + pair];
    let xp = X[xe + partner - e];
    if (first) { Y[e] = x * c - xp * s; } else { Y[e] = x * c + xp * s; }
}
