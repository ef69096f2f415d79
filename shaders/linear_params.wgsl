// Parameters of the linears of shaders/linear.wgsl, linear_cpu.wgsl and
// linear_cpu_sg.wgsl (`LinearParams` in src/backend/wgpu/kernels/linear.rs):
// y [m, n] (+ bias) (+ residual) from x [m, k] and a [k, ldw] weight chunk
// that writes columns [n0, n0 + nc) of y. Flags are 0 or 1; act is 0, or 1 + an
// activation code of shaders/activation.wgsl applied after the bias (a fused epilogue).
struct LinearParams {
    m: u32,
    k: u32,
    n: u32,
    n0: u32,
    nc: u32,
    ldw: u32,
    has_bias: u32,
    has_res: u32,
    act: u32,
}
