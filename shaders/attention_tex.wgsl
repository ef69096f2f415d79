// Attention for CPU adapters that read storage textures with subgroups of 8 or 16 (lavapipe),
// appended to attention.wgsl (its parameters, bias and masks). llvmpipe loads a storage buffer
// lane by lane with a branch per component, but loads a texel for all lanes of a subgroup at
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

// attn_tex_sg8 (generated: attention_tex_sg8.wgsl) scores a block of 8 or 16 keys at once: key
// j's score from its 4 partial sums `dot` (NEG past the visible end or where the bias hides it),
// and its weight against the running max mn.
fn key_score(dot: vec4<f32>, b: u32, h: u32, i: u32, j: u32, je: u32) -> f32 {
    if (j >= je) { return NEG; }
    let bj = bias(b, h, i, j);
    return select(NEG, dot.x + dot.y + dot.z + dot.w + bj, bj > NEG);
}

fn key_weight(s: f32, mn: f32) -> f32 { return select(0.0, exp(s - mn), s > NEG); }
