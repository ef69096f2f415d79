// RMSNorm for CPU adapters with subgroups of LANES = 8 or 16 (appended to
// norm.wgsl). rms_row gives each invocation a row, so the lanes of every load
// are rows apart: llvmpipe gathers them one by one. Here a subgroup takes a row
// (64 / LANES rows a workgroup of 64; llvmpipe's subgroups are LANES consecutive
// invocations) and lane l reads vec4s l, l + LANES, ...: a vec4 load costs
// llvmpipe about what a scalar one does, and subgroupAdd sums the squares. Needs
// group % 4 == 0. The same holds for every kernel of this file.

// The subgroup size (`LowerCx::cpu_lanes`): 8 (llvmpipe's default) or 16 (512-bit vectors).
override LANES: u32 = 8u;

@group(0) @binding(7) var<storage, read> X4: array<vec4<f32>>;
@group(0) @binding(8) var<storage, read> WT4: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read_write> Y4: array<vec4<f32>>;
// rms_sg4's folded GLU `a` (NORM_GLU, norm.wgsl) as vec4s (a view's offset, stride and row
// multiples of 4).
@group(0) @binding(18) var<storage, read> NGA4: array<vec4<f32>>;

// x and w from textures that a device copy filled from their buffers (texel (i, row) = values
// 4i .. 4i + 3 of the row; w's rows in a texture of their own), or (ROW_TEX = 0) from the
// buffers X4 and WT4: llvmpipe loads a texel for all lanes at once, a storage buffer lane by
// lane. The texture path needs group % 64 == 0 (the copy's rows).
@group(0) @binding(10) var XT: texture_storage_2d<rgba32float, read>;
@group(0) @binding(11) var WTT: texture_storage_2d<rgba32float, read>;

// Texel i of w's row `wr` (see row_x4).
fn row_w4(i: u32, wr: u32) -> vec4<f32> {
    if (ROW_TEX != 0u) { return textureLoad(WTT, vec2<u32>(i, wr)); }
    return WT4[wr * (RMS.group / 4u) + i];
}

// w (or 1 + w) of texel i of w's row `wr` where affine, else 1: loaded whatever `affine`
// (without it w is a stand-in, read in bounds or clamped) and selected: llvmpipe runs a branch
// on a parameter under a lane mask, where a texel load costs more than twice as much.
fn rms_s4(i: u32, wr: u32) -> vec4<f32> {
    return select(vec4<f32>(1.0), row_w4(i, wr) + f32(RMS.plus_one), RMS.affine != 0u);
}

// Texel i of row `row` of rms_sg4's x: the copied texture (a plain x), or its buffer, where a
// view's rows start at rms_x_row (norm.wgsl; its offset and stride multiples of 4).
fn rms_x4(i: u32, row: u32) -> vec4<f32> {
    if (ROW_TEX != 0u) { return textureLoad(XT, vec2<u32>(i, row)); }
    return X4[rms_x_row(row) / 4u + i];
}

// Grid: ceil(rows / (64 / LANES)) workgroups (folded as flat_group reads them).
@compute @workgroup_size(64)
fn rms_sg4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32, @builtin(subgroup_invocation_id) lane: u32) {
    let row = flat_group(wid, nwg) * (64u / LANES) + lid / LANES;
    // The same row for the whole subgroup: it leaves or stays as one.
    if (row >= RMS.rows) { return; }
    let g4 = RMS.group / 4u;
    let o = row * g4;
    let wr = row % RMS.w_rows;
    // row_stats' sum of squares (ROW_LN 0), over x read by rms_x4.
    var v = vec4<f32>(0.0);
    for (var i = lane; i < g4; i = i + LANES) { let t = rms_x4(i, row); v = v + t * t; }
    let r = inverseSqrt(subgroupAdd(v.x + v.y + v.z + v.w) / f32(4u * g4) + RMS.eps);
    for (var i = lane; i < g4; i = i + LANES) {
        var y = rms_x4(i, row) * r * rms_s4(i, wr);
        if (NORM_ROPE == 2u) {
            // Rotate-half: the vec4 and its partner (rot/2 values away, a multiple of 4, in the
            // same row) lie in one half of the rotated range or outside it together.
            let h = half_pair(4u * (o + i));
            if (h.rotated) {
                let p = (half_partner(4u * (o + i), h) - 4u * o) / 4u;
                let yp = rms_x4(p, row) * r * rms_s4(p, wr);
                let c = vec4<f32>(RCOS[h.at], RCOS[h.at + 1u], RCOS[h.at + 2u], RCOS[h.at + 3u]);
                let sn = vec4<f32>(RSIN[h.at], RSIN[h.at + 1u], RSIN[h.at + 2u], RSIN[h.at + 3u]);
                y = select(y * c + yp * sn, y * c - yp * sn, h.first);
            }
        }
        if (NORM_ACT != 0u) { y = vec4<f32>(norm_act(y.x), norm_act(y.y), norm_act(y.z), norm_act(y.w)); }
        if (NORM_GLU != 0u) {
            let a = NGA4[glu_at(4u * (o + i)) / 4u];
            let c = NORM_GLU - 1u;
            y = y * vec4<f32>(act(c, a.x), act(c, a.y), act(c, a.z), act(c, a.w));
        }
        Y4[o + i] = norm_rope4(4u * (o + i), y);
    }
}

// ---- AdaLN modulate and LayerNorm from a copied x texture (CPU adapters) ----------
// A subgroup per row as rms_sg4. LayerNorm's mean is a pipeline constant's choice (ROW_LN:
// 1 LayerNorm, 0 RMSNorm), not a parameter: llvmpipe would run both sides under a lane mask.
override ROW_LN: u32 = 0u;
// Where the subgroup-row kernels read x (and rms_sg4 its w): 1 the copied textures, 0 the buffers
// (modulate_sg4 below the copy threshold: its rows are still one subgroup's vec4 loads, not
// modulate_row's one invocation per row). A pipeline constant, so each pipeline has one path.
override ROW_TEX: u32 = 1u;

// Texel i (values 4i .. 4i + 3) of row `row` of x, d4 texels a row.
fn row_x4(i: u32, row: u32, d4: u32) -> vec4<f32> {
    if (ROW_TEX != 0u) { return textureLoad(XT, vec2<u32>(i, row)); }
    return X4[row * d4 + i];
}

// (mean, 1 / σ) of row `row` of XT (d4 texels): the mean 0 for RMSNorm.
fn row_stats(row: u32, d4: u32, lane: u32, eps: f32) -> vec2<f32> {
    let d = f32(4u * d4);
    var mean = 0.0;
    if (ROW_LN != 0u) {
        var s = vec4<f32>(0.0);
        for (var i = lane; i < d4; i = i + LANES) { s = s + row_x4(i, row, d4); }
        mean = subgroupAdd(s.x + s.y + s.z + s.w) / d;
    }
    var v = vec4<f32>(0.0);
    for (var i = lane; i < d4; i = i + LANES) { let t = row_x4(i, row, d4) - mean; v = v + t * t; }
    return vec2<f32>(mean, inverseSqrt(subgroupAdd(v.x + v.y + v.z + v.w) / d + eps));
}

@group(0) @binding(12) var<storage, read> SC4: array<vec4<f32>>;
@group(0) @binding(13) var<storage, read> SH4: array<vec4<f32>>;

// norm(x)(1 + scale) + shift (`modulate_row`'s sums and products), scale and shift as vec4s
// (offsets and strides % 4 == 0), x from the copied texture or its buffer (ROW_TEX; the other
// binding gets a stand-in). Grid: ceil(batch · len / (64 / LANES)) workgroups.
@compute @workgroup_size(64)
fn modulate_sg4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                    @builtin(local_invocation_index) lid: u32, @builtin(subgroup_invocation_id) lane: u32) {
    let row = flat_group(wid, nwg) * (64u / LANES) + lid / LANES;
    if (row >= MOD.batch * MOD.len) { return; }
    let d4 = MOD.d / 4u;
    let st = row_stats(row, d4, lane, MOD.eps);
    let b = row / MOD.len;
    let r = row % MOD.len;
    let sc0 = (MOD.scale_offset + b * MOD.scale_stride_b + r * MOD.scale_stride_r) / 4u;
    let sh0 = (MOD.shift_offset + b * MOD.shift_stride_b + r * MOD.shift_stride_r) / 4u;
    for (var i = lane; i < d4; i = i + LANES) {
        let v = (row_x4(i, row, d4) - st.x) * st.y;
        Y4[row * d4 + i] = v * (1.0 + SC4[sc0 + i]) + SH4[sh0 + i];
    }
}

// LayerNorm (`ln_row`'s sums and products), w and b from their textures (row 0; XT stands in
// without affine: loaded and not selected).
@compute @workgroup_size(64)
fn ln_sg4_tex(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32, @builtin(subgroup_invocation_id) lane: u32) {
    let row = flat_group(wid, nwg) * (64u / LANES) + lid / LANES;
    if (row >= LN.rows) { return; }
    let d4 = LN.d / 4u;
    let st = row_stats(row, d4, lane, LN.eps);
    for (var i = lane; i < d4; i = i + LANES) {
        let v = (textureLoad(XT, vec2<u32>(i, row)) - st.x) * st.y;
        let w = textureLoad(WTT, vec2<u32>(i, 0u));
        let bb = textureLoad(BTT, vec2<u32>(i, 0u));
        Y4[row * d4 + i] = select(v, v * w + bb, LN.affine != 0u);
    }
}
@group(0) @binding(14) var BTT: texture_storage_2d<rgba32float, read>;
