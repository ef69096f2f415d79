// Reading the engine's packed linear-weight layout ([K, ldw] u32 words: f32 one
// word per value, f16/bf16 two per word, low half first). Prepended to the
// families that read such weights; they declare `W: array<u32>` and set the
// override W_DTYPE (0 f32, 1 f16, 2 bf16).

override W_DTYPE: u32 = 0u;

// Weight values (k, c..c+4); c is a multiple of 4.
fn load_w4(k: u32, c: u32, ldw: u32) -> vec4<f32> {
    let e = k * ldw + c;
    if (W_DTYPE == 0u) {
        return vec4<f32>(bitcast<f32>(W[e]), bitcast<f32>(W[e + 1u]), bitcast<f32>(W[e + 2u]), bitcast<f32>(W[e + 3u]));
    }
    return unpack_h16x4(W[e >> 1u], W[(e >> 1u) + 1u], W_DTYPE);
}

fn load_w1(k: u32, c: u32, ldw: u32) -> f32 {
    let e = k * ldw + c;
    if (W_DTYPE == 0u) { return bitcast<f32>(W[e]); }
    return unpack_h16(W[e >> 1u], e & 1u, W_DTYPE);
}
