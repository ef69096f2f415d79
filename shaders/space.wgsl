// Space-to-depth and depth-to-space over channels-last [F, H, W, C] tensors with
// the (c, t, h, w) channel order of LTX-Video's down/upsamplers. One invocation per
// output value, 256 a group, 2-D grid. The parameter structs mirror
// src/backend/wgpu/kernels/conv3d.rs: n output values [fo, ho, wo, co] from
// [f, h, w, c], strides (stride_t, stride_h, stride_w).

struct SpaceToDepthParams {
    n: u32,
    fo: u32,
    ho: u32,
    wo: u32,
    co: u32,
    f: u32,
    h: u32,
    w: u32,
    c: u32,
    stride_t: u32,
    stride_h: u32,
    stride_w: u32,
    group: u32,
    pad_t: u32,
}
@group(0) @binding(0) var<uniform> S2D: SpaceToDepthParams;

struct DepthToSpaceParams {
    n: u32,
    fo: u32,
    ho: u32,
    wo: u32,
    co: u32,
    f: u32,
    h: u32,
    w: u32,
    c: u32,
    stride_t: u32,
    stride_h: u32,
    stride_w: u32,
    drop_t: u32,
}
@group(0) @binding(0) var<uniform> D2S: DepthToSpaceParams;

@group(0) @binding(1) var<storage, read> X: array<f32>;
@group(0) @binding(3) var<storage, read_write> Y: array<f32>;

fn out_index(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return flat_group(wid, nwg) * 256u + lid;
}

// Output channel j averages s2d channels j·group .. j·group + group − 1; frame
// f of the input is read as max(f − pad_t, 0) (frame 0 replicated pad_t times).
@compute @workgroup_size(256)
fn s2d(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = out_index(wid, nwg, lid);
    if (i >= S2D.n) { return; }
    let Ho = S2D.ho; let Wo = S2D.wo; let Co = S2D.co;
    let H = S2D.h; let Wd = S2D.w; let C = S2D.c;
    let s0 = S2D.stride_t; let s1 = S2D.stride_h; let s2 = S2D.stride_w;
    let group = S2D.group; let pad = S2D.pad_t;
    let j = i % Co;
    let xo = (i / Co) % Wo;
    let yo = (i / (Co * Wo)) % Ho;
    let fo = i / (Co * Wo * Ho);
    let s = s0 * s1 * s2;
    var acc = 0.0;
    for (var g = 0u; g < group; g = g + 1u) {
        let ch = j * group + g;
        let c = ch / s;
        let r = ch % s;
        let t = r / (s1 * s2);
        let h = (r / s2) % s1;
        let w = r % s2;
        let f = u32(max(i32(fo * s0 + t) - i32(pad), 0));
        acc = acc + X[((f * H + yo * s1 + h) * Wd + xo * s2 + w) * C + c];
    }
    Y[i] = acc / f32(group);
}

@compute @workgroup_size(256)
fn d2s(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = out_index(wid, nwg, lid);
    if (i >= D2S.n) { return; }
    let Ho = D2S.ho; let Wo = D2S.wo; let Co = D2S.co;
    let H = D2S.h; let Wd = D2S.w; let C = D2S.c;
    let s0 = D2S.stride_t; let s1 = D2S.stride_h; let s2 = D2S.stride_w;
    let c = i % Co;
    let xo = (i / Co) % Wo;
    let yo = (i / (Co * Wo)) % Ho;
    let fo = i / (Co * Wo * Ho) + D2S.drop_t;
    let ch = ((c * s0 + fo % s0) * s1 + yo % s1) * s2 + xo % s2;
    Y[i] = X[(((fo / s0) * H + yo / s1) * Wd + xo / s2) * C + ch];
}
