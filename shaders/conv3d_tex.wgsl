// Conv3d on CPU adapters as implicit GEMM on the texture linears (appended to
// conv3d.wgsl: its parameters, pixel and tap helpers). llvmpipe loads a storage
// buffer lane by lane, so conv_rb spends its time loading x and the weights per
// output channel group; instead conv_im2col gathers each (output pixel, k)
// value once into an rgba32float texture laid out as pack_x's x texture
// (texel (t, r) = k = 4t .. 4t + 3 of output pixel m0 + r, k = ci·T + tap: the
// checkpoint order of the weight's rows), and the linear_tex kernels multiply
// it with the weight textures, writing output pixels from row0 = m0. Large
// outputs go in chunks of rows through one texture.

@group(0) @binding(8) var XO: texture_storage_2d<rgba32float, write>;

// Grid: (ceil(k4p / 64), rows of the texture); zeros past K, past the last
// pixel, and for taps that fall on spatial padding.
@compute @workgroup_size(64)
fn conv_im2col(@builtin(global_invocation_id) gid: vec3<u32>) {
    let t = gid.x; let r = gid.y;
    if (t >= P.k4p) { return; }
    let T = P.taps;
    let K = P.cin * T;
    let m = P.m0 + r;
    var v = vec4<f32>(0.0);
    if (m < P.m) {
        let p = pixel(m);
        for (var j = 0u; j < 4u; j = j + 1u) {
            let k = 4u * t + j;
            if (k < K) {
                let base = tap_base(p, tap3(k % T));
                if (base >= 0) { v[j] = X[u32(base) + k / T]; }
            }
        }
    }
    textureStore(XO, vec2<i32>(i32(t), i32(r)), v);
}
