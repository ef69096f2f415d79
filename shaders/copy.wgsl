// Data movement: a strided copy (permute, slice, concat parts) and the
// embedding gather from a (possibly 16-bit, possibly chunked) table. The
// parameter structs mirror src/backend/wgpu/kernels/copy.rs.

@group(0) @binding(1) var<storage, read> SRC: array<u32>;
@group(0) @binding(2) var<storage, read> IDS: array<i32>;
@group(0) @binding(3) var<storage, read_write> DST: array<u32>;

// n values of a rank ≤ 6 shape; the shape and strides of axis ax at [ax >> 2u][ax & 3u].
struct StridedCopyParams {
    n: u32,
    rank: u32,
    src_offset: u32,
    dst_offset: u32,
    shape: array<vec4<u32>, 2>,
    src_strides: array<vec4<u32>, 2>,
    dst_strides: array<vec4<u32>, 2>,
    // copy_rows4: log2 of the lanes per innermost run (a power of two up to 64).
    lanes_log2: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}
@group(0) @binding(0) var<uniform> CP: StridedCopyParams;

// (source, destination) index of element i of the copy.
fn strided_at(i: u32) -> vec2<u32> {
    let rank = CP.rank;
    var rem = i;
    var s = CP.src_offset;
    var o = CP.dst_offset;
    for (var d = 0u; d < rank; d = d + 1u) {
        let ax = rank - 1u - d;
        let n = CP.shape[ax >> 2u][ax & 3u];
        let ix = rem % n;
        rem = rem / n;
        s = s + ix * CP.src_strides[ax >> 2u][ax & 3u];
        o = o + ix * CP.dst_strides[ax >> 2u][ax & 3u];
    }
    return vec2<u32>(s, o);
}

@compute @workgroup_size(256)
fn copy_strided(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    if (i >= CP.n) { return; }
    let so = strided_at(i);
    DST[so.y] = SRC[so.x];
}

// copy_strided in vec4s: the lowering divides the innermost axis (contiguous on both sides),
// every other stride and the offsets by 4 where all of them allow it. A quarter of the index
// arithmetic and of the loads (llvmpipe loads a storage buffer lane by lane, a vec4 costing
// about what a scalar does), 16-byte accesses on GPUs.
@group(0) @binding(4) var<storage, read> SRC4: array<vec4<u32>>;
@group(0) @binding(5) var<storage, read_write> DST4: array<vec4<u32>>;

@compute @workgroup_size(256)
fn copy_strided4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    if (i >= CP.n) { return; }
    let so = strided_at(i);
    DST4[so.y] = SRC4[so.x];
}

// copy_strided4 without a division per value: the innermost axis (contiguous on both sides)
// along x, the next two along the grid's y and z, so each value's place comes from its workgroup
// id and two multiplies. A run shorter than 64 lanes shares a workgroup with the next rows
// (2^lanes_log2 lanes a run, the lowering's choice); shape and strides padded to rank 3.
@compute @workgroup_size(64)
fn copy_rows4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let lanes = 1u << CP.lanes_log2;
    let x = wid.x * lanes + (lid & (lanes - 1u));
    let y = (wid.y << (6u - CP.lanes_log2)) + (lid >> CP.lanes_log2);
    if (x >= CP.shape[0][2] || y >= CP.shape[0][1]) { return; }
    let s = CP.src_offset + wid.z * CP.src_strides[0][0] + y * CP.src_strides[0][1] + x;
    let o = CP.dst_offset + wid.z * CP.dst_strides[0][0] + y * CP.dst_strides[0][1] + x;
    DST4[o] = SRC4[s];
}

// A concat of up to 4 parts as one dispatch, where a copy a part costs a dispatch each (the
// action stream's [state ; action tokens] every denoising step). In vec4s: each part is
// contiguous, `rows` rows of its width; part k fills columns [ends[k-1], ends[k]) (ends[-1] = 0)
// of this dispatch's `cols`, at dst_offset + y·dst_stride in row y of the output. Parts past
// the last one end at `cols`, so their bindings (a dummy) are never read. The grid as in
// copy_rows4: 2^lanes_log2 lanes along a row, the 64 / lanes rows after it on the same workgroup.
struct ConcatParams {
    rows: u32,
    cols: u32,
    dst_stride: u32,
    dst_offset: u32,
    ends: vec4<u32>,
    lanes_log2: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}
@group(0) @binding(0) var<uniform> CC: ConcatParams;
@group(0) @binding(6) var<storage, read> PART1: array<vec4<u32>>;
@group(0) @binding(7) var<storage, read> PART2: array<vec4<u32>>;
@group(0) @binding(8) var<storage, read> PART3: array<vec4<u32>>;

@compute @workgroup_size(64)
fn concat_rows4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let lanes = 1u << CC.lanes_log2;
    let x = wid.x * lanes + (lid & (lanes - 1u));
    let y = (wid.y << (6u - CC.lanes_log2)) + (lid >> CC.lanes_log2);
    if (x >= CC.cols || y >= CC.rows) { return; }
    let e = CC.ends;
    var v: vec4<u32>;
    if (x < e.x) {
        v = SRC4[y * e.x + x];
    } else if (x < e.y) {
        v = PART1[y * (e.y - e.x) + x - e.x];
    } else if (x < e.z) {
        v = PART2[y * (e.z - e.y) + x - e.y];
    } else {
        v = PART3[y * (e.w - e.z) + x - e.z];
    }
    DST4[CC.dst_offset + y * CC.dst_stride + x] = v;
}

// Rows [row0, row0 + rows) of a table chunk; ids outside are left to other chunks.
struct GatherParams {
    n_ids: u32,
    d: u32,
    row0: u32,
    rows: u32,
    // 0 f32, 1 f16, 2 bf16
    dtype: u32,
}
@group(0) @binding(0) var<uniform> GA: GatherParams;

@compute @workgroup_size(256)
fn gather(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    let D = GA.d;
    if (i >= GA.n_ids * D) { return; }
    let id = IDS[i / D];
    let c = i % D;
    let row0 = i32(GA.row0);
    if (id < row0 || id >= row0 + i32(GA.rows)) { return; }
    let e = u32(id - row0) * D + c;
    let dt = GA.dtype;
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
