// Attention for CPU adapters that read storage textures with subgroups of 8 (lavapipe),
// appended to attention.wgsl (its parameters, bias and masks). llvmpipe loads a storage buffer
// lane by lane with a branch per component, but loads a texel for all 8 lanes of a subgroup at
// once. So the lowering first packs K and V (each segment) into rgba32float textures with
// pack_x (texel (kh·d/4 + t, b·L + j) = 4 head dims of key j), and attn_tex_sg8 reads them.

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

// One invocation per query with the online softmax in registers (as attn_row4), 8 queries a
// workgroup that is one subgroup of exactly 8, so short query blocks (the action expert's 9
// tokens) waste at most 7 lanes. A texel load costs llvmpipe about as much for 8 different
// texels as for one shared by all lanes, so each K/V texel is loaded once per 8 keys: lane l
// loads the texel of key j0 + l and every lane takes the 8 keys' texels from it with
// subgroupBroadcast. Each lane scores its query against the 8 keys, then folds them into the
// online softmax at once (one rescale per 8 keys; 1.2-1.9x the one-key-a-step kernel this
// replaced, benches/kernels.rs attention cases). Keys past the visible end score NEG; their
// lanes load a clamped, valid row. The head dims loop has the pipeline constant ATT_D4 as its
// trip count (see attn_row4).
fn score8(dot: vec4<f32>, b: u32, h: u32, i: u32, j: u32, je: u32) -> f32 {
    if (j >= je) { return NEG; }
    let bj = bias(b, h, i, j);
    return select(NEG, dot.x + dot.y + dot.z + dot.w + bj, bj > NEG);
}

fn p8(s: f32, mn: f32) -> f32 { return select(0.0, exp(s - mn), s > NEG); }

// Grid: (ceil(Lq / 8), B·H).
@compute @workgroup_size(8)
fn attn_tex_sg8(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let Lq = P.lq; let H = P.n_heads; let Hkv = P.n_kv_heads; let d = P.head_dim;
    let scale = P.scale;
    let Lt = P.l1 + P.l2;
    let d4 = ATT_D4;
    let qa = query_at(wid, lid, 8u);
    let b = qa.b; let h = qa.h; let i = qa.i; let kh = qa.kh; let qo = qa.qo;
    let c0 = i32(kh * d4);
    var q: array<vec4<f32>, 64>;
    var acc: array<vec4<f32>, 64>;
    for (var t = 0u; t < d4; t = t + 1u) {
        q[t] = q4(qo, t) * scale;
        acc[t] = vec4<f32>(0.0);
    }
    var m = NEG;
    var l = 0.0;
    let je = key_end(min(wid.x * 8u + 7u, Lq - 1u));
    for (var j0 = 0u; j0 < je; j0 = j0 + 8u) {
        let jl = min(j0 + lid, Lt - 1u);
        var d0 = vec4<f32>(0.0); var d1 = vec4<f32>(0.0); var d2 = vec4<f32>(0.0); var d3 = vec4<f32>(0.0);
        var d5 = vec4<f32>(0.0); var d4v = vec4<f32>(0.0); var d6 = vec4<f32>(0.0); var d7 = vec4<f32>(0.0);
        for (var t = 0u; t < d4; t = t + 1u) {
            let kt = k_tex(b, jl, c0 + i32(t));
            let qt = q[t];
            d0 = d0 + qt * subgroupBroadcast(kt, 0u);
            d1 = d1 + qt * subgroupBroadcast(kt, 1u);
            d2 = d2 + qt * subgroupBroadcast(kt, 2u);
            d3 = d3 + qt * subgroupBroadcast(kt, 3u);
            d4v = d4v + qt * subgroupBroadcast(kt, 4u);
            d5 = d5 + qt * subgroupBroadcast(kt, 5u);
            d6 = d6 + qt * subgroupBroadcast(kt, 6u);
            d7 = d7 + qt * subgroupBroadcast(kt, 7u);
        }
        let s0 = score8(d0, b, h, i, j0, je);
        let s1 = score8(d1, b, h, i, j0 + 1u, je);
        let s2 = score8(d2, b, h, i, j0 + 2u, je);
        let s3 = score8(d3, b, h, i, j0 + 3u, je);
        let s4 = score8(d4v, b, h, i, j0 + 4u, je);
        let s5 = score8(d5, b, h, i, j0 + 5u, je);
        let s6 = score8(d6, b, h, i, j0 + 6u, je);
        let s7 = score8(d7, b, h, i, j0 + 7u, je);
        let mn = max(m, max(max(max(s0, s1), max(s2, s3)), max(max(s4, s5), max(s6, s7))));
        let corr = select(0.0, exp(m - mn), m > NEG);
        let p0 = p8(s0, mn); let p1 = p8(s1, mn); let p2 = p8(s2, mn); let p3 = p8(s3, mn);
        let p4 = p8(s4, mn); let p5 = p8(s5, mn); let p6 = p8(s6, mn); let p7 = p8(s7, mn);
        l = l * corr + (((p0 + p1) + (p2 + p3)) + ((p4 + p5) + (p6 + p7)));
        for (var t = 0u; t < d4; t = t + 1u) {
            let vt = v_tex(b, jl, c0 + i32(t));
            var a = acc[t] * corr;
            a = a + p0 * subgroupBroadcast(vt, 0u);
            a = a + p1 * subgroupBroadcast(vt, 1u);
            a = a + p2 * subgroupBroadcast(vt, 2u);
            a = a + p3 * subgroupBroadcast(vt, 3u);
            a = a + p4 * subgroupBroadcast(vt, 4u);
            a = a + p5 * subgroupBroadcast(vt, 5u);
            a = a + p6 * subgroupBroadcast(vt, 6u);
            a = a + p7 * subgroupBroadcast(vt, 7u);
            acc[t] = a;
        }
        m = mn;
    }
    let inv = select(0.0, 1.0 / l, l > 0.0);
    if (wid.x * 8u + lid < Lq) {
        for (var t = 0u; t < d4; t = t + 1u) { store_o4(qo, t, acc[t] * inv); }
    }
}
