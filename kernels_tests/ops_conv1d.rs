//! Causal depthwise conv1d (Gated DeltaNet's short conv): odd channel counts,
//! length 1, lengths shorter than the kernel, kernels stored [C, 1, K] in 16 bits, channels in
//! fours (the vec4 kernel).

use crate::harness::*;
use sgwam::tensor::{DType, Rng};
use sgwam::weights::WeightStore;

#[test]
fn causal_conv1d_shapes_and_dtypes() {
    // (batch, len, channels, kernel, silu, weight dtype)
    let cases = [
        (1, 1, 1, 1, false, DType::F32),
        (1, 1, 5, 4, true, DType::F32),
        (1, 3, 6, 4, false, DType::F32), // shorter than the kernel: all taps partly padded
        (2, 17, 33, 4, true, DType::BF16),
        (3, 5, 7, 3, false, DType::F16),
        (1, 70, 96, 4, true, DType::F32),
        (2, 130, 257, 4, true, DType::BF16),
        // C % 4 == 0 (the vec4 kernel): shorter than the kernel in a batch of 2, and more than
        // one workgroup of 64 × 4 channels.
        (2, 3, 8, 4, false, DType::F32),
        (2, 40, 520, 3, true, DType::BF16),
        // C % 64 == 0 with 4 taps and 16K values (x and w copied into textures on CPU adapters:
        // conv1d_causal4_tex), in batches of 2 and 3.
        (2, 130, 64, 4, false, DType::F32),
        (3, 20, 320, 4, true, DType::BF16),
    ];
    for &(bn, l, c, k, silu, dt) in &cases {
        let name = format!("causal_conv1d b{bn} l{l} c{c} k{k} silu{silu} {}", dt.name());
        let mut ws = WeightStore::new();
        let mut rng = Rng::new(hash(&name));
        rand_weight(&mut ws, &mut rng, "conv.weight", &[c, 1, k], dt, 0.5);
        let tol = if dt == DType::F32 { TOL_F32 } else { TOL_16 };
        let r = Case::build(&name, tol, ws, |b, ins, rng| {
            let x = rand_input(b, ins, rng, "x", &[bn, l, c], 1.0);
            let w = b.weight("conv.weight", &[c, 1, k]).unwrap();
            let y = b.causal_conv1d(x, w, silu).unwrap();
            b.output("y", y);
        })
        .check();
        eprintln!("{name}: {r:?}");
    }
}

#[test]
fn causal_conv1d_is_causal_with_left_zero_padding() {
    // Against a direct evaluation here, not only the CPU backend: y[t] depends on x[≤ t] only.
    use sgwam::backend::cpu::CpuBackend;
    use sgwam::backend::Backend;
    use sgwam::graph::GraphBuilder;
    use sgwam::tensor::Tensor;
    use sgwam::tensor::Tensors;
    let (l, c, k) = (6, 2, 3);
    let mut ws = WeightStore::new();
    let w: Vec<f32> = vec![0.5, -1.0, 2.0, 1.5, 0.25, -0.75];
    ws.insert_f32("w", &[c, k], w.clone());
    let x: Vec<f32> = (0..l * c).map(|i| (i as f32 * 0.37).sin() + 0.1).collect();
    let g = {
        let mut b = GraphBuilder::new(&ws);
        let xi = b.input("x", &[1, l, c], DType::F32);
        let wv = b.weight("w", &[c, k]).unwrap();
        let y = b.causal_conv1d(xi, wv, false).unwrap();
        b.output("y", y);
        b.finish()
    };
    let mut ins = Tensors::new();
    ins.insert("x".into(), Tensor::new(&[1, l, c], x.clone()).unwrap());
    let outs = [CpuBackend.compile(&g, &ws).unwrap().run(&ins).unwrap(), gpu().compile(&g, &ws).unwrap().run(&ins).unwrap()];
    for out in outs {
        let y = out["y"].f32().unwrap().to_vec();
        for t in 0..l {
            for ch in 0..c {
                let mut want = 0f32;
                for j in 0..k {
                    let tt = t as i64 - (k as i64 - 1) + j as i64;
                    if tt >= 0 {
                        want += w[ch * k + j] * x[tt as usize * c + ch];
                    }
                }
                assert!((y[t * c + ch] - want).abs() < 1e-5, "t {t} c {ch}: {} vs {want}", y[t * c + ch]);
            }
        }
    }
}
