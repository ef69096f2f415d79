// Conv3d on CPU adapters as implicit GEMM on the texture linears (appended to
// conv3d.wgsl: its parameters and tap_base). llvmpipe loads a storage buffer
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

// Element index of channel 0 of the input pixel that output pixel m reads at tap, or -1.
fn im2col_base(m: u32, tap: u32) -> i32 {
    let p = vec3<u32>(m / (IC_HO * IC_WO), (m / IC_WO) % IC_HO, m % IC_WO);
    let d = vec3<u32>(tap / (IC_KH * IC_KW), (tap / IC_KW) % IC_KH, tap % IC_KW);
    return tap_base(p, d);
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
