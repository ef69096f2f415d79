// Attention for CPU adapters that read storage textures (lavapipe), appended to
// attention.wgsl (its parameters, bias and masks). llvmpipe loads a storage
// buffer lane by lane with a branch per component, even where every lane
// reads the same address, but loads a texel for all 8 lanes of a subgroup at
// once. So the lowering first packs K and V (each segment) into rgba32float
// textures with pack_x (texel (kh·d/4 + t, b·L + j) = 4 head dims of key j),
// and this kernel reads them with addresses uniform across the subgroup: as
// attn_row4, one invocation per query with the online softmax in registers,
// but 8 queries a workgroup, so short query blocks (the action expert's 9
// tokens) waste at most 7 lanes. The head dims loop has the pipeline constant
// ATT_D4 as its trip count (see attn_row4).

@group(0) @binding(9) var KT1: texture_storage_2d<rgba32float, read>;
@group(0) @binding(10) var VT1: texture_storage_2d<rgba32float, read>;
@group(0) @binding(11) var KT2: texture_storage_2d<rgba32float, read>;
@group(0) @binding(12) var VT2: texture_storage_2d<rgba32float, read>;

// Texel t of key j's head kh for batch b, from the segment j falls in.
fn k_tex(b: u32, j: u32, c: i32) -> vec4<f32> {
    if (j < P.l1) { return textureLoad(KT1, vec2<i32>(c, i32(b * P.l1 + j))); }
    return textureLoad(KT2, vec2<i32>(c, i32(b * P.l2 + j - P.l1)));
}
fn v_tex(b: u32, j: u32, c: i32) -> vec4<f32> {
    if (j < P.l1) { return textureLoad(VT1, vec2<i32>(c, i32(b * P.l1 + j))); }
    return textureLoad(VT2, vec2<i32>(c, i32(b * P.l2 + j - P.l1)));
}

// Grid: (ceil(Lq / 8), B·H).
@compute @workgroup_size(8)
fn attn_tex4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let Lq = P.lq; let H = P.n_heads; let Hkv = P.n_kv_heads; let d = P.head_dim;
    let scale = P.scale;
    let Lt = P.l1 + P.l2;
    let d4 = ATT_D4;
    let h = wid.y % H;
    let b = wid.y / H;
    let i = min(wid.x * 8u + lid, Lq - 1u);
    let kh = h / (H / Hkv);
    let c0 = i32(kh * d4);
    let qo = (b * Lq + i) * H * d + h * d;
    var q: array<vec4<f32>, 64>;
    var acc: array<vec4<f32>, 64>;
    for (var t = 0u; t < d4; t = t + 1u) {
        let e = qo + 4u * t;
        q[t] = vec4<f32>(Q[e], Q[e + 1u], Q[e + 2u], Q[e + 3u]) * scale;
        acc[t] = vec4<f32>(0.0);
    }
    var m = NEG;
    var l = 0.0;
    for (var j = 0u; j < Lt; j = j + 1u) {
        var dot4 = vec4<f32>(0.0);
        for (var t = 0u; t < d4; t = t + 1u) { dot4 = dot4 + q[t] * k_tex(b, j, c0 + i32(t)); }
        let bj = bias(b, h, i, j);
        let visible = bj > NEG;
        let s = select(NEG, dot4.x + dot4.y + dot4.z + dot4.w + bj, visible);
        let mn = max(m, s);
        let corr = select(0.0, exp(m - mn), m > NEG);
        let p = select(0.0, exp(s - mn), visible);
        l = l * corr + p;
        for (var t = 0u; t < d4; t = t + 1u) { acc[t] = acc[t] * corr + p * v_tex(b, j, c0 + i32(t)); }
        m = mn;
    }
    let inv = select(0.0, 1.0 / l, l > 0.0);
    if (wid.x * 8u + lid < Lq) {
        for (var t = 0u; t < d4; t = t + 1u) {
            let e = qo + 4u * t;
            let o = acc[t] * inv;
            O[e] = o.x; O[e + 1u] = o.y; O[e + 2u] = o.z; O[e + 3u] = o.w;
        }
    }
}
