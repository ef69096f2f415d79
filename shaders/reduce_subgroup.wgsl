// Workgroup reductions with subgroup operations: one subgroupAdd/Max, then
// the per-subgroup partials through shared memory. Works for any subgroup size.
const WG: u32 = 64u;
var<workgroup> RED: array<f32, 64>;
var<private> SG_ID: u32;
var<private> SG_SIZE: u32;

fn wg_sum(v: f32, lid: u32) -> f32 {
    let s = subgroupAdd(v);
    if (SG_ID == 0u) { RED[lid / SG_SIZE] = s; }
    workgroupBarrier();
    var t = 0.0;
    let n = (WG + SG_SIZE - 1u) / SG_SIZE;
    for (var i = 0u; i < n; i = i + 1u) { t = t + RED[i]; }
    workgroupBarrier();
    return t;
}

fn wg_max(v: f32, lid: u32) -> f32 {
    let s = subgroupMax(v);
    if (SG_ID == 0u) { RED[lid / SG_SIZE] = s; }
    workgroupBarrier();
    var t = RED[0];
    let n = (WG + SG_SIZE - 1u) / SG_SIZE;
    for (var i = 1u; i < n; i = i + 1u) { t = max(t, RED[i]); }
    workgroupBarrier();
    return t;
}
