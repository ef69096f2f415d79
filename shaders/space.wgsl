// Space-to-depth and depth-to-space over channels-last [F, H, W, C] tensors with
// the (c, t, h, w) channel order of LTX-Video's down/upsamplers. One invocation per
// output value, 256 a group, 2-D grid.
//
// params: 0 n (output values), 1 Fo, 2 Ho, 3 Wo, 4 Co, 5 F, 6 H, 7 W, 8 C, 9 s0, 10 s1,
//         11 s2, 12 group (s2d) / drop_t (d2s), 13 pad_t (s2d)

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
    if (i >= pu(0u)) { return; }
    let Ho = pu(2u); let Wo = pu(3u); let Co = pu(4u);
    let H = pu(6u); let Wd = pu(7u); let C = pu(8u);
    let s0 = pu(9u); let s1 = pu(10u); let s2 = pu(11u);
    let group = pu(12u); let pad = pu(13u);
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
    if (i >= pu(0u)) { return; }
    let Ho = pu(2u); let Wo = pu(3u); let Co = pu(4u);
    let H = pu(6u); let Wd = pu(7u); let C = pu(8u);
    let s0 = pu(9u); let s1 = pu(10u); let s2 = pu(11u);
    let c = i % Co;
    let xo = (i / Co) % Wo;
    let yo = (i / (Co * Wo)) % Ho;
    let fo = i / (Co * Wo * Ho) + pu(12u);
    let ch = ((c * s0 + fo % s0) * s1 + yo % s1) * s2 + xo % s2;
    Y[i] = X[(((fo / s0) * H + yo / s1) * Wd + xo / s2) * C + ch];
}
