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
    // rope_rows4: log2 of the lanes per token row (a power of two up to 64).
    lanes_log2: u32,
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

// rope in vec4s, with no division per value by a uniform: a token row's vec4s along x
// (2^lanes_log2 lanes a row, a workgroup over 64 / lanes consecutive rows, as copy_rows4), the
// token rows along y, and the head of a vec4 from a division by the pipeline constant ROPE_D4
// (head_dim / 4), which compiles to a multiply (llvmpipe has no vector integer division: rope's
// three divisions per value by uniforms run lane by lane). The lowering takes it where
// head_dim, rot_offset, x_offset and x_stride are multiples of 4, so a vec4 never straddles a
// rotated span's edge, and interleaved, where a vec4 is two pairs, rot too; rotate-half, where a
// vec4's partner is a whole vec4 and its angles one vec4 of the tables, half_rot. Counted in
// vec4s: x_offset, x_stride.
override ROPE_D4: u32 = 16u;

@group(0) @binding(5) var<storage, read> X4: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> COS4: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read> SIN4: array<vec4<f32>>;
@group(0) @binding(8) var<storage, read_write> Y4: array<vec4<f32>>;

@compute @workgroup_size(64)
fn rope_rows4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let lanes = 1u << P.lanes_log2;
    let col = wid.x * lanes + (lid & (lanes - 1u)); // vec4 of the token row
    let tok = (wid.y << (6u - P.lanes_log2)) + (lid >> P.lanes_log2); // b * L + l
    let w4 = P.n_heads * ROPE_D4;
    if (col >= w4 || tok * w4 >= P.n >> 2u) { return; }
    let h = col / ROPE_D4;
    let v = col - h * ROPE_D4; // vec4 of the head
    let o = tok * w4 + col;
    let xi = P.x_offset + tok * P.x_stride + col;
    let x = X4[xi];
    let t = v << 2u;
    let off = P.rot_offset; let half = P.half_rot;
    if (t < off || t >= off + 2u * half) { Y4[o] = x; return; }
    let tt = t - off;
    var row = tok;
    // (A division only where a batch row past the first reads the shared tables.)
    if (P.batched == 0u && tok >= P.len) { row = tok % P.len; }
    if (P.interleaved != 0u) {
        // pairs tt/2 and tt/2 + 1: (x.x, x.y) and (x.z, x.w)
        let at = row * half + (tt >> 1u);
        let c = vec2<f32>(COS[at], COS[at + 1u]);
        let s = vec2<f32>(SIN[at], SIN[at + 1u]);
        Y4[o] = vec4<f32>(x.x * c.x - x.y * s.x, x.y * c.x + x.x * s.x, x.z * c.y - x.w * s.y, x.w * c.y + x.z * s.y);
        return;
    }
    let base = row * half; // a multiple of 4
    let first = tt < half;
    let pair = select(tt - half, tt, first);
    let c = COS4[(base + pair) >> 2u];
    let s = SIN4[(base + pair) >> 2u];
    let h4 = half >> 2u;
    if (first) { Y4[o] = x * c - X4[xi + h4] * s; } else { Y4[o] = x * c + X4[xi - h4] * s; }
}
