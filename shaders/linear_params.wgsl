// Parameters of the linears of shaders/linear.wgsl, linear_cpu.wgsl and
// linear_cpu_sg.wgsl (`LinearParams` in src/backend/wgpu/kernels/linear.rs):
// y [m, n] (+ bias) (+ residual) from x [m, k] and a [k, ldw] weight chunk
// that writes columns [n0, n0 + nc) of y. Flags are 0 or 1.
// The fused epilogue (src/backend/wgpu/epilogue.rs), as pipeline constants so that a linear
// without one compiles none of it: EPI_ACT 0, or 1 + an activation code of activation.wgsl
// applied after the bias; EPI_GATE 1: y = R + GATE[gate row] ⊙ y instead of y + R; EPI_GLU 0,
// or 1 + the activation code of a GLU: y = act(R) ⊙ y (R holds the GLU's a).
// The fused prologue (src/backend/wgpu/prologue.rs), the tiled linears alone: PRO_MOD 0, or 1 +
// the norm kind (1 RMSNorm, 2 LayerNorm) of a norm applied to x as it is loaded: an AdaLN
// modulate norm(x)(1 + scale) + shift (PRO_SCALE 1, PRO_SHIFT 1), or a norm times (1 + w)
// (PRO_SCALE 1), times w (2) or not scaled (0), plus b (PRO_SHIFT 1) or not (0); scale and shift
// read like the gate, at an offset by (batch, row) strides over rows of mod_len.
override PRO_MOD: u32 = 0u;
override PRO_SCALE: u32 = 1u;
override PRO_SHIFT: u32 = 1u;
override EPI_ACT: u32 = 0u;
// EPI_CAT 1 (linear_tiled alone): y's rows go into a concat [other ; y] along each batch's rows
// (src/backend/wgpu/epilogue.rs, ConcatFold): row r of y is row (r / cat_rows)·(cat_lead +
// cat_rows) + cat_lead + r % cat_rows of the output, and the workgroups of the first row tile
// copy other's cat_other_rows rows (cat_lead a batch) of their columns into the rows before.
override EPI_CAT: u32 = 0u;
// EPI_EULER 1 (linear_tiled alone): an Euler step without CFG (epilogue.rs, EulerFold): y's values
// in v's runs (euler_run values, euler_stride apart, from euler_offset: a slice of y read in place,
// or all of y) are stored at v's own index j as R[j] + (σ[euler_step + 1] − σ[euler_step])·v,
// R holding x and GATE the σ table; the others are not stored.
override EPI_EULER: u32 = 0u;
override EPI_GATE: u32 = 0u;
override EPI_GLU: u32 = 0u;
struct LinearParams {
    m: u32,
    k: u32,
    n: u32,
    n0: u32,
    nc: u32,
    ldw: u32,
    has_bias: u32,
    has_res: u32,
    // The fused gated residual's gate (EPI_GATE): read at gate_offset by (batch, row)
    // strides over rows of gate_len.
    gate_len: u32,
    gate_stride_b: u32,
    gate_stride_r: u32,
    gate_offset: u32,
    // The folded modulate (PRO_MOD).
    mod_len: u32,
    mod_eps: f32,
    scale_offset: u32,
    scale_stride_b: u32,
    scale_stride_r: u32,
    shift_offset: u32,
    shift_stride_b: u32,
    shift_stride_r: u32,
    // The folded concat (EPI_CAT).
    cat_rows: u32,
    cat_lead: u32,
    cat_other_rows: u32,
    // The folded Euler step (EPI_EULER).
    euler_step: u32,
    euler_offset: u32,
    euler_run: u32,
    euler_stride: u32,
}
