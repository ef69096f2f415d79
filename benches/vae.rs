//! LTX-Video VAE benches: one conv3d layer per kernel variant (FLOP/s as elements/s);
//! encode at 256×256 with the tiny golden VAE (wgpu and the
//! CPU reference, for the ratio) and a mid-size random 0.9.1-layout VAE (wgpu),
//! with dispatches per encode, conv GFLOP/s and device memory (planned
//! activations + uploaded weights). Before the timed part it prints a memory
//! report: the mid-size encode at 256×256 and the 2-latent-frame (9-frame) decode
//! at 256×256 under the device's binding limit and under forced smaller limits
//! (8 MiB, a quarter of the largest untiled value; run once each, tiled checked
//! against untiled), and the plans of the published
//! 0.9.1 / 0.9.5 layouts (shapes only, not run).
//!
//! `cargo bench --bench vae -- --warm-up-time 1 --measurement-time 2`
//! (`SGWAM_VAE_BENCH_QUICK=1` skips the one-shot decode runs of the report;
//! `SGWAM_VAE_BENCH_FULL=1` first times the published 0.9.1 encode of 9 frames
//! at 256 × 256 on wgpu, the shape of `benches/torch_compare.py --full-vae`).

mod common;

use std::path::Path;
use std::time::Instant;

use criterion::{criterion_group, Criterion};
use sgwam::backend::cpu::CpuBackend;
use sgwam::backend::wgpu::{plan, WgpuBackend};
use sgwam::backend::{Backend, Executable};
use sgwam::graph::{Graph, Op};
use sgwam::model::ltx_vae::{LtxVae, LtxVaeConfig, VaeGraph};
use sgwam::tensor::Tensors;
use sgwam::tensor::{compare, DType, Rng, Tensor};

const MIB: f64 = (1u64 << 20) as f64;

fn tiny() -> LtxVae {
    LtxVae::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("kernels_tests/golden/ltx_vae/tiny_091")).expect("tiny_091 golden VAE")
}

fn mid() -> LtxVae {
    LtxVae::random(LtxVaeConfig::mid_091(), 1, DType::BF16).expect("mid-size VAE")
}

fn frames(shape: &[usize], seed: u64) -> Tensor {
    let mut rng = Rng::new(seed);
    let n = shape.iter().product();
    Tensor::new(shape, (0..n).map(|_| rng.uniform() * 2.0 - 1.0).collect()).unwrap()
}

/// Multiply-adds ×2 of every conv3d in the graph.
fn conv_flops(g: &Graph) -> f64 {
    g.nodes
        .iter()
        .filter_map(|n| match &n.op {
            Op::Conv3d(c) => {
                let cin = g.nodes[n.inputs[0]].shape[3] as f64;
                Some(2.0 * n.shape.iter().product::<usize>() as f64 * cin * c.kernel.iter().product::<usize>() as f64)
            }
            _ => None,
        })
        .sum()
}

/// Planned activation bytes and weight bytes of a graph without a device (weights as
/// uploaded: linear/conv kernels keep their dtype, elementwise weights widened to f32).
fn planned_bytes(g: &Graph, vae: &LtxVae) -> (u64, u64) {
    let mut w = 0u64;
    let mut seen = std::collections::BTreeSet::new();
    for n in &g.nodes {
        if let Op::Weight { name, for_linear, .. } = &n.op {
            if seen.insert(name.clone()) {
                let t = vae.weights.get(name).unwrap();
                w += if *for_linear { (t.nbytes() as u64).next_multiple_of(16) } else { (t.numel() as u64 * 4).next_multiple_of(16) };
            }
        }
    }
    (plan::plan(g).peak_bytes(), w)
}

fn inputs_for(g: &VaeGraph, full: &Tensor, channels_first: bool) -> Tensors {
    // Slices the rows of `full` ([1, C, F, H, W]) for each input band.
    let (c, f, h, w) = (full.shape[1], full.shape[2], full.shape[3], full.shape[4]);
    let x = full.f32().unwrap();
    let mut ins = Tensors::new();
    let mut r0 = 0;
    for (name, &n) in g.inputs.iter().zip(&g.input_rows) {
        let mut d = vec![];
        if channels_first {
            for cf in 0..c * f {
                d.extend_from_slice(&x[(cf * h + r0) * w..(cf * h + r0 + n) * w]);
            }
            ins.insert(name.clone(), Tensor::new(&[c, f, n, w], d).unwrap());
        } else {
            for ff in 0..f {
                for y in r0..r0 + n {
                    for xx in 0..w {
                        for ch in 0..c {
                            d.push(x[((ch * f + ff) * h + y) * w + xx]);
                        }
                    }
                }
            }
            ins.insert(name.clone(), Tensor::new(&[f, n, w, c], d).unwrap());
        }
        r0 += n;
    }
    ins
}

fn report(gpu: &WgpuBackend) {
    let limit = gpu.gpu.max_binding();
    println!("== LTX VAE memory report on {} (max storage binding {} MiB) ==", gpu.name(), limit >> 20);
    let quick = std::env::var("SGWAM_VAE_BENCH_QUICK").is_ok();
    let vae = mid();
    let x = frames(&[1, 3, 1, 256, 256], 7);
    // Encode 256×256, one frame: device limit vs forced 8 MiB.
    let mut first: Option<Tensor> = None;
    let quarter = vae.encoder_graph([1, 256, 256], limit).unwrap().plan.max_value_bytes / 4;
    for (label, lim) in [("device limit".to_string(), limit), (format!("forced {quarter} B"), quarter)] {
        let g = vae.encoder_graph([1, 256, 256], lim).unwrap();
        let mut e = gpu.compile_exec(&g.graph, &vae.weights).unwrap();
        let ins = inputs_for(&g, &x, true);
        let t = Instant::now();
        let out = e.run(&ins).unwrap().remove("latent").unwrap();
        let dt = t.elapsed().as_secs_f64();
        let s = &e.stats;
        println!(
            "mid encode 1×256×256 [{label}]: {} band(s), largest value {:.2} MiB ({}), activations {:.2} MiB + weights {:.2} MiB = {:.2} MiB, {} dispatches, {:.2} s ({:.2} conv GFLOP/s)",
            g.plan.bands(),
            g.plan.max_value_bytes as f64 / MIB,
            g.plan.max_value,
            s.peak_activation_bytes as f64 / MIB,
            s.weight_bytes as f64 / MIB,
            (s.peak_activation_bytes + s.weight_bytes) as f64 / MIB,
            s.dispatches,
            dt,
            conv_flops(&g.graph) / dt / 1e9
        );
        match &first {
            None => first = Some(out),
            Some(f) => println!("  tiled vs untiled max_rel {:.3e}", compare(out.f32().unwrap(), f.f32().unwrap()).max_rel),
        }
    }
    // Decode 2 latent frames → 9 frames at 256×256.
    let z = frames(&[1, 128, 2, 8, 8], 8);
    let mut first: Option<Tensor> = None;
    let quarter = vae.decoder_graph([2, 8, 8], false, limit).unwrap().plan.max_value_bytes / 4;
    for (label, lim) in
        [("device limit".to_string(), limit), ("forced 8 MiB".to_string(), 8 << 20), (format!("forced {quarter} B"), quarter)]
    {
        let g = vae.decoder_graph([2, 8, 8], false, lim).unwrap();
        let mut e = gpu.compile_exec(&g.graph, &vae.weights).unwrap();
        let mut ins = inputs_for(&g, &z, false);
        let proj = sgwam::model::ltx_vae::decoder::timestep_proj(0.05 * vae.timestep_scale_multiplier.unwrap());
        ins.insert("timestep_proj".into(), Tensor::new(&[1, 256], proj).unwrap());
        let s = e.stats.clone();
        let line = format!(
            "mid decode 2×8×8 → 9×256×256 [{label}]: {} band(s), largest value {:.2} MiB ({}), activations {:.2} MiB + weights {:.2} MiB = {:.2} MiB, {} dispatches",
            g.plan.bands(),
            g.plan.max_value_bytes as f64 / MIB,
            g.plan.max_value,
            s.peak_activation_bytes as f64 / MIB,
            s.weight_bytes as f64 / MIB,
            (s.peak_activation_bytes + s.weight_bytes) as f64 / MIB,
            s.dispatches
        );
        if quick {
            println!("{line} (not run: quick)");
            continue;
        }
        let t = Instant::now();
        let out = e.run(&ins).unwrap();
        let dt = t.elapsed().as_secs_f64();
        println!("{line}, {:.2} s ({:.2} conv GFLOP/s)", dt, conv_flops(&g.graph) / dt / 1e9);
        // Stack bands along H for the comparison.
        let mut v = vec![];
        for name in &g.outputs {
            v.push(out[name].clone());
        }
        let joined: Vec<f32> = {
            let (c, f, w) = (v[0].shape[0], v[0].shape[1], v[0].shape[3]);
            let h: usize = v.iter().map(|t| t.shape[2]).sum();
            let mut d = vec![0f32; c * f * h * w];
            let mut r0 = 0;
            for t in &v {
                let n = t.shape[2];
                for cf in 0..c * f {
                    d[(cf * h + r0) * w..(cf * h + r0 + n) * w].copy_from_slice(&t.f32().unwrap()[cf * n * w..(cf + 1) * n * w]);
                }
                r0 += n;
            }
            d
        };
        let joined = Tensor::new(&[joined.len()], joined).unwrap();
        match &first {
            None => first = Some(joined),
            Some(f) => println!("  tiled vs untiled max_rel {:.3e}", compare(joined.f32().unwrap(), f.f32().unwrap()).max_rel),
        }
    }
    // The published layouts, planned only (not run): bf16 weights.
    for (name, cfg) in [("0.9.1", LtxVaeConfig::ltx_091()), ("0.9.5", LtxVaeConfig::ltx_095())] {
        let v = LtxVae::shapes_only(cfg, DType::BF16).unwrap();
        for (what, g) in [
            ("encode 1×256×256", v.encoder_graph([1, 256, 256], limit).unwrap()),
            ("encode 9×256×256", v.encoder_graph([9, 256, 256], limit).unwrap()),
            ("decode 2×8×8", v.decoder_graph([2, 8, 8], false, limit).unwrap()),
        ] {
            let (a, w) = planned_bytes(&g.graph, &v);
            println!(
                "published {name} {what} (planned, not run): {} band(s), largest value {:.2} MiB, activations {:.1} MiB + weights {:.1} MiB = {:.1} MiB, {:.1} conv GFLOP",
                g.plan.bands(),
                g.plan.max_value_bytes as f64 / MIB,
                a as f64 / MIB,
                w as f64 / MIB,
                (a + w) as f64 / MIB,
                conv_flops(&g.graph) / 1e9
            );
        }
    }
}

/// One conv3d layer of the mid-size encoder (3×3×3, 32 → 32 channels at 64×64) on every
/// kernel variant, as FLOP/s.
fn bench_conv(c: &mut Criterion, gpu: &WgpuBackend) {
    use sgwam::graph::{Conv3dCfg, GraphBuilder};
    use sgwam::weights::WeightStore;
    let (f, h, w, cin, cout) = (1, 64, 64, 32, 32);
    let mut rng = Rng::new(2);
    let mut ws = WeightStore::new();
    ws.insert_as("c.conv.weight", DType::BF16, &[cout, cin, 3, 3, 3], &rng.normal_vec(cout * cin * 27, 0.05));
    ws.insert_as("c.conv.bias", DType::F32, &[cout], &rng.normal_vec(cout, 0.1));
    let mut b = GraphBuilder::new(&ws);
    let x = b.input("x", &[f, h, w, cin], DType::F32);
    let cfg = Conv3dCfg { kernel: [3, 3, 3], stride: [1, 1, 1], pad_t: [2, 0], pad_h: [1, 1], pad_w: [1, 1], bias: true, residual: false };
    let y = b.conv3d(x, "c.conv", cout, cfg, None).unwrap();
    b.output("y", y);
    let g = b.finish();
    let mut ins = Tensors::new();
    ins.insert("x".into(), Tensor::new(&[f, h, w, cin], rng.normal_vec(f * h * w * cin, 1.0)).unwrap());
    let mut grp = c.benchmark_group("conv3d_64x64_32to32");
    grp.sample_size(10);
    grp.throughput(criterion::Throughput::Elements(conv_flops(&g) as u64));
    for v in sgwam::backend::wgpu::Variants::all_supported(gpu.gpu.features).into_iter().filter(|v| !v.f16) {
        let mut e = gpu.with_variants(v).compile_exec(&g, &ws).unwrap();
        e.run(&ins).unwrap();
        grp.bench_function(format!("wgpu {}", v.describe()), |bch| bch.iter(|| e.run(&ins).unwrap()));
    }
    let mut cpu = CpuBackend.compile(&g, &ws).unwrap();
    grp.bench_function("cpu_reference", |bch| bch.iter(|| cpu.run(&ins).unwrap()));
    grp.finish();
}

/// `SGWAM_VAE_BENCH_FULL=1`: the published 0.9.1 encoder (random bf16 weights) on 9 frames of
/// 256 × 256 on wgpu, the shape `benches/torch_compare.py --full-vae` times in PyTorch: compile,
/// a first run, then `SGWAM_VAE_BENCH_RUNS` (2) timed runs; the median.
fn full_encode(gpu: &WgpuBackend) {
    let t = Instant::now();
    let vae = LtxVae::random(LtxVaeConfig::ltx_091(), 5, DType::BF16).expect("0.9.1 VAE");
    let init_s = t.elapsed().as_secs_f64();
    let g = vae.encoder_graph([9, 256, 256], gpu.gpu.max_binding()).unwrap();
    let ins = inputs_for(&g, &frames(&[1, 3, 9, 256, 256], 9), true);
    let t = Instant::now();
    let mut e = gpu.compile_exec(&g.graph, &vae.weights).unwrap();
    let compile_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let first = e.run(&ins).unwrap();
    let first_s = t.elapsed().as_secs_f64();
    for (name, v) in &first {
        assert!(v.f32().unwrap().iter().all(|x| x.is_finite()), "0.9.1 encode output {name} is not finite");
    }
    let (runs, med) = common::median_warm_runs("SGWAM_VAE_BENCH_RUNS", first_s, || drop(e.run(&ins).unwrap()));
    println!(
        "published 0.9.1 encode 9×256×256 on {}: random init {init_s:.1} s, compile + upload {compile_s:.1} s, first run {first_s:.2} s, \
         median of {runs} warm runs {med:.2} s ({:.2} conv GFLOP/s), {} dispatches, activations {:.0} MiB + weights {:.0} MiB",
        gpu.name(),
        conv_flops(&g.graph) / med / 1e9,
        e.stats.dispatches,
        e.stats.peak_activation_bytes as f64 / MIB,
        e.stats.weight_bytes as f64 / MIB
    );
    // Where the time goes: one more run with each dispatch timed (adapters with timestamps).
    if let Some(table) = common::profiled_run(gpu, "encode", || drop(e.run(&ins).unwrap())) {
        print!("{table}");
    }
}

fn bench(c: &mut Criterion) {
    let gpu = WgpuBackend::open(None).expect("a wgpu adapter");
    if std::env::var("SGWAM_VAE_BENCH_FULL").is_ok() {
        full_encode(&gpu);
    }
    report(&gpu);
    bench_conv(c, &gpu);
    let mut grp = c.benchmark_group("ltx_vae_encode_256");
    grp.sample_size(10);
    let x = frames(&[1, 3, 1, 256, 256], 3);
    for (label, vae) in [("tiny_091", tiny()), ("mid_091", mid())] {
        let g = vae.encoder_graph([1, 256, 256], gpu.gpu.max_binding()).unwrap();
        let ins = inputs_for(&g, &x, true);
        let mut e = gpu.compile_exec(&g.graph, &vae.weights).unwrap();
        e.run(&ins).unwrap();
        let before = e.counters();
        e.run(&ins).unwrap();
        let d = e.counters() - before;
        println!(
            "{label} encode 256×256 wgpu: {} dispatches/encode, {} submits, {} creations on a warm run, {:.2} GFLOP conv, activations {:.2} MiB + weights {:.2} MiB",
            d.dispatches,
            d.submits,
            d.creations(),
            conv_flops(&g.graph) / 1e9,
            e.stats.peak_activation_bytes as f64 / MIB,
            e.stats.weight_bytes as f64 / MIB
        );
        grp.bench_function(format!("{label}/wgpu"), |bch| bch.iter(|| e.run(&ins).unwrap()));
        if label == "tiny_091" {
            let mut cpu = CpuBackend.compile(&g.graph, &vae.weights).unwrap();
            grp.bench_function(format!("{label}/cpu_reference"), |bch| bch.iter(|| cpu.run(&ins).unwrap()));
        }
    }
    grp.finish();
}

criterion_group!(benches, bench);
// criterion_main!, with the CPU adapter's vector width chosen first (an environment variable the
// driver reads, set before any thread starts).
fn main() {
    sgwam::backend::wgpu::device::prefer_wide_cpu_vectors();
    benches();
    Criterion::default().configure_from_args().final_summary();
}
