// The sequential delta rule for CPU adapters that read storage textures
// (appended to deltanet.wgsl). gdr_seq4's lanes all read the same q and k of
// a token, and llvmpipe loads a storage buffer lane by lane even at a uniform
// address but a texel for the whole subgroup at once: so the lowering packs
// QKV [B·L, C] with pack_x into an rgba32float texture (texel (c, b·L + t) =
// QKV values 4c .. 4c + 3 of token t), and this kernel reads q and k from it.
// Otherwise gdr_seq4 (GDR_DK4, the state column in registers).

@group(0) @binding(9) var QKT: texture_storage_2d<rgba32float, read>;

@compute @workgroup_size(64)
fn gdr_tex4(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let flat = gid.x + gid.y * nwg.x * 64u;
    if (flat >= P.batch * P.n_v_heads * P.v_dim) { return; }
    let ln = seq_lane(flat);
    let L = P.len; let nk = P.n_k_heads; let nv = P.n_v_heads; let dk = P.k_dim; let dv = P.v_dim;
    let j = ln.j; let h = ln.h; let bi = ln.bi; let kh = ln.kh; let C = ln.C;
    let d4 = GDR_DK4;
    let vo = 2u * nk * dk + h * dv + j;
    let q4 = i32(kh * d4);
    let k4 = i32(nk * d4 + kh * d4);
    let qscale = 1.0 / sqrt(f32(dk));
    var s: array<vec4<f32>, 64>;
    let st = state_at(bi, h, j);
    for (var e = 0u; e < d4; e = e + 1u) { s[e] = state4_load(st, e); }
    for (var t = P.t0; t < P.t1; t = t + 1u) {
        let bt = bi * L + t;
        let row = i32(bt);
        let beta = gate_beta(bt, h);
        let decay = exp(gate_g(bt, h));
        var sq = vec4<f32>(0.0);
        var sk = vec4<f32>(0.0);
        var ks = vec4<f32>(0.0);
        for (var e = 0u; e < d4; e = e + 1u) {
            let qv = textureLoad(QKT, vec2<i32>(q4 + i32(e), row));
            let kv = textureLoad(QKT, vec2<i32>(k4 + i32(e), row));
            sq = sq + qv * qv;
            sk = sk + kv * kv;
            s[e] = s[e] * decay;
            ks = ks + s[e] * kv;
        }
        let rq = qscale / sqrt(sq.x + sq.y + sq.z + sq.w + 1e-6);
        let rk = 1.0 / sqrt(sk.x + sk.y + sk.z + sk.w + 1e-6);
        let delta = beta * (QKV[bt * C + vo] - (ks.x + ks.y + ks.z + ks.w) * rk);
        var o = vec4<f32>(0.0);
        for (var e = 0u; e < d4; e = e + 1u) {
            s[e] = s[e] + textureLoad(QKT, vec2<i32>(k4 + i32(e), row)) * (rk * delta);
            o = o + s[e] * textureLoad(QKT, vec2<i32>(q4 + i32(e), row));
        }
        O[bt * nv * dv + h * dv + j] = (o.x + o.y + o.z + o.w) * rq;
    }
    if (P.t1 < L) {
        for (var e = 0u; e < d4; e = e + 1u) { state4_store(st, e, s[e]); }
    }
}
