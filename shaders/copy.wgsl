// Data movement: a strided copy (permute, slice, concat parts) and the
// embedding gather from a (possibly 16-bit, possibly chunked) table.

@group(0) @binding(1) var<storage, read> SRC: array<u32>;
@group(0) @binding(2) var<storage, read> IDS: array<i32>;
@group(0) @binding(3) var<storage, read_write> DST: array<u32>;

// params: 0 n, 1 rank, 2..7 shape, 8..13 src strides, 14 src offset,
//         15..20 dst strides, 21 dst offset
@compute @workgroup_size(256)
fn copy_strided(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    if (i >= pu(0u)) { return; }
    let rank = pu(1u);
    var rem = i;
    var s = pu(14u);
    var o = pu(21u);
    for (var d = 0u; d < rank; d = d + 1u) {
        let ax = rank - 1u - d;
        let n = pu(2u + ax);
        let ix = rem % n;
        rem = rem / n;
        s = s + ix * pu(8u + ax);
        o = o + ix * pu(15u + ax);
    }
    DST[o] = SRC[s];
}

// Rows [row0, row0 + rows) of a table chunk; ids outside are left to other chunks.
// params: 0 n ids, 1 D, 2 row0, 3 rows, 4 dtype (0 f32, 1 f16, 2 bf16)
@compute @workgroup_size(256)
fn gather(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    let D = pu(1u);
    if (i >= pu(0u) * D) { return; }
    let id = IDS[i / D];
    let c = i % D;
    let row0 = i32(pu(2u));
    if (id < row0 || id >= row0 + i32(pu(3u))) { return; }
    let e = u32(id - row0) * D + c;
    let dt = pu(4u);
    var v: f32;
    if (dt == 0u) {
        v = bitcast<f32>(SRC[e]);
    } else {
        let w = SRC[e >> 1u];
        if (dt == 1u) {
            v = unpack2x16float(w)[e & 1u];
        } else if ((e & 1u) == 0u) {
            v = bf16_lo(w);
        } else {
            v = bf16_hi(w);
        }
    }
    DST[i] = bitcast<u32>(v);
}
