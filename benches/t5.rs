//! T5 encoder forward on wgpu at the tiny preset and a mid size (d_model 512,
//! 8 layers, 8 × 64 heads, FFN 1024, L = 128, bf16 weights): time per forward,
//! tokens/s, dispatches and submits per forward, and the ratio to the CPU
//! reference backend (timed outside criterion: a few runs, or one at mid size).
//!
//! `cargo bench --bench t5 -- --warm-up-time 1 --measurement-time 2`

use std::time::Instant;

use criterion::{criterion_group, Criterion, Throughput};
use sgwam::backend::cpu::CpuBackend;
use sgwam::backend::wgpu::WgpuBackend;
use sgwam::backend::{Backend, Executable};
use sgwam::graph::GraphBuilder;
use sgwam::model::t5::{self, T5Config};
use sgwam::tensor::{DType, Rng};

fn mid() -> T5Config {
    T5Config { vocab_size: 1000, d_model: 512, d_kv: 64, num_heads: 8, d_ff: 1024, num_layers: 8, max_length: 128, ..T5Config::xxl() }
}

fn bench(c: &mut Criterion) {
    let be = WgpuBackend::open(None).expect("a wgpu adapter (lavapipe on CPU-only machines)");
    let mut group = c.benchmark_group("t5_encoder");
    group.sample_size(10);
    for (name, cfg, dtype, cpu_runs) in [("tiny", T5Config::tiny(), DType::F32, 5), ("mid_d512_l8", mid(), DType::BF16, 1)] {
        let l = cfg.max_length;
        let ws = t5::random_weights(&cfg, 1, dtype).unwrap();
        let graph = {
            let mut b = GraphBuilder::new(&ws);
            t5::build_graph(&mut b, &cfg, 1, l).unwrap();
            b.finish()
        };
        // Instruction-like ids: 3/4 real tokens, EOS, pads.
        let mut rng = Rng::new(3);
        let real = (3 * l / 4).max(1) - 1;
        let ids: Vec<i32> = (0..l)
            .map(|i| {
                if i < real {
                    2 + rng.below(cfg.vocab_size - 2) as i32
                } else if i == real {
                    1
                } else {
                    0
                }
            })
            .collect();
        let mask: Vec<f32> = (0..l).map(|i| if i <= real { 1.0 } else { 0.0 }).collect();
        let inputs = t5::graph_inputs(&cfg, 1, &ids, &mask).unwrap();

        let mut exec = be.compile_exec(&graph, &ws).unwrap();
        exec.run(&inputs).unwrap(); // warm
        let before = exec.counters();
        exec.run(&inputs).unwrap();
        let per_run = exec.counters() - before;
        let t0 = Instant::now();
        let n_gpu = 3;
        for _ in 0..n_gpu {
            exec.run(&inputs).unwrap();
        }
        let gpu_s = t0.elapsed().as_secs_f64() / n_gpu as f64;

        let mut cpu = CpuBackend.compile(&graph, &ws).unwrap();
        let t0 = Instant::now();
        for _ in 0..cpu_runs {
            cpu.run(&inputs).unwrap();
        }
        let cpu_s = t0.elapsed().as_secs_f64() / cpu_runs as f64;
        eprintln!(
            "t5 {name}: d {} × {} layers, {} heads × {}, ffn {}, L {l}, {} weights ({:.1} MB); {} \n  per forward: {} dispatches, {} submits, {} buffers/pipelines/bind groups created; plan {} dispatches, peak activations {:.2} MB\n  wgpu {:.2} ms ({:.0} tokens/s), cpu reference {:.2} ms: wgpu is {:.1}× the cpu reference",
            cfg.d_model,
            cfg.num_layers,
            cfg.num_heads,
            cfg.d_kv,
            cfg.d_ff,
            dtype.name(),
            exec.stats.weight_bytes as f64 / 1e6,
            be.name(),
            per_run.dispatches,
            per_run.submits,
            per_run.creations(),
            exec.stats.dispatches,
            exec.stats.peak_activation_bytes as f64 / 1e6,
            gpu_s * 1e3,
            l as f64 / gpu_s,
            cpu_s * 1e3,
            cpu_s / gpu_s
        );
        group.throughput(Throughput::Elements(l as u64));
        group.bench_function(format!("{name}/wgpu"), |b| b.iter(|| exec.run(&inputs).unwrap()));
    }
    group.finish();
}

criterion_group!(benches, bench);
// criterion_main!, with the CPU adapter's vector width chosen first (an environment variable the
// driver reads, set before any thread starts).
fn main() {
    sgwam::backend::wgpu::device::prefer_wide_cpu_vectors();
    benches();
    Criterion::default().configure_from_args().final_summary();
}
