// Fused attention with online softmax (flash style: no Lq×Lk score matrix
// in memory). q [B, Lq, H·d]; keys/values in one or two segments read in
// place (joint attention), [B, L1, Hkv·d] and [B, L2, Hkv·d]; GQA maps head
// h to kv head h / (H / Hkv). Optional additive mask: full [B|1, Lq, Lt],
// per key [B, Lt], per head [B|1, H, Lq, Lt] (T5's relative position bias),
// or per head plus a key mask (KMASK [B, Lt]); causal: query i sees key j
// iff j ≤ i + Lt − Lq.

// `AttentionParams` in src/backend/wgpu/kernels/attention.rs.
struct AttentionParams {
    batch: u32,
    lq: u32,
    l1: u32,
    l2: u32,
    n_heads: u32,
    n_kv_heads: u32,
    head_dim: u32,
    scale: f32,
    causal: u32,
    // 0 none, 1 full, 2 keys, 3 head bias, 4 head bias + keys
    mask_kind: u32,
    mask_batched: u32,
    // Row r of q, k, v (segment 1), k2, v2 starts at offset + r·stride (a view read in place,
    // `views.rs`); 0 and the row's width for a plain operand. O is plain.
    q_offset: u32,
    q_stride: u32,
    k_offset: u32,
    k_stride: u32,
    v_offset: u32,
    v_stride: u32,
    k2_offset: u32,
    k2_stride: u32,
    v2_offset: u32,
    v2_stride: u32,
}

@group(0) @binding(0) var<uniform> P: AttentionParams;

@group(0) @binding(1) var<storage, read> Q: array<f32>;
@group(0) @binding(2) var<storage, read> K1: array<f32>;
@group(0) @binding(3) var<storage, read> V1: array<f32>;
@group(0) @binding(4) var<storage, read> K2: array<f32>;
@group(0) @binding(5) var<storage, read> V2: array<f32>;
@group(0) @binding(6) var<storage, read> MASK: array<f32>;
@group(0) @binding(7) var<storage, read_write> O: array<f32>;
@group(0) @binding(8) var<storage, read> KMASK: array<f32>;

const NEG: f32 = -3.0e38;

// A folded GLU (src/backend/wgpu/epilogue.rs: Qwen3.5's gated attention, o ⊙ sigmoid(gate)):
// 0 none, or 1 + the activation code applied to its `a`, read at the output's own index
// (binding 13). A pipeline constant, so that an attention without one compiles none of it.
override ATT_GLU: u32 = 0u;
@group(0) @binding(13) var<storage, read> AGLU: array<f32>;
fn out_at(e: u32, v: f32) -> f32 {
    if (ATT_GLU != 0u) { return act(ATT_GLU - 1u, AGLU[e]) * v; }
    return v;
}

// head_dim / 4 for attn_row4, fixed per pipeline: the loops over the head dims get a constant
// trip count, so the compiler unrolls them and keeps q and acc in registers (llvmpipe spills a
// private array indexed by a loop counter to memory and gathers from it per lane).
override ATT_D4: u32 = 64u;

// Index of key row j's (over both segments) kv head kh for batch b, in K1/K2 and in V1/V2.
fn k_off(b: u32, j: u32, kh: u32) -> u32 {
    if (j < P.l1) { return P.k_offset + (b * P.l1 + j) * P.k_stride + kh * P.head_dim; }
    return P.k2_offset + (b * P.l2 + (j - P.l1)) * P.k2_stride + kh * P.head_dim;
}
fn v_off(b: u32, j: u32, kh: u32) -> u32 {
    if (j < P.l1) { return P.v_offset + (b * P.l1 + j) * P.v_stride + kh * P.head_dim; }
    return P.v2_offset + (b * P.l2 + (j - P.l1)) * P.v2_stride + kh * P.head_dim;
}
fn k_at(b: u32, j: u32, e: u32) -> f32 {
    if (j < P.l1) { return K1[e]; }
    return K2[e];
}
fn v_at(b: u32, j: u32, e: u32) -> f32 {
    if (j < P.l1) { return V1[e]; }
    return V2[e];
}

// Row qo of Q and oo of O (query i of head h, batch b), and values 4t .. 4t + 3 of them.
fn q_off(b: u32, i: u32, h: u32) -> u32 { return P.q_offset + (b * P.lq + i) * P.q_stride + h * P.head_dim; }
fn o_off(b: u32, i: u32, h: u32) -> u32 { return (b * P.lq + i) * P.n_heads * P.head_dim + h * P.head_dim; }
fn q4(qo: u32, t: u32) -> vec4<f32> {
    let e = qo + 4u * t;
    return vec4<f32>(Q[e], Q[e + 1u], Q[e + 2u], Q[e + 3u]);
}
fn store_o4(oo: u32, t: u32, o: vec4<f32>) {
    let e = oo + 4u * t;
    O[e] = out_at(e, o.x); O[e + 1u] = out_at(e + 1u, o.y); O[e + 2u] = out_at(e + 2u, o.z); O[e + 3u] = out_at(e + 3u, o.w);
}

// The query an invocation of the per-query kernels takes: workgroup (x, y) holds `per`
// consecutive queries of (batch, head) y, with i clamped to the last query (the padding
// invocations compute it again and store nothing); kh its kv head, qo its row of Q, oo of O.
struct QueryAt { b: u32, h: u32, i: u32, kh: u32, qo: u32, oo: u32 }
fn query_at(wid: vec3<u32>, lid: u32, per: u32) -> QueryAt {
    let h = wid.y % P.n_heads;
    let b = wid.y / P.n_heads;
    let i = min(wid.x * per + lid, P.lq - 1u);
    return QueryAt(b, h, i, h / (P.n_heads / P.n_kv_heads), q_off(b, i, h), o_off(b, i, h));
}

// Additive bias of (query i, key j) for head h, NEG when the key is not visible.
fn bias(b: u32, h: u32, i: u32, j: u32) -> f32 {
    let Lq = P.lq; let Lt = P.l1 + P.l2;
    if (P.causal != 0u && j > i + Lt - Lq) { return NEG; }
    let mk = P.mask_kind;
    if (mk == 1u) {
        var mb = 0u;
        if (P.mask_batched != 0u) { mb = b; }
        return MASK[(mb * Lq + i) * Lt + j];
    }
    if (mk == 2u) { return MASK[b * Lt + j]; }
    if (mk >= 3u) {
        var mb = 0u;
        if (P.mask_batched != 0u) { mb = b; }
        var v = MASK[((mb * P.n_heads + h) * Lq + i) * Lt + j];
        if (mk == 4u) { v = v + KMASK[b * Lt + j]; }
        return v;
    }
    return 0.0;
}

// The keys a block of queries up to i_last can see: all of them, or with the causal mask those up
// to i_last's own position (every later key scores NEG for every query of the block, so the loop
// stops there; what it skips added exactly nothing).
fn key_end(i_last: u32) -> u32 {
    let Lt = P.l1 + P.l2;
    if (P.causal == 0u) { return Lt; }
    let e = i_last + 1u + Lt;
    if (e <= P.lq) { return 0u; }
    return min(Lt, e - P.lq);
}

// GPU variant: one workgroup of 64 per (batch, head, query). Each pass scores
// 64 keys (one per invocation), updates the running max and sum, and every
// invocation accumulates its slice of the output dims (d ≤ 256).
var<workgroup> QS: array<f32, 256>;
var<workgroup> PS: array<f32, 64>;

@compute @workgroup_size(64)
fn attn_wg(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32 /*SG_ARGS*/) {
    /*SG_INIT*/
    let Bn = P.batch; let Lq = P.lq; let H = P.n_heads; let Hkv = P.n_kv_heads; let d = P.head_dim;
    let scale = P.scale;
    let flat = flat_group(wid, nwg);
    if (flat >= Bn * H * Lq) { return; }
    let i = flat % Lq;
    let h = (flat / Lq) % H;
    let b = flat / (Lq * H);
    let kh = h / (H / Hkv);
    let qo = q_off(b, i, h);
    let oo = o_off(b, i, h);
    for (var t = lid; t < d; t = t + 64u) { QS[t] = Q[qo + t] * scale; }
    workgroupBarrier();
    var m = NEG;
    var l = 0.0;
    var acc = array<f32, 4>(0.0, 0.0, 0.0, 0.0);
    let je = key_end(i);
    for (var j0 = 0u; j0 < je; j0 = j0 + 64u) {
        let j = j0 + lid;
        var s = NEG;
        if (j < je) {
            let bj = bias(b, h, i, j);
            if (bj > NEG) {
                let ko = k_off(b, j, kh);
                var dot = 0.0;
                for (var t = 0u; t < d; t = t + 1u) { dot = dot + QS[t] * k_at(b, j, ko + t); }
                s = dot + bj;
            }
        }
        let mb = wg_max(s, lid);
        let mn = max(m, mb);
        var p = 0.0;
        if (s > NEG) { p = exp(s - mn); }
        var corr = 0.0;
        if (m > NEG) { corr = exp(m - mn); }
        PS[lid] = p;
        let ls = wg_sum(p, lid);
        l = l * corr + ls;
        for (var u = 0u; u < 4u; u = u + 1u) { acc[u] = acc[u] * corr; }
        let nj = min(64u, je - j0);
        for (var jj = 0u; jj < nj; jj = jj + 1u) {
            let pj = PS[jj];
            if (pj != 0.0) {
                let vo = v_off(b, j0 + jj, kh);
                for (var u = 0u; u < 4u; u = u + 1u) {
                    let t = lid + 64u * u;
                    if (t < d) { acc[u] = acc[u] + pj * v_at(b, j0 + jj, vo + t); }
                }
            }
        }
        m = mn;
        workgroupBarrier();
    }
    var inv = 0.0;
    if (l > 0.0) { inv = 1.0 / l; }
    for (var u = 0u; u < 4u; u = u + 1u) {
        let t = lid + 64u * u;
        if (t < d) { O[oo + t] = out_at(oo + t, acc[u] * inv); }
    }
}

// GPU variant, flash style for d ≤ 128 (d % 4 == 0): a workgroup of 64 invocations takes 64
// consecutive queries of one (batch, head), one query per invocation with its q and its output
// accumulator in registers. Keys and values go through workgroup memory ATT_BK rows at a time,
// loaded by the whole workgroup together, so each K/V row is read from global memory once per
// 64 queries (attn_wg reads it once per query). Invocations past the last query keep loading
// and reach every barrier; they only store nothing.
override ATT_BK: u32 = 32u;
var<workgroup> KT: array<vec4<f32>, 512>;
var<workgroup> VT: array<vec4<f32>, 512>;

@compute @workgroup_size(64)
fn attn_flash(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let Lq = P.lq; let H = P.n_heads; let Hkv = P.n_kv_heads; let d = P.head_dim;
    let d4 = ATT_D4;
    let bk = ATT_BK;
    let qa = query_at(wid, lid, 64u);
    let b = qa.b; let h = qa.h; let i = qa.i; let kh = qa.kh; let qo = qa.qo; let oo = qa.oo;
    var q: array<vec4<f32>, 32>;
    var acc: array<vec4<f32>, 32>;
    for (var t = 0u; t < d4; t = t + 1u) {
        q[t] = q4(qo, t) * P.scale;
        acc[t] = vec4<f32>(0.0);
    }
    var m = NEG;
    var l = 0.0;
    let je = key_end(min(wid.x * 64u + 63u, Lq - 1u));
    for (var j0 = 0u; j0 < je; j0 = j0 + bk) {
        // The tile: rows j0 .. j0 + bk of K and V (zeros past the keys this block sees).
        for (var f = lid; f < bk * d4; f = f + 64u) {
            let j = j0 + f / d4;
            var kv = vec4<f32>(0.0);
            var vv = vec4<f32>(0.0);
            if (j < je) {
                let e = k_off(b, j, kh) + 4u * (f % d4);
                let ev = v_off(b, j, kh) + 4u * (f % d4);
                kv = vec4<f32>(k_at(b, j, e), k_at(b, j, e + 1u), k_at(b, j, e + 2u), k_at(b, j, e + 3u));
                vv = vec4<f32>(v_at(b, j, ev), v_at(b, j, ev + 1u), v_at(b, j, ev + 2u), v_at(b, j, ev + 3u));
            }
            KT[f] = kv;
            VT[f] = vv;
        }
        workgroupBarrier();
        // Scores of the tile, its running max, then the probabilities against that max.
        let nk = min(bk, je - j0);
        var p: array<f32, 32>;
        var mt = m;
        for (var jj = 0u; jj < bk; jj = jj + 1u) {
            var s = NEG;
            if (jj < nk) {
                let bj = bias(b, h, i, j0 + jj);
                if (bj > NEG) {
                    var dot4 = vec4<f32>(0.0);
                    for (var t = 0u; t < d4; t = t + 1u) { dot4 = dot4 + q[t] * KT[jj * d4 + t]; }
                    s = dot4.x + dot4.y + dot4.z + dot4.w + bj;
                }
            }
            p[jj] = s;
            mt = max(mt, s);
        }
        let corr = select(0.0, exp(m - mt), m > NEG);
        l = l * corr;
        for (var t = 0u; t < d4; t = t + 1u) { acc[t] = acc[t] * corr; }
        for (var jj = 0u; jj < bk; jj = jj + 1u) {
            let pj = select(0.0, exp(p[jj] - mt), p[jj] > NEG);
            l = l + pj;
            for (var t = 0u; t < d4; t = t + 1u) { acc[t] = acc[t] + pj * VT[jj * d4 + t]; }
        }
        m = mt;
        workgroupBarrier();
    }
    let inv = select(0.0, 1.0 / l, l > 0.0);
    if (wid.x * 64u + lid < Lq) {
        for (var t = 0u; t < d4; t = t + 1u) { store_o4(oo, t, acc[t] * inv); }
    }
}

// CPU variant: one invocation per query, a workgroup = 64 consecutive queries
// of one (batch, head), the whole online softmax in registers, no workgroup
// memory or barriers. Key/value rows depend only on the workgroup, so their
// loads have uniform addresses (scalar load + broadcast on llvmpipe).
@compute @workgroup_size(64)
fn attn_row(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let Lq = P.lq; let H = P.n_heads; let Hkv = P.n_kv_heads; let d = P.head_dim;
    let scale = P.scale;
    let qa = query_at(wid, lid, 64u);
    let b = qa.b; let h = qa.h; let i = qa.i; let kh = qa.kh; let qo = qa.qo; let oo = qa.oo;
    var q: array<f32, 256>;
    var acc: array<f32, 256>;
    for (var t = 0u; t < d; t = t + 1u) { q[t] = Q[qo + t] * scale; acc[t] = 0.0; }
    var m = NEG;
    var l = 0.0;
    let je = key_end(min(wid.x * 64u + 63u, Lq - 1u));
    for (var j = 0u; j < je; j = j + 1u) {
        let ko = k_off(b, j, kh);
        let vo = v_off(b, j, kh);
        var dot = 0.0;
        for (var t = 0u; t < d; t = t + 1u) { dot = dot + q[t] * k_at(b, j, ko + t); }
        let bj = bias(b, h, i, j);
        let visible = bj > NEG;
        let s = select(NEG, dot + bj, visible);
        let mn = max(m, s);
        let corr = select(0.0, exp(m - mn), m > NEG);
        let p = select(0.0, exp(s - mn), visible);
        l = l * corr + p;
        for (var t = 0u; t < d; t = t + 1u) { acc[t] = acc[t] * corr + p * v_at(b, j, vo + t); }
        m = mn;
    }
    let inv = select(0.0, 1.0 / l, l > 0.0);
    if (wid.x * 64u + lid < Lq) {
        for (var t = 0u; t < d; t = t + 1u) { O[oo + t] = out_at(oo + t, acc[t] * inv); }
    }
}

// CPU variant for d % 4 == 0: as attn_row with the head dims in vec4s, so each
// key costs d/2 loop iterations instead of 2d. (gallivm ends every loop of a
// shader once 65535 iterations have run in total, so the lowering picks the
// variant whose count fits: see kernels/attention.rs.)
@compute @workgroup_size(64)
fn attn_row4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let Lq = P.lq; let H = P.n_heads; let Hkv = P.n_kv_heads; let d = P.head_dim;
    let scale = P.scale;
    let d4 = ATT_D4;
    let qa = query_at(wid, lid, 64u);
    let b = qa.b; let h = qa.h; let i = qa.i; let kh = qa.kh; let qo = qa.qo; let oo = qa.oo;
    var q: array<vec4<f32>, 64>;
    var acc: array<vec4<f32>, 64>;
    for (var t = 0u; t < d4; t = t + 1u) {
        q[t] = q4(qo, t) * scale;
        acc[t] = vec4<f32>(0.0);
    }
    var m = NEG;
    var l = 0.0;
    let je = key_end(min(wid.x * 64u + 63u, Lq - 1u));
    for (var j = 0u; j < je; j = j + 1u) {
        let ko = k_off(b, j, kh);
        let vo = v_off(b, j, kh);
        var dot4 = vec4<f32>(0.0);
        for (var t = 0u; t < d4; t = t + 1u) {
            let e = ko + 4u * t;
            dot4 = dot4 + q[t] * vec4<f32>(k_at(b, j, e), k_at(b, j, e + 1u), k_at(b, j, e + 2u), k_at(b, j, e + 3u));
        }
        let bj = bias(b, h, i, j);
        let visible = bj > NEG;
        let s = select(NEG, dot4.x + dot4.y + dot4.z + dot4.w + bj, visible);
        let mn = max(m, s);
        let corr = select(0.0, exp(m - mn), m > NEG);
        let p = select(0.0, exp(s - mn), visible);
        l = l * corr + p;
        for (var t = 0u; t < d4; t = t + 1u) {
            let e = vo + 4u * t;
            acc[t] = acc[t] * corr + p * vec4<f32>(v_at(b, j, e), v_at(b, j, e + 1u), v_at(b, j, e + 2u), v_at(b, j, e + 3u));
        }
        m = mn;
    }
    let inv = select(0.0, 1.0 / l, l > 0.0);
    if (wid.x * 64u + lid < Lq) {
        for (var t = 0u; t < d4; t = t + 1u) { store_o4(oo, t, acc[t] * inv); }
    }
}
