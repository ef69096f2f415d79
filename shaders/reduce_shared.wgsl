// Workgroup reductions through a shared-memory tree (no subgroup ops).
// Must be called from uniform control flow by all WG invocations.
const WG: u32 = 64u;
var<workgroup> RED: array<f32, 64>;
var<private> SG_ID: u32;
var<private> SG_SIZE: u32;

fn wg_sum(v: f32, lid: u32) -> f32 {
    RED[lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s >> 1u) {
        if (lid < s) { RED[lid] = RED[lid] + RED[lid + s]; }
        workgroupBarrier();
    }
    let r = RED[0];
    workgroupBarrier();
    return r;
}

fn wg_max(v: f32, lid: u32) -> f32 {
    RED[lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s >> 1u) {
        if (lid < s) { RED[lid] = max(RED[lid], RED[lid + s]); }
        workgroupBarrier();
    }
    let r = RED[0];
    workgroupBarrier();
    return r;
}
