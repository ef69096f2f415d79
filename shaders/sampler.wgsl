// Flow-matching sampler kernels, so the denoising loop never leaves the device: the Euler
// step fused with the CFG combine, and the timestep sinusoid computed from the σ table.
// 256 invocations a group, 2-D grid.

// `EulerStepParams` in src/backend/wgpu/kernels/sampler.rs.
struct EulerStepParams {
    n: u32,
    step: u32,
    // 1: V holds v_c then v_u, combined with the scale W[0]
    cfg: u32,
    // Where v's values lie in V (`v_index`): runs of v_run contiguous values, v_stride apart,
    // from v_offset (a slice read in place, `views.rs`); a whole value is one run (offset 0, run
    // and stride its size).
    v_offset: u32,
    v_run: u32,
    v_stride: u32,
}

// `TimestepSinusoidParams` in src/backend/wgpu/kernels/sampler.rs.
struct TimestepSinusoidParams {
    // rows · tokens · h
    n: u32,
    step: u32,
    scale: f32,
    // tokens of each row that are clean (t = 0)
    clean: u32,
    tokens: u32,
    h: u32,
    // 1: row b takes σ[step + b] (every step of a loop in one dispatch)
    row_steps: u32,
}

@group(0) @binding(1) var<storage, read> X: array<f32>;
@group(0) @binding(2) var<storage, read> V: array<f32>;
@group(0) @binding(3) var<storage, read> SIGMA: array<f32>;
// The CFG scale w [1] (a dummy without CFG).
@group(0) @binding(4) var<storage, read> W: array<f32>;
@group(0) @binding(5) var<storage, read_write> Y: array<f32>;
// The sinusoid's frequencies f [h].
@group(0) @binding(6) var<storage, read> FREQ: array<f32>;

// x + (σ[step + 1] − σ[step])·(v_u + w·(v_c − v_u)); V holds v_c [n] then, with CFG, v_u [n].
@group(0) @binding(0) var<uniform> PE: EulerStepParams;

// The index in V of value j of v (j < n: v_c; n + j: v_u).
fn v_index(j: u32) -> u32 { return PE.v_offset + (j / PE.v_run) * PE.v_stride + j % PE.v_run; }
@compute @workgroup_size(256)
fn euler_step(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    let n = PE.n;
    if (i >= n) { return; }
    let s = PE.step;
    let dt = SIGMA[s + 1u] - SIGMA[s];
    var v = V[v_index(i)];
    if (PE.cfg == 1u) {
        let u = V[v_index(n + i)];
        v = u + W[0] * (v - u);
    }
    Y[i] = X[i] + dt * v;
}

// (cos a, sin a) of an f32 argument to about an ulp for |a| < 8192, the same on every driver
// (WGSL's own sin / cos promise 2^-11 on [−π, π] only): Cody–Waite reduction by π/2 in three
// parts (the products with the quadrant count are exact below 2^13), then Cephes' sinf / cosf
// polynomials on [−π/4, π/4].
fn cos_sin(a: f32) -> vec2<f32> {
    let j = round(a * 0.63661977236758134);
    let r = ((a - j * 1.5703125) - j * 4.837512969970703125e-4) - j * 7.54978995489188216e-8;
    let z = r * r;
    let s = ((-1.9515295891e-4 * z + 8.3321608736e-3) * z - 1.6666654611e-1) * z * r + r;
    let c = ((2.443315711809948e-5 * z - 1.388731625493765e-3) * z + 4.166664568298827e-2) * z * z - 0.5 * z + 1.0;
    switch (i32(j) & 3) {
        case 0: { return vec2<f32>(c, s); }
        case 1: { return vec2<f32>(-s, c); }
        case 2: { return vec2<f32>(-c, -s); }
        default: { return vec2<f32>(s, -c); }
    }
}

// t of output row `row` (a (row, token) pair): σ[step]·scale (σ[step + row / tokens] with
// row_steps), 0 on the first `clean` tokens of each row.
fn sinusoid_t(row: u32) -> f32 {
    var s = PT.step;
    if (PT.row_steps != 0u) { s = s + row / PT.tokens; }
    if (row % PT.tokens < PT.clean) { return 0.0; }
    return SIGMA[s] * PT.scale;
}

// Y [rows, T, 2h]: [cos(t·f) | sin(t·f)] with t = σ[step]·scale (σ[step + row] with
// row_steps), 0 on the first `clean` tokens of each row. One invocation per (row, token, k < h).
@group(0) @binding(0) var<uniform> PT: TimestepSinusoidParams;
@compute @workgroup_size(256)
fn timestep_sinusoid(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    if (i >= PT.n) { return; }
    let h = PT.h;
    let k = i % h;
    let row = i / h;
    let cs = cos_sin(sinusoid_t(row) * FREQ[k]);
    Y[row * 2u * h + k] = cs.x;
    Y[row * 2u * h + h + k] = cs.y;
}

@group(0) @binding(7) var<storage, read> X4: array<vec4<f32>>;
@group(0) @binding(8) var<storage, read> V4: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read_write> Y4: array<vec4<f32>>;
@group(0) @binding(10) var<storage, read> FREQ4: array<vec4<f32>>;

// euler_step for n, v_offset, v_run and v_stride % 4 == 0, 4 values an invocation: the same sums
// per value, with a quarter of the loads (llvmpipe loads a vec4 lane by lane for about what a
// scalar costs, and the σ and w loads, the same address for every lane, as often as any other).
@compute @workgroup_size(256)
fn euler_step4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    let n4 = PE.n / 4u;
    if (i >= n4) { return; }
    let s = PE.step;
    let dt = SIGMA[s + 1u] - SIGMA[s];
    var v = V4[v_index(4u * i) / 4u];
    if (PE.cfg == 1u) {
        let u = V4[v_index(4u * (n4 + i)) / 4u];
        v = u + W[0] * (v - u);
    }
    Y4[i] = X4[i] + dt * v;
}

// timestep_sinusoid for h % 4 == 0, 4 frequencies an invocation (vec4 loads and stores).
@compute @workgroup_size(256)
fn timestep_sinusoid4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    if (i >= PT.n / 4u) { return; }
    let h4 = PT.h / 4u;
    let k4 = i % h4;
    let row = i / h4;
    let t = sinusoid_t(row);
    let f = FREQ4[k4];
    let c0 = cos_sin(t * f.x); let c1 = cos_sin(t * f.y); let c2 = cos_sin(t * f.z); let c3 = cos_sin(t * f.w);
    Y4[row * 2u * h4 + k4] = vec4<f32>(c0.x, c1.x, c2.x, c3.x);
    Y4[row * 2u * h4 + h4 + k4] = vec4<f32>(c0.y, c1.y, c2.y, c3.y);
}
