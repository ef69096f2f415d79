//! Conformance of the conv3d family (causal / non-causal temporal replicate
//! padding, zero spatial padding incl. the asymmetric pads of row bands, strides,
//! one-frame inputs, odd channel counts, f32/bf16/f16 kernels, bias and residual)
//! and of space-to-depth / depth-to-space.

use crate::harness::*;
use sgwam::graph::*;
use sgwam::tensor::{DType, Rng};
use sgwam::weights::WeightStore;

struct ConvCase {
    f: usize,
    h: usize,
    w: usize,
    cin: usize,
    cout: usize,
    kernel: [usize; 3],
    stride: [usize; 3],
    pad_t: [usize; 2],
    pad_h: [usize; 2],
    pad_w: [usize; 2],
    bias: bool,
    residual: bool,
    dtype: DType,
}

fn conv_case(c: ConvCase) {
    let case = conv_graph(c);
    eprintln!("{}: {:?}", case.name, case.check());
}

fn conv_graph(c: ConvCase) -> Case {
    let name = format!(
        "conv3d x[{},{},{},{}] -> {} k{:?} s{:?} pt{:?} ph{:?} pw{:?} bias{} res{} {}",
        c.f,
        c.h,
        c.w,
        c.cin,
        c.cout,
        c.kernel,
        c.stride,
        c.pad_t,
        c.pad_h,
        c.pad_w,
        c.bias,
        c.residual,
        c.dtype.name()
    );
    let mut ws = WeightStore::new();
    let mut rng = Rng::new(hash(&name) ^ 11);
    let fan_in = c.cin * c.kernel.iter().product::<usize>();
    let [kt, kh, kw] = c.kernel;
    rand_weight(&mut ws, &mut rng, "c.weight", &[c.cout, c.cin, kt, kh, kw], c.dtype, 1.0 / (fan_in as f32).sqrt());
    rand_weight(&mut ws, &mut rng, "c.bias", &[c.cout], DType::F32, 0.3);
    let cfg = Conv3dCfg {
        kernel: c.kernel,
        stride: c.stride,
        pad_t: c.pad_t,
        pad_h: c.pad_h,
        pad_w: c.pad_w,
        bias: c.bias,
        residual: c.residual,
    };
    let tol = if c.dtype == DType::F32 { TOL_F32 } else { TOL_16 };
    Case::build(&name, tol, ws, |b, ins, rng| {
        let x = rand_input(b, ins, rng, "x", &[c.f, c.h, c.w, c.cin], 1.0);
        let r = if c.residual {
            let [fo, ho, wo] = cfg.out_dims(c.f, c.h, c.w).unwrap();
            Some(rand_input(b, ins, rng, "r", &[fo, ho, wo, c.cout], 1.0))
        } else {
            None
        };
        let y = b.conv3d(x, "c", c.cout, cfg, r).unwrap();
        b.output("y", y);
    })
}

fn base(f: usize, h: usize, w: usize, cin: usize, cout: usize) -> ConvCase {
    ConvCase {
        f,
        h,
        w,
        cin,
        cout,
        kernel: [3, 3, 3],
        stride: [1, 1, 1],
        pad_t: [2, 0],
        pad_h: [1, 1],
        pad_w: [1, 1],
        bias: true,
        residual: false,
        dtype: DType::BF16,
    }
}

/// `c` as a 1×1×1 conv with no padding (the VAE's shortcut convs).
fn pointwise(c: ConvCase) -> ConvCase {
    ConvCase { kernel: [1, 1, 1], pad_t: [0, 0], pad_h: [0, 0], pad_w: [0, 0], ..c }
}

#[test]
fn conv3d_causal_and_noncausal() {
    // Causal (encoder): 2 copies of frame 0 before; one-frame input.
    conv_case(base(1, 5, 7, 3, 5));
    conv_case(ConvCase { dtype: DType::F32, ..base(3, 9, 11, 5, 7) });
    // Non-causal (decoder): frame 0 before, the last frame after.
    conv_case(ConvCase { pad_t: [1, 1], ..base(4, 6, 5, 8, 16) });
    conv_case(ConvCase { pad_t: [1, 1], dtype: DType::F16, ..base(1, 3, 3, 7, 3) });
    // More channels than one 64-wide tile and K not a multiple of 16; residual.
    conv_case(ConvCase { pad_t: [1, 1], residual: true, ..base(2, 9, 10, 37, 70) });
    conv_case(ConvCase { bias: false, residual: true, ..base(2, 8, 13, 48, 4) });
}

#[test]
fn conv3d_strides_and_pointwise() {
    // LTX 0.9.1 downsampler: causal, stride (2, 2, 2).
    conv_case(ConvCase { stride: [2, 2, 2], ..base(9, 8, 6, 6, 6) });
    conv_case(ConvCase { stride: [2, 2, 2], ..base(1, 5, 7, 4, 9) });
    conv_case(ConvCase { stride: [1, 2, 2], ..base(3, 7, 9, 5, 3) });
    conv_case(ConvCase { stride: [2, 1, 1], pad_t: [1, 1], ..base(5, 4, 3, 3, 5) });
    // 1×1×1 shortcut conv.
    conv_case(pointwise(base(3, 5, 7, 9, 17)));
}

#[test]
fn conv3d_many_pixels_go_in_chunks() {
    // 14 400 output pixels × K = 48·27, residual rows following them (the CPU adapters' chunks
    // of rows: conv3d_implicit_gemm_on_the_cpu_adapter and
    // conv3d_past_the_implicit_gemm_bound_takes_im2col).
    conv_case(ConvCase { pad_t: [1, 1], residual: true, ..base(2, 90, 80, 48, 12) });
}

#[test]
fn conv3d_band_pads() {
    // Row bands read their neighbours' rows instead of zero padding: asymmetric pads.
    conv_case(ConvCase { pad_h: [0, 1], ..base(2, 7, 6, 5, 6) });
    conv_case(ConvCase { pad_h: [1, 0], pad_t: [1, 1], ..base(3, 6, 5, 4, 4) });
    conv_case(ConvCase { pad_h: [0, 0], ..base(1, 6, 9, 3, 8) });
    conv_case(ConvCase { pad_h: [0, 0], stride: [2, 2, 2], ..base(3, 7, 8, 4, 4) });
}

#[test]
fn space_to_depth_and_back() {
    let cases: [([usize; 4], [usize; 3], usize, usize); 6] = [
        ([2, 4, 6, 3], [2, 2, 2], 1, 0),
        ([1, 6, 4, 5], [1, 2, 2], 2, 0), // 0.9.5 spatial downsampler residual: mean of pairs
        ([3, 2, 2, 4], [2, 1, 1], 1, 1), // temporal, frame 0 replicated once
        ([1, 4, 4, 6], [2, 2, 2], 4, 1), // spatiotemporal on one frame
        ([5, 2, 6, 2], [2, 2, 2], 16, 1),
        ([1, 1, 1, 1], [1, 1, 1], 1, 0),
    ];
    for (xs, s, group, pad) in cases {
        let name = format!("space_to_depth {xs:?} s{s:?} group{group} pad{pad}");
        let case = Case::build(&name, TOL_F32, WeightStore::new(), |b, ins, rng| {
            let x = rand_input(b, ins, rng, "x", &xs, 1.0);
            let y = b.space_to_depth(x, s, group, pad).unwrap();
            b.output("y", y);
        });
        eprintln!("{}: {:?}", case.name, case.check());
    }
    let cases: [([usize; 4], [usize; 3], usize); 4] =
        [([2, 3, 2, 16], [2, 2, 2], 1), ([1, 2, 3, 8], [2, 2, 2], 1), ([3, 1, 2, 12], [1, 2, 2], 0), ([2, 2, 1, 6], [2, 1, 1], 1)];
    for (xs, s, drop) in cases {
        let name = format!("depth_to_space {xs:?} s{s:?} drop{drop}");
        let case = Case::build(&name, 0.0, WeightStore::new(), |b, ins, rng| {
            let x = rand_input(b, ins, rng, "x", &xs, 1.0);
            let y = b.depth_to_space(x, s, drop).unwrap();
            b.output("y", y);
            // The round trip is the identity where no frame was dropped.
            if drop == 0 {
                let z = b.space_to_depth(y, s, 1, 0).unwrap();
                b.output("z", z);
            }
        });
        eprintln!("{}: {:?}", case.name, case.check());
    }
}

/// The CPU adapter's conv3d on the texture linears: where x's channels are whole texels
/// (Cin % 4 == 0) the linear gathers its im2col rows from x's texture (implicit GEMM: no
/// conv_im2col dispatch), else conv_im2col fills an im2col texture first. Channel texels per
/// pixel below, at and past a subgroup's lanes (1, 12, 32; 2 with a 1×1×1 kernel), f32 and
/// 16-bit kernels, strides, both time paddings, asymmetric pads, a residual, K short of the
/// padded texture width, more pixels than one grid takes; each on every variant, then on the CPU
/// adapter with the entries it ran.
#[test]
fn conv3d_implicit_gemm_on_the_cpu_adapter() {
    let cases = [
        base(2, 5, 6, 4, 8),
        ConvCase { dtype: DType::F32, pad_t: [1, 1], ..base(3, 6, 7, 48, 12) },
        ConvCase { stride: [2, 2, 2], ..base(5, 8, 8, 128, 16) },
        ConvCase { dtype: DType::F16, ..pointwise(base(2, 5, 9, 8, 24)) },
        ConvCase { pad_h: [0, 1], residual: true, stride: [1, 2, 2], ..base(2, 9, 7, 8, 20) },
        ConvCase { dtype: DType::F32, ..base(1, 4, 5, 3, 4) },
        // 66 560 pixels: past one grid's rows of blocks (65 535 workgroups), in two chunks.
        ConvCase { residual: true, ..pointwise(base(1, 256, 260, 4, 4)) },
    ];
    for c in cases {
        let whole_texels = c.cin % 4 == 0;
        let case = conv_graph(c);
        eprintln!("{}: {:?}", case.name, case.check());
        let (v, lanes, rows) = cpu_adapter_kernels(&case);
        let k = kernel_names(&rows);
        if v.textures && lanes.is_some() {
            assert!(k.iter().any(|k| k.starts_with("linear_tex_")), "{}: no texture linear on the CPU adapter: ran {k:?}", case.name);
            let im2col = k.iter().any(|k| k.starts_with("conv_im2col"));
            assert_eq!(im2col, !whole_texels, "{}: conv_im2col on the CPU adapter: ran {k:?}", case.name);
        }
    }
}

/// Past 2^20 output pixels (where the implicit GEMM's f32 divisions stop being exact) the CPU
/// adapter's conv3d goes back to conv_im2col_tex and its chunks of rows: 1024 × 1025 pixels.
#[test]
fn conv3d_past_the_implicit_gemm_bound_takes_im2col() {
    let c = ConvCase { residual: true, ..pointwise(base(1, 1024, 1025, 4, 4)) };
    let case = conv_graph(c);
    let (v, lanes, rows) = cpu_adapter_kernels(&case);
    let k = kernel_names(&rows);
    if v.textures && lanes.is_some() {
        let n = rows.iter().filter(|r| r.kernel == "conv_im2col_tex").map(|r| r.dispatches).sum::<u64>();
        assert!(n >= 2, "{}: conv_im2col_tex in chunks on the CPU adapter: ran {k:?}", case.name);
    }
}

#[test]
fn conv3d_rejects_bad_shapes() {
    let mut ws = WeightStore::new();
    let mut rng = Rng::new(1);
    rand_weight(&mut ws, &mut rng, "c.weight", &[4, 3, 3, 3, 3], DType::F32, 0.1);
    let mut b = GraphBuilder::new(&ws);
    let cfg = Conv3dCfg { kernel: [3, 3, 3], stride: [1, 1, 1], pad_t: [2, 0], pad_h: [1, 1], pad_w: [1, 1], bias: false, residual: false };
    let x = b.input("x", &[1, 4, 4, 5], DType::F32);
    let e = b.conv3d(x, "c", 4, cfg, None).unwrap_err().to_string();
    assert!(e.contains("c.weight"), "{e}");
    let x = b.input("x2", &[1, 1, 1, 3], DType::F32);
    let e = b.conv3d(x, "c", 4, Conv3dCfg { pad_h: [0, 0], ..cfg }, None).unwrap_err().to_string();
    assert!(e.contains("leave no output"), "{e}");
    let e = b.space_to_depth(x, [1, 2, 2], 1, 0).unwrap_err().to_string();
    assert!(e.contains("space_to_depth"), "{e}");
}
