// Row reductions: RMSNorm (w or 1 + w, per row or per head group),
// LayerNorm (with/without affine), softmax, and the AdaLN modulate
// norm(x)(1 + scale) + shift fused with its norm. `_wg` variants: one
// workgroup per row (GPUs); `_row`: one invocation per row (CPU adapters).
// The `_row` sums go in blocks of RB values, each summed fresh and then added
// to the row's total (issue #15): one running f32 sum of the 4096 squares of a
// T5-XXL row had 15x the error of the workgroup tree (max_rel 1.2e-6).
const RB: u32 = 64u;

@group(0) @binding(1) var<storage, read> X: array<f32>;
@group(0) @binding(2) var<storage, read> WT: array<f32>;
@group(0) @binding(3) var<storage, read_write> Y: array<f32>;
@group(0) @binding(4) var<storage, read> BS: array<f32>;
@group(0) @binding(5) var<storage, read> SC: array<f32>;
@group(0) @binding(6) var<storage, read> SH: array<f32>;

// The parameter structs mirror src/backend/wgpu/kernels/norm.rs; flags are 0 or 1.

// ---- RMSNorm over rows of `group` values (scale w, or 1 + w where plus_one) --
struct RmsNormParams {
    rows: u32,
    group: u32,
    eps: f32,
    plus_one: u32,
    affine: u32,
    // A folded rope (NORM_ROPE): rope.wgsl's head_dim, n_heads·head_dim, len,
    // rot_offset, rot / 2 and batched.
    rope_head_dim: u32,
    rope_row: u32,
    rope_len: u32,
    rope_offset: u32,
    rope_half: u32,
    rope_batched: u32,
    // Where row r of x starts: x_offset + (r / x_per)·x_stride + (r % x_per)·x_inner (a view
    // read in place, src/backend/wgpu/views.rs: Qwen3.5's q sliced out of [q | gate] at one
    // level; q's and k's rows of one [q | k | v] at two); 0, group, 1 and 0 for a plain x. y is
    // plain.
    x_offset: u32,
    x_stride: u32,
    x_per: u32,
    x_inner: u32,
    // Rows of w: row r of x is scaled by w's row r % w_rows (q's and k's norm weights stacked).
    w_rows: u32,
    // A folded GLU's a (NORM_GLU): the value of output index e at glu_offset + (e / glu_row)·
    // glu_stride + e % glu_row (a view read in place: the Gated DeltaNet's z, cut from its one
    // input projection); plain where glu_stride = glu_row and glu_offset = 0.
    glu_offset: u32,
    glu_stride: u32,
    glu_row: u32,
}
@group(0) @binding(0) var<uniform> RMS: RmsNormParams;

// The start of row `row` of x.
fn rms_x_row(row: u32) -> u32 { return RMS.x_offset + (row / RMS.x_per) * RMS.x_stride + (row % RMS.x_per) * RMS.x_inner; }
// The start of the w row that scales row `row`.
fn rms_w_row(row: u32) -> u32 { return (row % RMS.w_rows) * RMS.group; }
@group(0) @binding(15) var<storage, read> RCOS: array<f32>;
@group(0) @binding(16) var<storage, read> RSIN: array<f32>;

// A fused interleaved rope (src/backend/wgpu/epilogue.rs: the LTX DiT's and the action expert's
// qk-norm → rope): 1 where the norm's output goes through rope.wgsl's rotation before it is
// stored. Pairs (2i, 2i + 1) of a head never straddle a norm row (the fold needs even groups,
// head dims and offsets), so each invocation rotates pairs it normalised itself. 2: the
// rotate-half pairing (i, i + rot/2) of Qwen3.5's q/k-norm → rope, where each norm row holds
// whole heads: every value is rotated with its partner, which the invocation normalises again.
override NORM_ROPE: u32 = 0u;

// The rotated pair (a, b) at flat indices (e, e + 1) of the rope's x, e even (rope.wgsl's
// formulas; dims outside the rotated range pass through).
fn norm_rope(e: u32, a: f32, b: f32) -> vec2<f32> {
    let t = e % RMS.rope_head_dim;
    let off = RMS.rope_offset; let half = RMS.rope_half;
    if (t < off || t >= off + 2u * half) { return vec2<f32>(a, b); }
    let at = rope_at(e, (t - off) / 2u);
    let c = RCOS[at];
    let s = RSIN[at];
    return vec2<f32>(a * c - b * s, b * c + a * s);
}

// The RCOS/RSIN index of pair `pair` of the token that flat index e of the rope's x belongs to
// (rope.wgsl's table rows: per batch row, or shared by the batch).
fn rope_at(e: u32, pair: u32) -> u32 {
    var row = e / RMS.rope_row;
    if (RMS.rope_batched == 0u) { row = row % RMS.rope_len; }
    return row * RMS.rope_half + pair;
}

// A vec4 of the norm's output at flat index e (e % 4 == 0) through the fused interleaved rope.
fn norm_rope4(e: u32, y: vec4<f32>) -> vec4<f32> {
    if (NORM_ROPE != 1u) { return y; }
    return vec4<f32>(norm_rope(e, y.x, y.y), norm_rope(e + 2u, y.z, y.w));
}

// The rotate-half pairing at flat index e of the rope's x (NORM_ROPE = 2): whether e is rotated,
// whether it is in the first half (its partner rot/2 after it, else before: `half_partner`) and
// the cos/sin index of its pair (rope.wgsl's formulas).
struct HalfPair {
    rotated: bool,
    first: bool,
    // Index into RCOS/RSIN.
    at: u32,
}
fn half_pair(e: u32) -> HalfPair {
    let t = e % RMS.rope_head_dim;
    let off = RMS.rope_offset; let half = RMS.rope_half;
    if (t < off || t >= off + 2u * half) { return HalfPair(false, false, 0u); }
    let first = t - off < half;
    return HalfPair(true, first, rope_at(e, select(t - off - half, t - off, first)));
}
// The partner's flat index of a rotated e.
fn half_partner(e: u32, h: HalfPair) -> u32 { return select(e - RMS.rope_half, e + RMS.rope_half, h.first); }
// y rotated with its partner's normalised value yp.
fn half_rotate(h: HalfPair, y: f32, yp: f32) -> f32 {
    let c = RCOS[h.at]; let s = RSIN[h.at];
    return select(y * c + yp * s, y * c - yp * s, h.first);
}
// The value at row offset i of the norm (row start o in y, xo in x, wo in w, 1/rms r) through
// the rotate-half rope.
fn norm_rope_half(o: u32, xo: u32, wo: u32, i: u32, r: f32) -> f32 {
    let y = X[xo + i] * r * rms_scale(wo + i);
    let h = half_pair(o + i);
    if (!h.rotated) { return y; }
    let p = half_partner(o + i, h) - o;
    return half_rotate(h, y, X[xo + p] * r * rms_scale(wo + p));
}

// A fused activation (src/backend/wgpu/epilogue.rs) applied to each stored value: 0 none, or
// 1 + an activation code of activation.wgsl (the VAE's norm → SiLU), a pipeline constant so that
// a norm without one compiles none of it.
override NORM_ACT: u32 = 0u;
fn norm_act(v: f32) -> f32 {
    if (NORM_ACT != 0u) { return act(NORM_ACT - 1u, v); }
    return v;
}

// A folded GLU (epilogue.rs: Qwen3.5's Gated DeltaNet, norm(o) ⊙ silu(z)): 0 none, or 1 + the
// activation code applied to its `a`, read at the norm's own output index (binding 17; 18 as
// vec4s for rms_sg4). A pipeline constant as NORM_ACT.
override NORM_GLU: u32 = 0u;
@group(0) @binding(17) var<storage, read> NGA: array<f32>;
// Where the GLU's a of output index e lies in NGA.
fn glu_at(e: u32) -> u32 {
    if (RMS.glu_offset == 0u && RMS.glu_stride == RMS.glu_row) { return e; }
    return RMS.glu_offset + (e / RMS.glu_row) * RMS.glu_stride + e % RMS.glu_row;
}
fn norm_glu(e: u32, v: f32) -> f32 {
    if (NORM_GLU != 0u) { return act(NORM_GLU - 1u, NGA[glu_at(e)]) * v; }
    return v;
}

// The scale of w's value i (w's row start added: `rms_w_row`).
fn rms_scale(i: u32) -> f32 {
    if (RMS.affine == 0u) { return 1.0; }
    if (RMS.plus_one != 0u) { return 1.0 + WT[i]; }
    return WT[i];
}

@compute @workgroup_size(64)
fn rms_wg(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32 /*SG_ARGS*/) {
    /*SG_INIT*/
    let row = flat_group(wid, nwg);
    if (row >= RMS.rows) { return; }
    let g = RMS.group;
    let o = row * g;
    let xo = rms_x_row(row);
    let wo = rms_w_row(row);
    var ss = 0.0;
    for (var i = lid; i < g; i = i + WG) { let v = X[xo + i]; ss = ss + v * v; }
    let r = inverseSqrt(wg_sum(ss, lid) / f32(g) + RMS.eps);
    if (NORM_ROPE == 2u) {
        for (var i = lid; i < g; i = i + WG) { Y[o + i] = norm_rope_half(o, xo, wo, i, r); }
        return;
    }
    if (NORM_ROPE != 0u) {
        for (var i = 2u * lid; i < g; i = i + 2u * WG) {
            let y = norm_rope(o + i, X[xo + i] * r * rms_scale(wo + i), X[xo + i + 1u] * r * rms_scale(wo + i + 1u));
            Y[o + i] = y.x; Y[o + i + 1u] = y.y;
        }
        return;
    }
    for (var i = lid; i < g; i = i + WG) { Y[o + i] = norm_glu(o + i, norm_act(X[xo + i] * r * rms_scale(wo + i))); }
}

@compute @workgroup_size(64)
fn rms_row(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = gid.x + gid.y * nwg.x * 64u;
    if (row >= RMS.rows) { return; }
    let g = RMS.group;
    let o = row * g;
    let xo = rms_x_row(row);
    let wo = rms_w_row(row);
    var ss = 0.0;
    for (var i0 = 0u; i0 < g; i0 = i0 + RB) {
        var t = 0.0;
        for (var i = i0; i < min(i0 + RB, g); i = i + 1u) { let v = X[xo + i]; t = t + v * v; }
        ss = ss + t;
    }
    let r = inverseSqrt(ss / f32(g) + RMS.eps);
    if (NORM_ROPE == 2u) {
        for (var i = 0u; i < g; i = i + 1u) { Y[o + i] = norm_rope_half(o, xo, wo, i, r); }
        return;
    }
    if (NORM_ROPE != 0u) {
        for (var i = 0u; i < g; i = i + 2u) {
            let y = norm_rope(o + i, X[xo + i] * r * rms_scale(wo + i), X[xo + i + 1u] * r * rms_scale(wo + i + 1u));
            Y[o + i] = y.x; Y[o + i + 1u] = y.y;
        }
        return;
    }
    for (var i = 0u; i < g; i = i + 1u) { Y[o + i] = norm_glu(o + i, norm_act(X[xo + i] * r * rms_scale(wo + i))); }
}

// ---- LayerNorm ----------------------------------------------------------------
struct LayerNormParams {
    rows: u32,
    d: u32,
    eps: f32,
    affine: u32,
}
@group(0) @binding(0) var<uniform> LN: LayerNormParams;

fn ln_out(i: u32, v: f32) -> f32 {
    if (LN.affine == 0u) { return v; }
    return v * WT[i] + BS[i];
}

@compute @workgroup_size(64)
fn ln_wg(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32 /*SG_ARGS*/) {
    /*SG_INIT*/
    let row = flat_group(wid, nwg);
    if (row >= LN.rows) { return; }
    let d = LN.d;
    let o = row * d;
    var s = 0.0;
    for (var i = lid; i < d; i = i + WG) { s = s + X[o + i]; }
    let mean = wg_sum(s, lid) / f32(d);
    var v = 0.0;
    for (var i = lid; i < d; i = i + WG) { let t = X[o + i] - mean; v = v + t * t; }
    let r = inverseSqrt(wg_sum(v, lid) / f32(d) + LN.eps);
    for (var i = lid; i < d; i = i + WG) { Y[o + i] = ln_out(i, (X[o + i] - mean) * r); }
}

@compute @workgroup_size(64)
fn ln_row(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = gid.x + gid.y * nwg.x * 64u;
    if (row >= LN.rows) { return; }
    let d = LN.d;
    let o = row * d;
    var s = 0.0;
    for (var i0 = 0u; i0 < d; i0 = i0 + RB) {
        var t = 0.0;
        for (var i = i0; i < min(i0 + RB, d); i = i + 1u) { t = t + X[o + i]; }
        s = s + t;
    }
    let mean = s / f32(d);
    var v = 0.0;
    for (var i0 = 0u; i0 < d; i0 = i0 + RB) {
        var t = 0.0;
        for (var i = i0; i < min(i0 + RB, d); i = i + 1u) { let e = X[o + i] - mean; t = t + e * e; }
        v = v + t;
    }
    let r = inverseSqrt(v / f32(d) + LN.eps);
    for (var i = 0u; i < d; i = i + 1u) { Y[o + i] = ln_out(i, (X[o + i] - mean) * r); }
}

// ---- softmax over the last dim --------------------------------------------------
struct SoftmaxParams {
    rows: u32,
    d: u32,
}
@group(0) @binding(0) var<uniform> SM: SoftmaxParams;

@compute @workgroup_size(64)
fn softmax_wg(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32 /*SG_ARGS*/) {
    /*SG_INIT*/
    let row = flat_group(wid, nwg);
    if (row >= SM.rows) { return; }
    let d = SM.d;
    let o = row * d;
    var m = -3.0e38;
    for (var i = lid; i < d; i = i + WG) { m = max(m, X[o + i]); }
    let mx = wg_max(m, lid);
    var s = 0.0;
    for (var i = lid; i < d; i = i + WG) { s = s + exp(X[o + i] - mx); }
    let inv = 1.0 / wg_sum(s, lid);
    for (var i = lid; i < d; i = i + WG) { Y[o + i] = exp(X[o + i] - mx) * inv; }
}

@compute @workgroup_size(64)
fn softmax_row(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = gid.x + gid.y * nwg.x * 64u;
    if (row >= SM.rows) { return; }
    let d = SM.d;
    let o = row * d;
    var m = -3.0e38;
    for (var i = 0u; i < d; i = i + 1u) { m = max(m, X[o + i]); }
    var s = 0.0;
    for (var i0 = 0u; i0 < d; i0 = i0 + RB) {
        var t = 0.0;
        for (var i = i0; i < min(i0 + RB, d); i = i + 1u) { t = t + exp(X[o + i] - m); }
        s = s + t;
    }
    let inv = 1.0 / s;
    for (var i = 0u; i < d; i = i + 1u) { Y[o + i] = exp(X[o + i] - m) * inv; }
}

// ---- AdaLN modulate: norm(x)(1 + scale) + shift, x [batch, len, d] -------------
// Scale and shift are read with batch/row strides (0 where broadcast).
struct ModulateParams {
    batch: u32,
    len: u32,
    d: u32,
    eps: f32,
    // 0 RMSNorm, 1 LayerNorm
    norm_kind: u32,
    scale_stride_b: u32,
    scale_stride_r: u32,
    shift_stride_b: u32,
    shift_stride_r: u32,
    // element offsets (rows of the stacked AdaLN values, read in place)
    scale_offset: u32,
    shift_offset: u32,
}
@group(0) @binding(0) var<uniform> MOD: ModulateParams;

fn mod_out(row: u32, i: u32, v: f32) -> f32 {
    let b = row / MOD.len;
    let r = row % MOD.len;
    let sc = SC[MOD.scale_offset + b * MOD.scale_stride_b + r * MOD.scale_stride_r + i];
    let sh = SH[MOD.shift_offset + b * MOD.shift_stride_b + r * MOD.shift_stride_r + i];
    return v * (1.0 + sc) + sh;
}

@compute @workgroup_size(64)
fn modulate_wg(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32 /*SG_ARGS*/) {
    /*SG_INIT*/
    let row = flat_group(wid, nwg);
    if (row >= MOD.batch * MOD.len) { return; }
    let d = MOD.d;
    let o = row * d;
    var mean = 0.0;
    if (MOD.norm_kind == 1u) {
        var s = 0.0;
        for (var i = lid; i < d; i = i + WG) { s = s + X[o + i]; }
        mean = wg_sum(s, lid) / f32(d);
    }
    var v = 0.0;
    for (var i = lid; i < d; i = i + WG) { let t = X[o + i] - mean; v = v + t * t; }
    let r = inverseSqrt(wg_sum(v, lid) / f32(d) + MOD.eps);
    for (var i = lid; i < d; i = i + WG) { Y[o + i] = mod_out(row, i, (X[o + i] - mean) * r); }
}

@compute @workgroup_size(64)
fn modulate_row(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = gid.x + gid.y * nwg.x * 64u;
    if (row >= MOD.batch * MOD.len) { return; }
    let d = MOD.d;
    let o = row * d;
    var mean = 0.0;
    if (MOD.norm_kind == 1u) {
        var s = 0.0;
        for (var i0 = 0u; i0 < d; i0 = i0 + RB) {
            var t = 0.0;
            for (var i = i0; i < min(i0 + RB, d); i = i + 1u) { t = t + X[o + i]; }
            s = s + t;
        }
        mean = s / f32(d);
    }
    var v = 0.0;
    for (var i0 = 0u; i0 < d; i0 = i0 + RB) {
        var t = 0.0;
        for (var i = i0; i < min(i0 + RB, d); i = i + 1u) { let e = X[o + i] - mean; t = t + e * e; }
        v = v + t;
    }
    let r = inverseSqrt(v / f32(d) + MOD.eps);
    for (var i = 0u; i < d; i = i + 1u) { Y[o + i] = mod_out(row, i, (X[o + i] - mean) * r); }
}
