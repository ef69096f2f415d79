// Conv3d on CPU adapters as implicit GEMM on the texture linears (appended to
// conv3d.wgsl: its parameters). llvmpipe loads a storage buffer
// lane by lane, so conv_rb spends its time loading x and the weights per
// output channel group; instead conv_im2col gathers each (output pixel, k)
// value once into an rgba32float texture laid out as pack_x's x texture
// (texel (t, r) = k = 4t .. 4t + 3 of output pixel m0 + r), and the
// linear_tex kernels multiply it with the weight textures, writing output
// pixels from row0 = m0. k runs tap-major (k = tap·Cin + ci; the weight
// textures of a conv kernel are uploaded in that order), so with Cin % 4 == 0
// a texel is 4 channels of one input pixel: one vec4 load. The divisors (Cin,
// kh, kw, Ho, Wo) are pipeline constants, so the compiler divides by
// multiplying (CPUs have no vector integer division). Large outputs go in
// chunks of rows through one texture.

override IC_CIN: u32 = 4u;
override IC_KH: u32 = 3u;
override IC_KW: u32 = 3u;
override IC_HO: u32 = 1u;
override IC_WO: u32 = 1u;

@group(0) @binding(8) var XO: texture_storage_2d<rgba32float, write>;
// X again, as vec4s.
@group(0) @binding(9) var<storage, read> X4: array<vec4<f32>>;

// The input pixel (frame, row, column) that output pixel m reads at tap, the frame clamped
// (replicate padding); w = 0 where the row or column falls on zero padding.
fn im2col_src(m: u32, tap: u32) -> vec4<i32> {
    let p = vec3<u32>(m / (IC_HO * IC_WO), (m / IC_WO) % IC_HO, m % IC_WO);
    let d = vec3<u32>(tap / (IC_KH * IC_KW), (tap / IC_KW) % IC_KH, tap % IC_KW);
    let f = clamp(i32(p.x * P.stride_t + d.x) - i32(P.pad_t), 0, i32(P.f) - 1);
    let y = i32(p.y * P.stride_h + d.y) - i32(P.pad_h);
    let x = i32(p.z * P.stride_w + d.z) - i32(P.pad_w);
    return vec4<i32>(f, y, x, select(0, 1, y >= 0 && y < i32(P.h) && x >= 0 && x < i32(P.w)));
}

// Element index of channel 0 of that input pixel, or -1.
fn im2col_base(m: u32, tap: u32) -> i32 {
    let s = im2col_src(m, tap);
    if (s.w == 0) { return -1; }
    return ((s.x * i32(P.h) + s.y) * i32(P.w) + s.z) * i32(IC_CIN);
}

// Grid: (ceil(k4p / 64), rows of the texture); zeros past K, past the last
// pixel, and for taps that fall on spatial padding.
@compute @workgroup_size(64)
fn conv_im2col(@builtin(global_invocation_id) gid: vec3<u32>) {
    let t = gid.x; let r = gid.y;
    if (t >= P.k4p) { return; }
    let K = IC_CIN * P.taps;
    let m = P.m0 + r;
    var v = vec4<f32>(0.0);
    if (m < P.m && 4u * t < K) {
        if (IC_CIN % 4u == 0u) {
            let k = 4u * t;
            let base = im2col_base(m, k / IC_CIN);
            if (base >= 0) { v = X4[(u32(base) + k % IC_CIN) / 4u]; }
        } else {
            for (var j = 0u; j < 4u; j = j + 1u) {
                let k = 4u * t + j;
                if (k < K) {
                    let base = im2col_base(m, k / IC_CIN);
                    if (base >= 0) { v[j] = X[u32(base) + k % IC_CIN]; }
                }
            }
        }
    }
    textureStore(XO, vec2<i32>(i32(t), i32(r)), v);
}

// conv_im2col with x itself read from a texture (Cin % 4 == 0): pack_x lays x
// [F, H, W, Cin] out as texel (xw·Cin/4 + c/4, f·H + y) once per conv, so the
// 27 reads of each input value (one per tap) are texel loads instead of
// lane-by-lane buffer loads.
@group(0) @binding(10) var XIN: texture_storage_2d<rgba32float, read>;

@compute @workgroup_size(64)
fn conv_im2col_tex(@builtin(global_invocation_id) gid: vec3<u32>) {
    let t = gid.x; let r = gid.y;
    if (t >= P.k4p) { return; }
    let K = IC_CIN * P.taps;
    let m = P.m0 + r;
    var v = vec4<f32>(0.0);
    if (m < P.m && 4u * t < K) {
        let k = 4u * t;
        let src = im2col_src(m, k / IC_CIN);
        if (src.w != 0) {
            let c4 = i32((k % IC_CIN) / 4u);
            v = textureLoad(XIN, vec2<i32>(src.z * i32(IC_CIN / 4u) + c4, src.x * i32(P.h) + src.y));
        }
    }
    textureStore(XO, vec2<i32>(i32(t), i32(r)), v);
}
