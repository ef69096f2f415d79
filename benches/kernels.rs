//! Kernel benches at model-relevant shapes. First a table (median wall time
//! per run, GFLOP/s, and ratios measured in the same process: to the CPU
//! reference backend, to the naive WGSL variant, and for linear to a blocked
//! CPU sgemm from `matrixmultiply`), then criterion groups for the same cases.
//! `SGWAM_BENCH_QUICK=1` runs a reduced set; `SGWAM_BENCH_ONLY=linear` the cases
//! whose name contains the string; `SGWAM_BENCH_ROW_BLOCKS=MxKxN,...` times the texture
//! linears' row blocks instead (`print_row_blocks`); `SGWAM_BENCH_FUSIONS=1` prints the GPU
//! tiling's fused linears against the same ops apart alone (`print_gpu_fusions`, the GPU check's
//! fusions step).

use std::time::{Duration, Instant};

use criterion::{criterion_group, Criterion};
use sgwam::backend::cpu::CpuBackend;
use sgwam::backend::wgpu::{Tiling, Variants, WgpuBackend};
use sgwam::backend::{Backend, Executable};
use sgwam::graph::*;
use sgwam::tensor::Tensors;
use sgwam::tensor::{DType, Rng, Tensor};
use sgwam::weights::WeightStore;

struct BenchCase {
    name: String,
    flops: f64,
    bytes: f64,
    weights: WeightStore,
    graph: Graph,
    inputs: Tensors,
    /// (m, k, n) for the sgemm comparison.
    gemm: Option<(usize, usize, usize)>,
    cpu_ref: bool,
}

fn input(b: &mut GraphBuilder, ins: &mut Tensors, rng: &mut Rng, name: &str, shape: &[usize]) -> Var {
    let n: usize = shape.iter().product();
    ins.insert(name.into(), Tensor::new(shape, rng.normal_vec(n, 1.0)).unwrap());
    b.input(name, shape, DType::F32)
}

fn linear_case(m: usize, k: usize, n: usize, dt: DType, cpu_ref: bool) -> BenchCase {
    let mut rng = Rng::new(1);
    let mut ws = WeightStore::new();
    ws.insert_as("l.weight", dt, &[n, k], &rng.normal_vec(n * k, 0.02));
    let mut ins = Tensors::new();
    let graph = {
        let mut b = GraphBuilder::new(&ws);
        let x = input(&mut b, &mut ins, &mut rng, "x", &[m, k]);
        let y = b.linear(x, "l", n, false).unwrap();
        b.output("y", y);
        b.finish()
    };
    BenchCase {
        name: format!("linear {m}x{k}x{n} {}", dt.name()),
        flops: 2.0 * (m * k * n) as f64,
        bytes: (n * k * dt.size() + 4 * (m * k + m * n)) as f64,
        weights: ws,
        graph,
        inputs: ins,
        gemm: if dt == DType::F32 { Some((m, k, n)) } else { None },
        cpu_ref,
    }
}

/// Multi-head attention over plain q, k, v. `sliced_qkv` (self-attention, lq = lk): q, k and v
/// sliced out of one [lq, 3·h·d] projection and read in place, on lavapipe k and v through its
/// texture copy at the projection's row pitch (session 22).
fn attention_case(h: usize, d: usize, lq: usize, lk: usize, causal: bool) -> BenchCase {
    attention_case_of(h, d, lq, lk, causal, false)
}

fn attention_case_of(h: usize, d: usize, lq: usize, lk: usize, causal: bool, sliced_qkv: bool) -> BenchCase {
    let mut rng = Rng::new(2);
    let ws = WeightStore::new();
    let mut ins = Tensors::new();
    let graph = {
        let mut b = GraphBuilder::new(&ws);
        let (q, k, v) = if sliced_qkv {
            let qkv = input(&mut b, &mut ins, &mut rng, "qkv", &[1, lq, 3 * h * d]);
            let part = |b: &mut GraphBuilder, j: usize| b.slice(qkv, 2, j * h * d, h * d).unwrap();
            (part(&mut b, 0), part(&mut b, 1), part(&mut b, 2))
        } else {
            let q = input(&mut b, &mut ins, &mut rng, "q", &[1, lq, h * d]);
            (q, input(&mut b, &mut ins, &mut rng, "k", &[1, lk, h * d]), input(&mut b, &mut ins, &mut rng, "v", &[1, lk, h * d]))
        };
        let cfg = AttnCfg { n_heads: h, n_kv_heads: h, head_dim: d, scale: 0.125, causal, mask: MaskKind::None, two_segments: false };
        let y = b.attention(q, k, v, None, None, cfg).unwrap();
        b.output("y", y);
        b.finish()
    };
    BenchCase {
        name: format!(
            "attention {h}x{d} q{lq} k{lk}{}{}",
            if causal { " causal" } else { "" },
            if sliced_qkv { ", q k v in qkv" } else { "" }
        ),
        flops: 4.0 * (h * d * lq * lk) as f64,
        bytes: 4.0 * ((lq + 2 * lk) * h * d + lq * h * d) as f64,
        weights: ws,
        graph,
        inputs: ins,
        gemm: None,
        cpu_ref: lq * lk <= 256 * 256,
    }
}

/// A causal 3×3×3 conv3d of the LTX VAE encoder (bf16 kernel, bias) over x [f, h, w, c] → c_out.
fn conv3d_case(f: usize, h: usize, w: usize, c: usize, c_out: usize) -> BenchCase {
    let mut rng = Rng::new(4);
    let mut ws = WeightStore::new();
    ws.insert_as("c.weight", DType::BF16, &[c_out, c, 3, 3, 3], &rng.normal_vec(c_out * c * 27, 0.02));
    ws.insert_f32("c.bias", &[c_out], rng.normal_vec(c_out, 0.1));
    let mut ins = Tensors::new();
    let cfg = Conv3dCfg { kernel: [3, 3, 3], stride: [1, 1, 1], pad_t: [2, 0], pad_h: [1, 1], pad_w: [1, 1], bias: true, residual: false };
    let graph = {
        let mut b = GraphBuilder::new(&ws);
        let x = input(&mut b, &mut ins, &mut rng, "x", &[f, h, w, c]);
        let y = b.conv3d(x, "c", c_out, cfg, None).unwrap();
        b.output("y", y);
        b.finish()
    };
    let m = f * h * w;
    BenchCase {
        name: format!("conv3d {f}x{h}x{w}x{c}->{c_out} k3"),
        flops: 2.0 * (m * c * 27 * c_out) as f64,
        bytes: (2 * c_out * c * 27 + 4 * m * (c + c_out)) as f64,
        weights: ws,
        graph,
        inputs: ins,
        gemm: None,
        cpu_ref: true,
    }
}

fn norm_case(rows: usize, d: usize) -> BenchCase {
    let mut rng = Rng::new(3);
    let mut ws = WeightStore::new();
    ws.insert_f32("w", &[d], rng.normal_vec(d, 0.1));
    let mut ins = Tensors::new();
    let graph = {
        let mut b = GraphBuilder::new(&ws);
        let x = input(&mut b, &mut ins, &mut rng, "x", &[rows, d]);
        let w = b.weight("w", &[d]).unwrap();
        let y = b.rms_norm(x, Some(w), d, 1e-6, true).unwrap();
        b.output("y", y);
        b.finish()
    };
    BenchCase {
        name: format!("rms_norm {rows}x{d}"),
        flops: 3.0 * (rows * d) as f64,
        bytes: 8.0 * (rows * d) as f64,
        weights: ws,
        graph,
        inputs: ins,
        gemm: None,
        cpu_ref: true,
    }
}

/// A case of one weightless op on one input x of `shape` (seeded by `seed`): `op` makes y.
fn one_op_case(
    name: String,
    seed: u64,
    shape: &[usize],
    flops: f64,
    bytes: f64,
    op: impl FnOnce(&mut GraphBuilder, Var) -> Var,
) -> BenchCase {
    let mut rng = Rng::new(seed);
    let ws = WeightStore::new();
    let mut ins = Tensors::new();
    let graph = {
        let mut b = GraphBuilder::new(&ws);
        let x = input(&mut b, &mut ins, &mut rng, "x", shape);
        let y = op(&mut b, x);
        b.output("y", y);
        b.finish()
    };
    BenchCase { name, flops, bytes, weights: ws, graph, inputs: ins, gemm: None, cpu_ref: true }
}

/// A channel slice of a fused projection (the delta rule's q of Qwen3.5-2B's [len, 6144] q/k/v
/// split: channels 2048 .. 4096): one strided copy, in vec4s where the strides allow, or (CPU
/// adapters) one block copy through a texture.
fn slice_case(len: usize, c: usize) -> BenchCase {
    let name = format!("slice {len}x{c} [c/3, 2c/3)");
    one_op_case(name, 12, &[1, len, c], 0.0, 8.0 * (len * c / 3) as f64, |b, x| b.slice(x, 2, c / 3, c / 3).unwrap())
}

/// Qwen3.5-2B's q-norm on a 90-token prompt: q sliced out of q_proj's [90, 8, 2·256] [q | gate]
/// output, normed per head; the slice is read in place (`Views::rows`), one dispatch. With
/// `copied`, the slice is also an output, so it is copied first and the norm reads a plain q
/// (the path before session 20; the output adds q's readback to the wall time, not to the
/// device time).
fn q_norm_case(len: usize, heads: usize, hd: usize, copied: bool) -> BenchCase {
    let mut rng = Rng::new(15);
    let ws = WeightStore::new();
    let mut ins = Tensors::new();
    let graph = {
        let mut b = GraphBuilder::new(&ws);
        let x = input(&mut b, &mut ins, &mut rng, "x", &[1, len, heads, 2 * hd]);
        let q = b.slice(x, 3, 0, hd).unwrap();
        let y = b.rms_norm(q, None, hd, 1e-6, false).unwrap();
        b.output("y", y);
        if copied {
            b.output("q", q);
        }
        b.finish()
    };
    let name = format!("rms_norm of q in [q | gate] {len}x{heads}x{hd}{}", if copied { ", q copied" } else { "" });
    let n = (len * heads * hd) as f64;
    BenchCase { name, flops: 3.0 * n, bytes: 8.0 * n, weights: ws, graph, inputs: ins, gemm: None, cpu_ref: true }
}

/// The vision tower's q rope at sgwam-2b's width (16 heads of 64, rotate-half over the whole
/// head) on `len` patch tokens: q sliced out of the qkv projection [len, 3·1024] and read in
/// place by the rope (`Views::rows`), one dispatch. Without `sliced`, the rope of a plain q.
fn vision_rope_case(len: usize, heads: usize, hd: usize, sliced: bool) -> BenchCase {
    let mut rng = Rng::new(16);
    let ws = WeightStore::new();
    let mut ins = Tensors::new();
    let d = heads * hd;
    let graph = {
        let mut b = GraphBuilder::new(&ws);
        let c = input(&mut b, &mut ins, &mut rng, "cos", &[1, len, hd / 2]);
        let s = input(&mut b, &mut ins, &mut rng, "sin", &[1, len, hd / 2]);
        let q = if sliced {
            let qkv = input(&mut b, &mut ins, &mut rng, "qkv", &[1, len, 3 * d]);
            b.slice(qkv, 2, 0, d).unwrap()
        } else {
            input(&mut b, &mut ins, &mut rng, "q", &[1, len, d])
        };
        let cfg = RopeCfg { pairing: RopePairing::Half, n_heads: heads, head_dim: hd, rot_offset: 0, rot_dims: hd };
        let y = b.rope(q, c, s, cfg).unwrap();
        b.output("y", y);
        b.finish()
    };
    let n = (len * d) as f64;
    BenchCase {
        name: if sliced { format!("rope of q in qkv {len}x{heads}x{hd}") } else { format!("rope {len}x{heads}x{hd}") },
        flops: 3.0 * n,
        bytes: 8.0 * n,
        weights: ws,
        graph,
        inputs: ins,
        gemm: None,
        cpu_ref: true,
    }
}

/// The sgwam-2b action expert's qk-norms (d = 1024 over 16 heads of 64, interleaved rope per
/// head folded in) on its 37 tokens, q and k read in place from one [len, 3·d] [q | k | v]:
/// `joint`, one RMSNorm over both (`self_qkv`: two weight rows, rows at two levels of strides),
/// else a norm each (the path before session 22), q and k then two outputs.
fn qk_norm_case(len: usize, heads: usize, hd: usize, joint: bool) -> BenchCase {
    let mut rng = Rng::new(17);
    let d = heads * hd;
    let mut ws = WeightStore::new();
    ws.insert_f32("a.norm_q.weight", &[d], rng.normal_vec(d, 0.5));
    ws.insert_f32("a.norm_k.weight", &[d], rng.normal_vec(d, 0.5));
    let mut ins = Tensors::new();
    let graph = {
        let mut b = GraphBuilder::new(&ws);
        let c = input(&mut b, &mut ins, &mut rng, "cos", &[1, len, hd / 2]);
        let sn = input(&mut b, &mut ins, &mut rng, "sin", &[1, len, hd / 2]);
        let qkv = input(&mut b, &mut ins, &mut rng, "qkv", &[1, len, 3 * d]);
        let cfg = RopeCfg { pairing: RopePairing::Interleaved, n_heads: heads, head_dim: hd, rot_offset: 0, rot_dims: hd };
        let names = ["a.norm_q.weight".to_string(), "a.norm_k.weight".to_string()];
        if joint {
            let w = b.weight_rows(&names, d).unwrap().unwrap();
            let qk = b.slice(qkv, 2, 0, 2 * d).unwrap();
            let qk = b.reshape(qk, &[1, len, 2, d]).unwrap();
            let y = b.rms_norm(qk, Some(w), d, 1e-5, false).unwrap();
            let y = b.reshape(y, &[1, len, 2 * d]).unwrap();
            let y = b.rope(y, c, sn, RopeCfg { n_heads: 2 * heads, ..cfg }).unwrap();
            b.output("qk", y);
        } else {
            for (j, out) in ["q", "k"].into_iter().enumerate() {
                let x = b.slice(qkv, 2, j * d, d).unwrap();
                let w = b.weight(&names[j], &[d]).unwrap();
                let y = b.rms_norm(x, Some(w), d, 1e-5, false).unwrap();
                let y = b.rope(y, c, sn, cfg).unwrap();
                b.output(out, y);
            }
        }
        b.finish()
    };
    let name = format!("rms_norm+rope of q and k in qkv {len}x{d}, {}", if joint { "one norm" } else { "two norms" });
    let n = (2 * len * d) as f64;
    BenchCase { name, flops: 9.0 * n, bytes: 8.0 * n, weights: ws, graph, inputs: ins, gemm: None, cpu_ref: true }
}

/// The action stream's [state ; action tokens] at sgwam-2b's width (1 + 36 rows of 1024): rebuilt
/// every denoising step, one dispatch for both parts (`concat_rows4`).
fn concat_case(tokens: usize, d: usize) -> BenchCase {
    let mut rng = Rng::new(14);
    let ws = WeightStore::new();
    let mut ins = Tensors::new();
    let graph = {
        let mut b = GraphBuilder::new(&ws);
        let state = input(&mut b, &mut ins, &mut rng, "state", &[1, 1, d]);
        let x = input(&mut b, &mut ins, &mut rng, "x", &[1, tokens, d]);
        let y = b.concat(&[state, x], 1).unwrap();
        b.output("y", y);
        b.finish()
    };
    let name = format!("concat [1x{d} ; {tokens}x{d}]");
    BenchCase { name, flops: 0.0, bytes: 8.0 * ((1 + tokens) * d) as f64, weights: ws, graph, inputs: ins, gemm: None, cpu_ref: true }
}

/// The head permute of an attention's q ([len, heads, d] -> [heads, len, d]): a vec4 copy with
/// both outer axes on the grid (`copy_rows4`).
fn permute_case(len: usize, heads: usize, d: usize) -> BenchCase {
    let name = format!("permute {len}x{heads}x{d} -> heads first");
    one_op_case(name, 13, &[1, len, heads, d], 0.0, 8.0 * (len * heads * d) as f64, |b, x| b.permute(x, &[0, 2, 1, 3]).unwrap())
}

/// One dispatch that does almost nothing (SiLU of 64 values): the device's floor for any single
/// kernel, which the launch-bound cases (the 9-row linear) sit close to.
fn launch_case() -> BenchCase {
    one_op_case("launch floor: silu 8x8".into(), 11, &[8, 8], 64.0, 512.0, |b, x| b.unary(x, Unary::Silu))
}

/// Gated DeltaNet's short causal conv (4 taps, SiLU) over the q/k/v channels of a Qwen3.5-2B
/// linear-attention layer (16 × 128 × 2 + 16 × 128) for a prompt of `len` tokens.
/// The Gated DeltaNet's conv at sgwam-2b's width over `len` tokens. With `extra` columns, its qkv
/// is read in place from the one [qkv | b | a] projection (`Views::rows`; 2 × 16 heads for b and
/// a at sgwam-2b), else a plain x.
fn conv1d_case(len: usize, c: usize, extra: usize) -> BenchCase {
    let mut rng = Rng::new(7);
    let mut ws = WeightStore::new();
    ws.insert_f32("w", &[c, 1, 4], rng.normal_vec(4 * c, 0.5));
    let mut ins = Tensors::new();
    let graph = {
        let mut b = GraphBuilder::new(&ws);
        let x = if extra > 0 {
            let proj = input(&mut b, &mut ins, &mut rng, "proj", &[1, len, c + extra]);
            b.slice(proj, 2, 0, c).unwrap()
        } else {
            input(&mut b, &mut ins, &mut rng, "x", &[1, len, c])
        };
        let w = b.weight("w", &[c, 1, 4]).unwrap();
        let y = b.causal_conv1d(x, w, true).unwrap();
        b.output("y", y);
        b.finish()
    };
    BenchCase {
        name: if extra > 0 { format!("causal_conv1d of qkv in [qkv | b | a] l{len} c{c}") } else { format!("causal_conv1d l{len} c{c}") },
        flops: 8.0 * (len * c) as f64,
        bytes: 8.0 * (len * c) as f64,
        weights: ws,
        graph,
        inputs: ins,
        gemm: None,
        cpu_ref: true,
    }
}

/// The sampler's loop tail at joint mode's shape (future latents [V, N_f, C] with a CFG velocity
/// [2V, N_f, C]): the per-token timestep sinusoid of the step and the Euler step with the CFG
/// combine, the two kernels the device loop adds per step.
fn sampler_case(v: usize, nf: usize, c: usize) -> BenchCase {
    let mut rng = Rng::new(5);
    let ws = WeightStore::new();
    let mut ins = Tensors::new();
    let sig = sgwam::sampler::action_sigmas(10, 5.0).unwrap();
    let graph = {
        let mut b = GraphBuilder::new(&ws);
        ins.insert("sigmas".into(), Tensor::new(&[sig.len()], sig.clone()).unwrap());
        let s = b.input("sigmas", &[sig.len()], DType::F32);
        ins.insert("w".into(), Tensor::new(&[1], vec![2.5]).unwrap());
        let w = b.input("w", &[1], DType::F32);
        let x = input(&mut b, &mut ins, &mut rng, "x", &[v, nf, c]);
        let vel = input(&mut b, &mut ins, &mut rng, "v", &[2 * v, nf, c]);
        let f = sgwam::model::ltx::timestep::sinusoid_freqs_constant(&mut b).unwrap();
        let t = b.timestep_sinusoid(s, f, 3, 1000.0, [v, 2 * nf], nf).unwrap();
        let y = b.euler_step(x, vel, s, Some(w), 3).unwrap();
        b.output("t", t);
        b.output("y", y);
        b.finish()
    };
    BenchCase {
        name: format!("sampler euler+cfg+sinusoid {v}x{nf}x{c}"),
        flops: (4 * v * nf * c + 2 * v * 2 * nf * 128 * 20) as f64,
        bytes: (4 * (4 * v * nf * c + v * 2 * nf * 256)) as f64,
        weights: ws,
        graph,
        inputs: ins,
        gemm: None,
        cpu_ref: true,
    }
}

fn median_time(mut f: impl FnMut(), min_runs: usize, budget: Duration) -> Duration {
    f(); // warm-up
    let mut t = vec![];
    let start = Instant::now();
    while t.len() < min_runs || (start.elapsed() < budget && t.len() < 50) {
        let s = Instant::now();
        f();
        t.push(s.elapsed());
    }
    t.sort();
    t[t.len() / 2]
}

/// Single-threaded blocked sgemm for y = x · Wᵀ (W [N, K] row-major).
struct Sgemm {
    m: usize,
    k: usize,
    n: usize,
    a: Vec<f32>,
    b: Vec<f32>,
    c: Vec<f32>,
}

impl Sgemm {
    fn new(m: usize, k: usize, n: usize) -> Self {
        let mut rng = Rng::new(4);
        Sgemm { m, k, n, a: rng.normal_vec(m * k, 1.0), b: rng.normal_vec(n * k, 1.0), c: vec![0f32; m * n] }
    }
    fn run(&mut self) {
        let (m, k, n) = (self.m, self.k, self.n);
        // B = Wᵀ via strides.
        unsafe {
            matrixmultiply::sgemm(
                m,
                k,
                n,
                1.0,
                self.a.as_ptr(),
                k as isize,
                1,
                self.b.as_ptr(),
                1,
                k as isize,
                0.0,
                self.c.as_mut_ptr(),
                n as isize,
                1,
            );
        }
    }
}

/// The median time of `a` and the median of the per-pair ratios t_b / t_a,
/// measured alternately: this machine's speed drifts by up to 2x over minutes,
/// and a pair taken back to back sees the same speed.
fn paired_times(mut a: impl FnMut(), mut b: impl FnMut(), min_pairs: usize, budget: Duration) -> (Duration, f64) {
    a();
    b();
    let (mut ta, mut r) = (vec![], vec![]);
    let start = Instant::now();
    while ta.len() < min_pairs || (start.elapsed() < budget && ta.len() < 50) {
        let s = Instant::now();
        a();
        let x = s.elapsed();
        let s = Instant::now();
        b();
        let y = s.elapsed();
        ta.push(x);
        r.push(y.as_secs_f64() / x.as_secs_f64());
    }
    ta.sort();
    r.sort_by(f64::total_cmp);
    (ta[ta.len() / 2], r[r.len() / 2])
}

fn cases(quick: bool) -> Vec<BenchCase> {
    let mut v = vec![linear_case(256, 2048, 6144, DType::F32, false), linear_case(256, 2048, 6144, DType::BF16, false)];
    if !quick {
        for m in [64, 1024] {
            v.push(linear_case(m, 2048, 6144, DType::BF16, false));
        }
        v.push(linear_case(37, 1024, 4096, DType::BF16, false));
    }
    v.push(linear_case(64, 256, 512, DType::F32, true));
    // Narrow: the tiny planner's Qwen3.5 MLP (2 × 312 tokens, 64 → 128), few columns per row.
    v.push(linear_case(624, 64, 128, DType::BF16, true));
    // Few rows: the action expert at batch 1 (9 tokens) with tiny widths (launch-bound) and
    // with 1024 → 4096, and one row (a single query).
    v.push(linear_case(9, 64, 128, DType::BF16, true));
    v.push(linear_case(9, 1024, 4096, DType::BF16, true));
    if !quick {
        v.push(linear_case(1, 1024, 4096, DType::BF16, true));
    }
    for lk in if quick { vec![128, 512] } else { vec![128, 512, 2048] } {
        v.push(attention_case(32, 64, if lk <= 512 { lk } else { 64 }, lk, false));
    }
    v.push(attention_case(16, 64, 37, 37 + 512, false));
    // The action expert's self-attention (37 tokens) on plain q, k, v and on slices of one qkv.
    v.push(attention_case(16, 64, 37, 37, false));
    v.push(attention_case_of(16, 64, 37, 37, false, true));
    // The 0.9.1 VAE's first block (128 channels) on one frame of 64 × 64.
    v.push(conv3d_case(1, 64, 64, 128, 128));
    v.push(norm_case(256, 2048));
    v.push(slice_case(256, 6144));
    v.push(q_norm_case(90, 8, 256, false));
    v.push(q_norm_case(90, 8, 256, true));
    v.push(vision_rope_case(784, 16, 64, false));
    v.push(vision_rope_case(784, 16, 64, true));
    // The tiny preset's vision heads (2 of 16): few heads to a token row.
    v.push(vision_rope_case(3136, 2, 16, false));
    v.push(concat_case(36, 1024));
    v.push(qk_norm_case(37, 16, 64, true));
    v.push(qk_norm_case(37, 16, 64, false));
    v.push(permute_case(256, 16, 128));
    v.push(conv1d_case(600, 6144, 0));
    v.push(conv1d_case(600, 6144, 32));
    v.push(sampler_case(2, 704, 128));
    v.push(launch_case());
    v
}

fn print_table(gpu: &WgpuBackend, quick: bool) {
    let default = gpu.variants;
    let naive = Variants { tiling: Tiling::Naive, ..default };
    println!("\nsgwam kernel table on {} (default variants: {})", gpu.gpu.adapter.name, default.describe());
    println!(
        "{:<34} {:>10} {:>9} {:>9} {:>10} {:>10} {:>10} {:>8} {:>9} {:>10}",
        "case", "ms/run", "GFLOP/s", "GB/s", "x naive", "x cpu-ref", "x sgemm", "disp", "dev ms", "dev x cpu"
    );
    // `SGWAM_BENCH_ONLY=substr` keeps the cases whose name contains it.
    let only = std::env::var("SGWAM_BENCH_ONLY").unwrap_or_default();
    for c in cases(quick).into_iter().filter(|c| c.name.contains(only.as_str())) {
        let mut exec = gpu.compile_exec(&c.graph, &c.weights).unwrap();
        // Against sgemm: alternate runs, ratio of each pair (see paired_times).
        let (t, tg) = match c.gemm {
            Some((m, k, n)) => {
                let mut sg = Sgemm::new(m, k, n);
                let (t, r) = paired_times(|| drop(exec.run(&c.inputs).unwrap()), || sg.run(), 5, Duration::from_secs(6));
                (t, Some(r))
            }
            None => (median_time(|| drop(exec.run(&c.inputs).unwrap()), 3, Duration::from_secs(3)), None),
        };
        let disp = exec.stats.dispatches;
        let mut nexec = gpu.with_variants(naive).compile_exec(&c.graph, &c.weights).unwrap();
        let tn = median_time(|| drop(nexec.run(&c.inputs).unwrap()), 1, Duration::from_secs(2));
        let tc = if c.cpu_ref {
            let mut e = CpuBackend.compile(&c.graph, &c.weights).unwrap();
            Some(median_time(|| drop(e.run(&c.inputs).unwrap()), 1, Duration::from_secs(2)))
        } else {
            None
        };
        let s = t.as_secs_f64();
        let fmt_ratio = |o: Option<Duration>| o.map(|o| format!("{:.2}", o.as_secs_f64() / s)).unwrap_or_else(|| "-".into());
        // Device time of the default variant's pass alone (timestamps, where the adapter has them):
        // the run above also writes the inputs and reads the outputs back, which is most of a
        // small kernel's time on lavapipe.
        let dev = device_time(gpu, &mut exec, &c.inputs);
        println!(
            "{:<34} {:>10.3} {:>9.2} {:>9.2} {:>10} {:>10} {:>10} {:>8} {:>9} {:>10}",
            c.name,
            s * 1e3,
            c.flops / s / 1e9,
            c.bytes / s / 1e9,
            fmt_ratio(Some(tn)),
            fmt_ratio(tc),
            tg.map(|r| format!("{r:.2}")).unwrap_or_else(|| "-".into()),
            disp,
            dev.map(|d| format!("{:.3}", d * 1e3)).unwrap_or_else(|| "-".into()),
            dev.zip(tc).map(|(d, tc)| format!("{:.2}", tc.as_secs_f64() / d)).unwrap_or_else(|| "-".into()),
        );
    }
    println!(
        "(ratios > 1: the wgpu default variant is faster; x sgemm = matrixmultiply time / wgpu time, single-threaded sgemm, \
         the median over runs taken alternately; dev ms = the pass's device time (timestamps), dev x cpu = CPU reference \
         time / that: the kernels without the input upload and the readback)\n"
    );
}

/// The GPU tiling's two attention kernels on the same shapes, one after the other: the flash
/// kernel (`attn_flash`, 64 queries a workgroup) against one workgroup per query (`attn_wg`), the
/// kernel it replaces from 64 queries on. Printed on every adapter; on a CPU adapter these are not
/// the kernels it runs (and they are not tuned to it).
fn print_gpu_attention(gpu: &WgpuBackend, quick: bool) {
    let gpu_tiling = Variants { tiling: Tiling::Gpu, ..gpu.variants };
    let only = std::env::var("SGWAM_BENCH_ONLY").unwrap_or_default();
    let shapes: &[(usize, usize, usize, bool)] =
        if quick { &[(128, 128, 64, false)] } else { &[(128, 128, 64, false), (512, 512, 64, true), (256, 256, 128, false)] };
    let cases: Vec<_> = shapes
        .iter()
        .map(|&(lq, lk, d, causal)| attention_case(1024 / d, d, lq, lk, causal)) // 16 heads at d = 64
        .filter(|c| c.name.contains(only.as_str()))
        .collect();
    if cases.is_empty() {
        return;
    }
    println!(
        "GPU-tiling attention on {}: attn_flash against attn_wg (device ms where timestamps exist, else wall ms)",
        gpu.gpu.adapter.name
    );
    println!("{:<34} {:>10} {:>10} {:>10}", "case", "flash ms", "wg ms", "x wg");
    for c in cases {
        let time = |flash: bool| pass_time(&gpu.with_variants(Variants { flash, ..gpu_tiling }), &c).0;
        let (tf, tw) = (time(true), time(false));
        println!("{:<34} {:>10.3} {:>10.3} {:>10.2}", c.name, tf * 1e3, tw * 1e3, tw / tf);
    }
    println!();
}

/// The action expert's norm → linear at sgwam-2b's width: `norm(x)(1 + scale) + shift` on
/// [1, len, d] (scale and shift rows of one AdaLN table, as `ada_values` cuts them), then a linear
/// d → n in bf16.
fn modulate_linear_case(len: usize, d: usize, n: usize) -> BenchCase {
    let mut rng = Rng::new(15);
    let mut ws = WeightStore::new();
    ws.insert_as("l.weight", DType::BF16, &[n, d], &rng.normal_vec(n * d, 0.02));
    let mut ins = Tensors::new();
    let graph = {
        let mut b = GraphBuilder::new(&ws);
        let x = input(&mut b, &mut ins, &mut rng, "x", &[1, len, d]);
        let ada = input(&mut b, &mut ins, &mut rng, "ada", &[1, 1, 6 * d]);
        let (scale, shift) = (b.slice(ada, 2, d, d).unwrap(), b.slice(ada, 2, 0, d).unwrap());
        let m = b.modulate(x, scale, shift, NormKind::Rms, 1e-6).unwrap();
        let y = b.linear(m, "l", n, false).unwrap();
        b.output("y", y);
        b.finish()
    };
    let name = format!("modulate+linear {len}x{d}x{n} bf16");
    let flops = (2 * len * d * n + 6 * len * d) as f64;
    BenchCase { name, flops, bytes: (2 * n * d + 8 * len * (d + n)) as f64, weights: ws, graph, inputs: ins, gemm: None, cpu_ref: true }
}

/// Qwen3.5's input norm before its layer's joined projection: RMSNorm (times 1 + w) over rows of
/// d, then a linear to n, bf16 weights; with the GPU tiling's fusions, one `linear_tiled` that
/// normalises x's rows as it loads them (`prologue.rs`).
fn norm_linear_case(rows: usize, d: usize, n: usize) -> BenchCase {
    let mut rng = Rng::new(18);
    let mut ws = WeightStore::new();
    ws.insert_as("l.weight", DType::BF16, &[n, d], &rng.normal_vec(n * d, 0.02));
    ws.insert_f32("norm.weight", &[d], rng.normal_vec(d, 0.1));
    let mut ins = Tensors::new();
    let graph = {
        let mut b = GraphBuilder::new(&ws);
        let x = input(&mut b, &mut ins, &mut rng, "x", &[1, rows, d]);
        let w = b.weight("norm.weight", &[d]).unwrap();
        let h = b.rms_norm(x, Some(w), d, 1e-6, true).unwrap();
        let y = b.linear(h, "l", n, false).unwrap();
        b.output("y", y);
        b.finish()
    };
    let name = format!("rms_norm+linear {rows}x{d}x{n} bf16");
    let flops = (2 * rows * d * n + 4 * rows * d) as f64;
    BenchCase {
        name,
        flops,
        bytes: (2 * n * d + 4 * d + 8 * rows * (d + n)) as f64,
        weights: ws,
        graph,
        inputs: ins,
        gemm: None,
        cpu_ref: true,
    }
}

/// The action expert's output head and Euler step at sgwam-2b's width, without CFG: a linear
/// over [state ; actions] rows (1 + `tokens`) × d → a, its action rows as the velocity of one
/// Euler step; with the GPU tiling's fusions, one `linear_tiled` that stores the step
/// (`epilogue.rs`, `EulerFold`).
fn euler_linear_case(tokens: usize, d: usize, a: usize) -> BenchCase {
    let mut rng = Rng::new(19);
    let mut ws = WeightStore::new();
    ws.insert_as("l.weight", DType::BF16, &[a, d], &rng.normal_vec(a * d, 0.03));
    ws.insert_f32("l.bias", &[a], rng.normal_vec(a, 0.1));
    let mut ins = Tensors::new();
    let graph = {
        let mut b = GraphBuilder::new(&ws);
        let h = input(&mut b, &mut ins, &mut rng, "h", &[1, 1 + tokens, d]);
        let x = input(&mut b, &mut ins, &mut rng, "x", &[1, tokens, a]);
        let sigma = input(&mut b, &mut ins, &mut rng, "sigma", &[11]);
        let y = b.linear(h, "l", a, true).unwrap();
        let v = b.slice(y, 1, 1, tokens).unwrap();
        let x = b.euler_step(x, v, sigma, None, 4).unwrap();
        b.output("x", x);
        b.finish()
    };
    let name = format!("euler+linear {}x{d}x{a} bf16", 1 + tokens);
    let flops = (2 * (1 + tokens) * d * a + 2 * tokens * a) as f64;
    BenchCase {
        name,
        flops,
        bytes: (2 * a * d + 4 * (1 + tokens) * d + 12 * tokens * a) as f64,
        weights: ws,
        graph,
        inputs: ins,
        gemm: None,
        cpu_ref: true,
    }
}

/// The action stream's `[state ; action_in(actions)]` at sgwam-2b's width: the 36 action tokens
/// (from 32 action dims) after the state token, rebuilt every denoising step.
fn concat_linear_case(tokens: usize, a: usize, d: usize) -> BenchCase {
    let mut rng = Rng::new(16);
    let mut ws = WeightStore::new();
    ws.insert_as("l.weight", DType::BF16, &[d, a], &rng.normal_vec(d * a, 0.1));
    ws.insert_f32("l.bias", &[d], rng.normal_vec(d, 0.1));
    let mut ins = Tensors::new();
    let graph = {
        let mut b = GraphBuilder::new(&ws);
        let state = input(&mut b, &mut ins, &mut rng, "state", &[1, 1, d]);
        let x = input(&mut b, &mut ins, &mut rng, "x", &[1, tokens, a]);
        let y = b.linear(x, "l", d, true).unwrap();
        let c = b.concat(&[state, y], 1).unwrap();
        let out = b.affine(c, 1.0, 0.5);
        b.output("y", out);
        b.finish()
    };
    let name = format!("[1x{d} ; linear {tokens}x{a}x{d}] bf16");
    let flops = (2 * tokens * a * d) as f64;
    BenchCase { name, flops, bytes: (2 * a * d + 8 * (tokens + 1) * d) as f64, weights: ws, graph, inputs: ins, gemm: None, cpu_ref: true }
}

/// Qwen3.5's SwiGLU MLP before its down projection: silu(x W_gateᵀ) ⊙ (x W_upᵀ), rows × k → n,
/// bf16 weights; with the GPU tiling's fusions, one `linear_tiled_pair` (`glu_pair.rs`).
fn glu_pair_case(rows: usize, k: usize, n: usize) -> BenchCase {
    let mut rng = Rng::new(17);
    let mut ws = WeightStore::new();
    for part in ["gate", "up"] {
        ws.insert_as(&format!("{part}.weight"), DType::BF16, &[n, k], &rng.normal_vec(n * k, 0.05));
    }
    let mut ins = Tensors::new();
    let graph = {
        let mut b = GraphBuilder::new(&ws);
        let x = input(&mut b, &mut ins, &mut rng, "x", &[1, rows, k]);
        let g = b.linear(x, "gate", n, false).unwrap();
        let u = b.linear(x, "up", n, false).unwrap();
        let y = b.glu(g, u, Unary::Silu).unwrap();
        b.output("y", y);
        b.finish()
    };
    let name = format!("silu(gate) * up {rows}x{k}x{n} bf16");
    let flops = (4 * rows * k * n) as f64;
    BenchCase { name, flops, bytes: (4 * k * n + 4 * rows * (k + n)) as f64, weights: ws, graph, inputs: ins, gemm: None, cpu_ref: true }
}

/// The GPU tiling's linear with a modulate or a norm folded in (`prologue.rs`), a concat or an
/// Euler step folded in (`epilogue.rs`) or a GLU's gate linear beside it (`glu_pair.rs`) against the
/// same ops with the fusions off (`Variants::linear_fusions`), on the same shapes one after the
/// other: dispatches and device time. Printed on every adapter; on a CPU adapter these are not the kernels it runs (and they are
/// not tuned to it), so only the dispatch count there says what a GPU's launch-bound step saves.
fn print_gpu_fusions(gpu: &WgpuBackend) {
    // As `SGWAM_KERNELS=gpu` picks them: no CPU-adapter textures or device copies.
    let gpu_tiling = Variants { tiling: Tiling::Gpu, textures: false, copies: false, ..gpu.variants };
    let only = std::env::var("SGWAM_BENCH_ONLY").unwrap_or_default();
    let mut cases: Vec<_> = [(37, 1024, 3072), (37, 1024, 4096)].into_iter().map(|(len, d, n)| modulate_linear_case(len, d, n)).collect();
    cases.push(concat_linear_case(36, 32, 1024));
    cases.push(glu_pair_case(64, 1024, 3072));
    cases.push(norm_linear_case(64, 1024, 3072));
    cases.push(euler_linear_case(36, 1024, 32));
    cases.retain(|c| c.name.contains(only.as_str()));
    if cases.is_empty() {
        return;
    }
    println!(
        "GPU-tiling linear fusions on {}: folded into the linear against apart (device ms where timestamps exist, else wall ms)",
        gpu.gpu.adapter.name
    );
    println!("{:<34} {:>10} {:>10} {:>10} {:>10} {:>10}", "case", "folded ms", "apart ms", "x apart", "disp", "disp apart");
    for c in cases {
        let run = |linear_fusions: bool| pass_time(&gpu.with_variants(Variants { linear_fusions, ..gpu_tiling }), &c);
        let ((tf, df), (ta, da)) = (run(true), run(false));
        println!("{:<34} {:>10.3} {:>10.3} {:>10.2} {:>10} {:>10}", c.name, tf * 1e3, ta * 1e3, ta / tf, df, da);
    }
    println!();
}

/// `SGWAM_BENCH_ROW_BLOCKS=MxKxN,...` (`SGWAM_BENCH_ROW_BLOCKS_DTYPE=f32`, else bf16): the
/// device time of each shape's texture linear on every row block (`SGWAM_TEX_ROW_BLOCK`), and of a
/// 64-value SiLU (the launch floor), the median of 9 rounds that alternate them; the data behind
/// the row-block costs in `kernels/linear.rs`, to measure them again on another CPU.
fn print_row_blocks(gpu: &WgpuBackend, spec: &str) {
    let dt = if std::env::var("SGWAM_BENCH_ROW_BLOCKS_DTYPE").as_deref() == Ok("f32") { DType::F32 } else { DType::BF16 };
    let blocks = sgwam::backend::wgpu::kernels::linear::texture_row_blocks(dt);
    println!(
        "\ntexture linear row blocks on {} ({} weights), device ms, the median of 9 alternating rounds",
        gpu.gpu.adapter.name,
        dt.name()
    );
    let head: String = blocks.iter().map(|r| format!("{:>9}", format!("R{r}"))).collect();
    println!("{:<20} {:>9}{head} {:>9}", "m x k x n", "cpu ref", "floor");
    let floor = launch_case();
    let mut floor_exec = gpu.compile_exec(&floor.graph, &floor.weights).unwrap();
    for shape in spec.split(',') {
        let dims: Vec<usize> = shape.trim().split('x').filter_map(|d| d.parse().ok()).collect();
        let [m, k, n] = dims[..] else { panic!("SGWAM_BENCH_ROW_BLOCKS: {shape:?} is not MxKxN") };
        let c = linear_case(m, k, n, dt, true);
        let mut execs: Vec<_> = blocks
            .iter()
            .map(|r| {
                std::env::set_var("SGWAM_TEX_ROW_BLOCK", r.to_string());
                gpu.compile_exec(&c.graph, &c.weights).unwrap()
            })
            .collect();
        std::env::remove_var("SGWAM_TEX_ROW_BLOCK");
        let mut t = vec![vec![]; blocks.len() + 1];
        for _ in 0..9 {
            for (ti, e) in t.iter_mut().zip(execs.iter_mut()) {
                ti.push(device_time(gpu, e, &c.inputs).expect("the row-block sweep needs timestamps"));
            }
            t[blocks.len()].push(device_time(gpu, &mut floor_exec, &floor.inputs).unwrap());
        }
        let mut cpu = CpuBackend.compile(&c.graph, &c.weights).unwrap();
        let cpu_s = median_time(|| drop(cpu.run(&c.inputs).unwrap()), 20, Duration::from_millis(500)).as_secs_f64();
        let mut ms: Vec<f64> = t
            .iter_mut()
            .map(|v| {
                v.sort_by(f64::total_cmp);
                v[v.len() / 2] * 1e3
            })
            .collect();
        let fl = ms.pop().unwrap();
        let cols: String = ms.iter().map(|v| format!("{v:>9.3}")).collect();
        println!("{:<20} {:>9.3}{cols} {fl:>9.3}", format!("{m}x{k}x{n}"), cpu_s * 1e3);
    }
}

/// Case `c` compiled on `be` and run once: then its pass's device time (s) where the adapter has
/// timestamps, else the median wall time of a run; and its dispatches.
fn pass_time(be: &WgpuBackend, c: &BenchCase) -> (f64, usize) {
    let mut exec = be.compile_exec(&c.graph, &c.weights).unwrap();
    drop(exec.run(&c.inputs).unwrap());
    let t = device_time(be, &mut exec, &c.inputs)
        .unwrap_or_else(|| median_time(|| drop(exec.run(&c.inputs).unwrap()), 3, Duration::from_secs(3)).as_secs_f64());
    (t, exec.stats.dispatches)
}

/// The median device time (s) of `exec`'s pass over a few runs, where the adapter has timestamps.
fn device_time(gpu: &WgpuBackend, exec: &mut impl Executable, inputs: &Tensors) -> Option<f64> {
    if !gpu.time_device(true) {
        return None;
    }
    let mut ns: Vec<u64> = (0..5)
        .map(|_| {
            let before = gpu.device_counters().unwrap().gpu_ns;
            drop(exec.run(inputs).unwrap());
            gpu.device_counters().unwrap().gpu_ns - before
        })
        .collect();
    gpu.time_device(false);
    ns.sort();
    Some(ns[ns.len() / 2] as f64 * 1e-9)
}

fn criterion_benches(c: &mut Criterion) {
    let quick = std::env::var("SGWAM_BENCH_QUICK").is_ok();
    let gpu = WgpuBackend::open(None).expect("a wgpu adapter");
    if let Ok(spec) = std::env::var("SGWAM_BENCH_ROW_BLOCKS") {
        print_row_blocks(&gpu, &spec);
        return;
    }
    if std::env::var("SGWAM_BENCH_FUSIONS").is_ok_and(|v| v == "1") {
        print_gpu_fusions(&gpu);
        return;
    }
    print_table(&gpu, quick);
    print_gpu_attention(&gpu, quick);
    print_gpu_fusions(&gpu);
    let mut g = c.benchmark_group("kernels");
    g.sample_size(10).measurement_time(Duration::from_secs(3)).warm_up_time(Duration::from_millis(500));
    for case in cases(true) {
        let mut exec = gpu.compile_exec(&case.graph, &case.weights).unwrap();
        g.throughput(criterion::Throughput::Elements(case.flops as u64));
        g.bench_function(&case.name, |b| b.iter(|| exec.run(&case.inputs).unwrap()));
    }
    g.finish();
}

criterion_group!(benches, criterion_benches);

fn main() {
    // First: the CPU adapter's vector width (an environment variable the driver reads).
    sgwam::backend::wgpu::device::prefer_wide_cpu_vectors();
    benches();
    Criterion::default().configure_from_args().final_summary();
}
