// Shared by every kernel family. Each dispatch's parameters are one struct in
// a uniform block at binding 0, declared by its family's file next to the
// entries that read it and mirrored by a Rust struct (src/backend/wgpu/kernels/).

// Workgroup index over a 2-D grid (grids over 65,535 groups fold into y).
fn flat_group(wid: vec3<u32>, nwg: vec3<u32>) -> u32 { return wid.x + wid.y * nwg.x; }

// 16-bit weight halves packed two to a u32 word, low half first.
fn bf16_lo(w: u32) -> f32 { return bitcast<f32>(w << 16u); }
fn bf16_hi(w: u32) -> f32 { return bitcast<f32>(w & 0xffff0000u); }

// Four 16-bit weights (f16 when dt == 1u, else bf16) from two packed words,
// low half first: the linear and conv3d kernels' unpack.
fn unpack_h16x4(w0: u32, w1: u32, dt: u32) -> vec4<f32> {
    if (dt == 1u) { return vec4<f32>(unpack2x16float(w0), unpack2x16float(w1)); }
    return vec4<f32>(bf16_lo(w0), bf16_hi(w0), bf16_lo(w1), bf16_hi(w1));
}

// The 16-bit weight in half `odd` (0 low, 1 high) of w, as unpack_h16x4.
fn unpack_h16(w: u32, odd: u32, dt: u32) -> f32 {
    if (dt == 1u) { return unpack2x16float(w)[odd]; }
    if (odd == 0u) { return bf16_lo(w); }
    return bf16_hi(w);
}
