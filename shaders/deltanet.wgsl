// Gated delta rule (Qwen3.5 Gated DeltaNet core) with its input preparation
// fused: L2-normalized q, k (x·rsqrt(Σx² + 1e-6)), q·dk^−½, β = sigmoid(b),
// g = −exp(A_log)·softplus(a + dt_bias), all in f32. Value head h reads key head
// h / (nv / nk). Per head, S₀ = 0 ∈ R^{dk×dv}:
//   S ← e^g S;  δ = β(v − Sᵀk);  S ← S + k δᵀ;  o = Sᵀq.
//
// qkv [B, L, C] with C = 2·nk·dk + nv·dv (flat [q | k | v], head-major),
// a, b [B, L, nv], A_log, dt_bias [nv], o [B, L, nv·dv]
// (B, L, nk, nv, dk, dv: `GatedDeltaParams`).
//
// `gdr_chunk` (GPUs): the chunked WY form, chunk 64. One workgroup of 256 per
// (batch, value head, tile of DVT value columns); the columns of S evolve
// independently, so a tile carries its own [dk × DVT] slice of the state in
// workgroup memory. Per chunk of n ≤ 64 tokens, with γ = cumsum g,
// A_il = β_i (k_i·k_l) e^{γ_i − γ_l} (l < i) and Γ_il = e^{γ_i − γ_l} (l ≤ i):
//   R  = β ⊙ (V − e^γ ⊙ (K S))            (= U − W S of the WY form)
//   V' = (I + A)⁻¹ R                      (forward substitution, per column)
//   O  = e^γ ⊙ (Q S) + ((Q Kᵀ) ⊙ Γ) V'
//   S  = e^{γ_n} S + (K ⊙ e^{γ_n − γ})ᵀ V'
// A partial last chunk just has n < 64 (the same as zero padding: later tokens
// never reach earlier outputs). Workgroup memory: 3872 f32 (15.5 KB ≤ 16 KB),
// so it fits every adapter; dk ≤ 128 (larger dk uses `gdr_seq`).
//
// `gdr_seq` (CPU adapters; no workgroup memory, no barriers): one invocation per
// (batch, value head, value column), the token-by-token recurrence with the
// state column in registers (dk ≤ 256).
//
// Both run the tokens [t0, t1) of each row. Where one dispatch would exceed the
// driver's loop budget the lowering splits the sequence into several dispatches
// that carry the state in STATE [B, nv, dv, dk] (value column-major, dk
// contiguous): a dispatch with t0 > 0 starts from it, one with t1 < len leaves
// its state there. A single dispatch (t0 = 0, t1 = len) touches neither.

// `GatedDeltaParams` in src/backend/wgpu/kernels/deltanet.rs.
struct GatedDeltaParams {
    batch: u32,
    len: u32,
    n_k_heads: u32,
    n_v_heads: u32,
    k_dim: u32,
    v_dim: u32,
    t0: u32,
    t1: u32,
    // Token bt's a and b rows start at a_offset + bt·a_stride and b_offset + bt·b_stride: views
    // read in place (Qwen3.5's a and b, sliced out of the Gated DeltaNet's one input
    // projection), else 0 and n_v_heads.
    a_offset: u32,
    a_stride: u32,
    b_offset: u32,
    b_stride: u32,
}

@group(0) @binding(0) var<uniform> P: GatedDeltaParams;
@group(0) @binding(1) var<storage, read> QKV: array<f32>;
@group(0) @binding(2) var<storage, read> GA: array<f32>;
@group(0) @binding(3) var<storage, read> GB: array<f32>;
@group(0) @binding(4) var<storage, read> ALOG: array<f32>;
@group(0) @binding(5) var<storage, read> DTB: array<f32>;
@group(0) @binding(6) var<storage, read_write> O: array<f32>;
@group(0) @binding(7) var<storage, read_write> STATE: array<f32>;

// Where value column j of head h in batch row bi keeps its state in STATE.
fn state_at(bi: u32, h: u32, j: u32) -> u32 { return ((bi * P.n_v_heads + h) * P.v_dim + j) * P.k_dim; }

fn softplus(x: f32) -> f32 {
    if (x > 20.0) { return x; }
    // log(1 + e^x) loses e^x below ~1e-7; there e^x itself is exact to f32.
    if (x < -15.0) { return exp(x); }
    return log(1.0 + exp(x));
}

fn sigmoid(x: f32) -> f32 { return 1.0 / (1.0 + exp(-x)); }

// Decay log g and β of (batch-row token `bt`, value head h).
fn gate_g(bt: u32, h: u32) -> f32 {
    return -exp(ALOG[h]) * softplus(GA[P.a_offset + bt * P.a_stride + h] + DTB[h]);
}
fn gate_beta(bt: u32, h: u32) -> f32 { return sigmoid(GB[P.b_offset + bt * P.b_stride + h]); }

// ---- chunked WY form -----------------------------------------------------------
const CH: u32 = 64u;
const DVT: u32 = 8u;
const MAXDK: u32 = 128u;
var<workgroup> S: array<f32, 1024>;    // [MAXDK][DVT] state slice
var<workgroup> VN: array<f32, 512>;    // [CH][DVT]: R, then V'
var<workgroup> TRI: array<f32, 2080>;  // packed lower triangle (i, l ≤ i) at i(i+1)/2 + l: A, then QKᵀ⊙Γ
var<workgroup> GAM: array<f32, 64>;    // g, then γ = cumsum g
var<workgroup> BET: array<f32, 64>;
var<workgroup> RQ: array<f32, 64>;     // 1/‖q‖ · dk^−½
var<workgroup> RK: array<f32, 64>;     // 1/‖k‖

fn tri(i: u32, l: u32) -> u32 { return i * (i + 1u) / 2u + l; }

@compute @workgroup_size(256)
fn gdr_chunk(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let Bn = P.batch; let L = P.len; let nk = P.n_k_heads; let nv = P.n_v_heads; let dk = P.k_dim; let dv = P.v_dim;
    let tiles = (dv + DVT - 1u) / DVT;
    let flat = flat_group(wid, nwg);
    if (flat >= Bn * nv * tiles) { return; }
    let tile = flat % tiles;
    let h = (flat / tiles) % nv;
    let bi = flat / (tiles * nv);
    let kh = h / (nv / nk);
    let C = 2u * nk * dk + nv * dv;
    let qo = kh * dk;
    let ko = nk * dk + kh * dk;
    let vo = 2u * nk * dk + h * dv + tile * DVT;
    let jn = min(DVT, dv - tile * DVT); // columns in this tile
    let qscale = 1.0 / sqrt(f32(dk));

    for (var p = lid; p < MAXDK * DVT; p = p + 256u) {
        let d = p / DVT;
        let j = p % DVT;
        var v = 0.0;
        if (P.t0 > 0u && d < dk && j < jn) { v = STATE[state_at(bi, h, tile * DVT + j) + d]; }
        S[p] = v;
    }
    workgroupBarrier();

    for (var c0 = P.t0; c0 < P.t1; c0 = c0 + CH) {
        let n = min(CH, P.t1 - c0);
        let row0 = bi * L + c0; // batch-row token index of the chunk's first token
        // 1. per-token norms and gates.
        if (lid < n) {
            let r = (row0 + lid) * C;
            var sq = 0.0;
            var sk = 0.0;
            for (var d = 0u; d < dk; d = d + 1u) {
                let qv = QKV[r + qo + d];
                let kv = QKV[r + ko + d];
                sq = sq + qv * qv;
                sk = sk + kv * kv;
            }
            RQ[lid] = qscale / sqrt(sq + 1e-6);
            RK[lid] = 1.0 / sqrt(sk + 1e-6);
            BET[lid] = gate_beta(row0 + lid, h);
            GAM[lid] = gate_g(row0 + lid, h);
        }
        workgroupBarrier();
        // 2. γ = cumsum g (sequential, like torch's cumsum).
        if (lid == 0u) {
            var acc = 0.0;
            for (var i = 0u; i < n; i = i + 1u) { acc = acc + GAM[i]; GAM[i] = acc; }
        }
        workgroupBarrier();
        // 3. A (strict lower) and R = β ⊙ (V − e^γ ⊙ (K S)).
        for (var p = lid; p < n * n; p = p + 256u) {
            let i = p / n;
            let l = p % n;
            if (l < i) {
                let ri = (row0 + i) * C + ko;
                let rl = (row0 + l) * C + ko;
                var dot = 0.0;
                for (var d = 0u; d < dk; d = d + 1u) { dot = dot + QKV[ri + d] * QKV[rl + d]; }
                TRI[tri(i, l)] = BET[i] * dot * RK[i] * RK[l] * exp(GAM[i] - GAM[l]);
            }
        }
        for (var p = lid; p < n * DVT; p = p + 256u) {
            let i = p / DVT;
            let j = p % DVT;
            if (j < jn) {
                let ri = (row0 + i) * C;
                var ks = 0.0;
                for (var d = 0u; d < dk; d = d + 1u) { ks = ks + QKV[ri + ko + d] * S[d * DVT + j]; }
                VN[i * DVT + j] = BET[i] * (QKV[ri + vo + j] - exp(GAM[i]) * RK[i] * ks);
            }
        }
        workgroupBarrier();
        // 4. V' = (I + A)⁻¹ R by forward substitution, one column per invocation.
        if (lid < jn) {
            for (var i = 1u; i < n; i = i + 1u) {
                var acc = VN[i * DVT + lid];
                for (var l = 0u; l < i; l = l + 1u) { acc = acc - TRI[tri(i, l)] * VN[l * DVT + lid]; }
                VN[i * DVT + lid] = acc;
            }
        }
        workgroupBarrier();
        // 5. QKᵀ ⊙ Γ (lower, diagonal included) over A.
        for (var p = lid; p < n * n; p = p + 256u) {
            let i = p / n;
            let l = p % n;
            if (l <= i) {
                let ri = (row0 + i) * C + qo;
                let rl = (row0 + l) * C + ko;
                var dot = 0.0;
                for (var d = 0u; d < dk; d = d + 1u) { dot = dot + QKV[ri + d] * QKV[rl + d]; }
                TRI[tri(i, l)] = dot * RQ[i] * RK[l] * exp(GAM[i] - GAM[l]);
            }
        }
        workgroupBarrier();
        // 6. O = e^γ ⊙ (Q S) + (QKᵀ ⊙ Γ) V', with the chunk's incoming state.
        for (var p = lid; p < n * DVT; p = p + 256u) {
            let i = p / DVT;
            let j = p % DVT;
            if (j < jn) {
                let ri = (row0 + i) * C + qo;
                var qs = 0.0;
                for (var d = 0u; d < dk; d = d + 1u) { qs = qs + QKV[ri + d] * S[d * DVT + j]; }
                var acc = exp(GAM[i]) * RQ[i] * qs;
                for (var l = 0u; l <= i; l = l + 1u) { acc = acc + TRI[tri(i, l)] * VN[l * DVT + j]; }
                O[(row0 + i) * nv * dv + h * dv + tile * DVT + j] = acc;
            }
        }
        workgroupBarrier();
        // 7. S = e^{γ_n} S + (K ⊙ e^{γ_n − γ})ᵀ V'.
        let gl = GAM[n - 1u];
        for (var p = lid; p < dk * DVT; p = p + 256u) {
            let d = p / DVT;
            let j = p % DVT;
            if (j >= jn) { continue; }
            var acc = exp(gl) * S[p];
            for (var i = 0u; i < n; i = i + 1u) {
                acc = acc + QKV[(row0 + i) * C + ko + d] * RK[i] * exp(gl - GAM[i]) * VN[i * DVT + j];
            }
            S[p] = acc;
        }
        workgroupBarrier();
    }
    if (P.t1 < L) {
        for (var p = lid; p < dk * DVT; p = p + 256u) {
            let d = p / DVT;
            let j = p % DVT;
            if (j < jn) { STATE[state_at(bi, h, tile * DVT + j) + d] = S[p]; }
        }
    }
}

// ---- sequential recurrence (no workgroup memory) ------------------------------
// The state column an invocation of the sequential kernels owns: value dim j of v head h in
// batch bi, whose q and k come from k head kh; C is the width of a QKV row.
struct SeqLane { j: u32, h: u32, bi: u32, kh: u32, C: u32 }
fn seq_lane(flat: u32) -> SeqLane {
    let nk = P.n_k_heads; let nv = P.n_v_heads; let dv = P.v_dim;
    let h = (flat / dv) % nv;
    return SeqLane(flat % dv, h, flat / (dv * nv), h / (nv / nk), 2u * nk * P.k_dim + nv * dv);
}

// The vec4 kernels' carried state: 4 key dims of the column at st, from 4e.
fn state4_load(st: u32, e: u32) -> vec4<f32> {
    if (P.t0 == 0u) { return vec4<f32>(0.0); }
    let a = st + 4u * e;
    return vec4<f32>(STATE[a], STATE[a + 1u], STATE[a + 2u], STATE[a + 3u]);
}
fn state4_store(st: u32, e: u32, v: vec4<f32>) {
    let a = st + 4u * e;
    STATE[a] = v.x; STATE[a + 1u] = v.y; STATE[a + 2u] = v.z; STATE[a + 3u] = v.w;
}

@compute @workgroup_size(64)
fn gdr_seq(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let flat = gid.x + gid.y * nwg.x * 64u;
    if (flat >= P.batch * P.n_v_heads * P.v_dim) { return; }
    let ln = seq_lane(flat);
    let L = P.len; let nk = P.n_k_heads; let nv = P.n_v_heads; let dk = P.k_dim; let dv = P.v_dim;
    let j = ln.j; let h = ln.h; let bi = ln.bi; let kh = ln.kh; let C = ln.C;
    let qo = kh * dk;
    let ko = nk * dk + kh * dk;
    let vo = 2u * nk * dk + h * dv + j;
    let qscale = 1.0 / sqrt(f32(dk));
    var s: array<f32, 256>;
    let st = state_at(bi, h, j);
    for (var d = 0u; d < dk; d = d + 1u) {
        var v = 0.0;
        if (P.t0 > 0u) { v = STATE[st + d]; }
        s[d] = v;
    }
    for (var t = P.t0; t < P.t1; t = t + 1u) {
        let bt = bi * L + t;
        let r = bt * C;
        // One pass: decay the state, read Sᵀk with the raw k, and the norms of q and k.
        let beta = gate_beta(bt, h);
        let decay = exp(gate_g(bt, h));
        var sq = 0.0;
        var sk = 0.0;
        var ks = 0.0;
        for (var d = 0u; d < dk; d = d + 1u) {
            let qv = QKV[r + qo + d];
            let kv = QKV[r + ko + d];
            sq = sq + qv * qv;
            sk = sk + kv * kv;
            s[d] = s[d] * decay;
            ks = ks + s[d] * kv;
        }
        let rq = qscale / sqrt(sq + 1e-6);
        let rk = 1.0 / sqrt(sk + 1e-6);
        let delta = beta * (QKV[r + vo] - ks * rk);
        var o = 0.0;
        for (var d = 0u; d < dk; d = d + 1u) {
            s[d] = s[d] + QKV[r + ko + d] * rk * delta;
            o = o + s[d] * QKV[r + qo + d];
        }
        O[bt * nv * dv + h * dv + j] = o * rq;
    }
    if (P.t1 < L) {
        for (var d = 0u; d < dk; d = d + 1u) { STATE[st + d] = s[d]; }
    }
}

// ---- sequential recurrence for CPU adapters ------------------------------------
// gdr_seq with the key dims four at a time and their count the pipeline
// constant GDR_DK4 (= dk / 4): the loops get a constant trip count, so the
// compiler unrolls them and keeps the state column in registers (llvmpipe
// spills a private array indexed by a loop counter and gathers from it lane by
// lane), and q and k load as vec4 (llvmpipe costs a vec4 load about what a
// scalar one costs). Needs dk % 4 == 0 and a row width C % 4 == 0; QKV4 is
// the QKV buffer bound again as vec4s.
override GDR_DK4: u32 = 32u;
@group(0) @binding(8) var<storage, read> QKV4: array<vec4<f32>>;

@compute @workgroup_size(64)
fn gdr_seq4(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let flat = gid.x + gid.y * nwg.x * 64u;
    if (flat >= P.batch * P.n_v_heads * P.v_dim) { return; }
    let ln = seq_lane(flat);
    let L = P.len; let nk = P.n_k_heads; let nv = P.n_v_heads; let dk = P.k_dim; let dv = P.v_dim;
    let j = ln.j; let h = ln.h; let bi = ln.bi; let kh = ln.kh; let C = ln.C;
    let d4 = GDR_DK4;
    let vo = 2u * nk * dk + h * dv + j;
    let qscale = 1.0 / sqrt(f32(dk));
    var s: array<vec4<f32>, 64>;
    let st = state_at(bi, h, j);
    for (var e = 0u; e < d4; e = e + 1u) { s[e] = state4_load(st, e); }
    for (var t = P.t0; t < P.t1; t = t + 1u) {
        let bt = bi * L + t;
        let r = bt * C;
        let q4 = r / 4u + kh * d4;
        let k4 = r / 4u + nk * d4 + kh * d4;
        let beta = gate_beta(bt, h);
        let decay = exp(gate_g(bt, h));
        var sq = vec4<f32>(0.0);
        var sk = vec4<f32>(0.0);
        var ks = vec4<f32>(0.0);
        for (var e = 0u; e < d4; e = e + 1u) {
            let qv = QKV4[q4 + e];
            let kv = QKV4[k4 + e];
            sq = sq + qv * qv;
            sk = sk + kv * kv;
            s[e] = s[e] * decay;
            ks = ks + s[e] * kv;
        }
        let rq = qscale / sqrt(sq.x + sq.y + sq.z + sq.w + 1e-6);
        let rk = 1.0 / sqrt(sk.x + sk.y + sk.z + sk.w + 1e-6);
        let delta = beta * (QKV[r + vo] - (ks.x + ks.y + ks.z + ks.w) * rk);
        var o = vec4<f32>(0.0);
        for (var e = 0u; e < d4; e = e + 1u) {
            s[e] = s[e] + QKV4[k4 + e] * (rk * delta);
            o = o + s[e] * QKV4[q4 + e];
        }
        O[bt * nv * dv + h * dv + j] = (o.x + o.y + o.z + o.w) * rq;
    }
    if (P.t1 < L) {
        for (var e = 0u; e < d4; e = e + 1u) { state4_store(st, e, s[e]); }
    }
}
