//! SG-WAM heads (both resamplers + fusion) forward: wgpu vs the CPU reference at the
//! `tiny` and `small` preset sizes, with dispatches per forward and throughput.
//!
//! `cargo bench --bench heads -- --warm-up-time 1 --measurement-time 2`

use std::time::Instant;

use criterion::Criterion;
use sgwam::backend::cpu::CpuBackend;
use sgwam::backend::wgpu::WgpuBackend;
use sgwam::backend::{Backend, Executable};
use sgwam::graph::{Graph, GraphBuilder, Op};
use sgwam::model::heads::config::HeadsConfig;
use sgwam::model::heads::{heads, heads_weight_specs};
use sgwam::tensor::Tensors;
use sgwam::tensor::{DType, Rng, Tensor};
use sgwam::weights::WeightStore;

struct Setup {
    name: String,
    weights: WeightStore,
    graph: Graph,
    inputs: Tensors,
    flops: f64,
}

fn setup(preset: &str, views: usize, n_img: usize) -> Setup {
    let cfg = HeadsConfig::preset(preset).unwrap();
    let mut rng = Rng::new(42);
    let mut weights = WeightStore::new();
    for (n, s) in heads_weight_specs(&cfg).unwrap() {
        let numel: usize = s.iter().product();
        let std = if n.ends_with(".bias") { 0.1 } else { 1.0 / (*s.last().unwrap() as f32).sqrt() };
        weights.insert_as(&n, DType::BF16, &s, &rng.normal_vec(numel, std));
    }
    let hid = cfg.planner_hidden;
    let qshape = [views, cfg.num_keyframes, 3 * cfg.num_query_tokens, hid];
    let mut b = GraphBuilder::new(&weights);
    let e = b.input("image_states", &[views, n_img, hid], DType::F32);
    let q = b.input("query_states", &qshape, DType::F32);
    let h = heads(&mut b, &cfg, e, q).unwrap();
    b.output("Z", h.z);
    let graph = b.finish();
    let mut inputs = Tensors::new();
    inputs.insert("image_states".into(), Tensor::new(&[views, n_img, hid], rng.normal_vec(views * n_img * hid, 1.0)).unwrap());
    inputs.insert("query_states".into(), Tensor::new(&qshape, rng.normal_vec(qshape.iter().product(), 1.0)).unwrap());
    // FLOPs: 2·M·N·K per linear, 4·B·H·Lq·Lk·d per attention.
    let mut flops = 0f64;
    for n in &graph.nodes {
        match &n.op {
            Op::Linear { .. } => {
                let k = graph.nodes[n.inputs[0]].shape.last().copied().unwrap_or(0);
                flops += 2.0 * n.shape.iter().product::<usize>() as f64 * k as f64;
            }
            Op::Attention(a) => {
                let (qs, ks) = (&graph.nodes[n.inputs[0]].shape, &graph.nodes[n.inputs[1]].shape);
                flops += 4.0 * (qs[0] * a.n_heads * qs[1] * ks[1] * a.head_dim) as f64;
            }
            _ => {}
        }
    }
    let name = format!("{preset} V{views} N_img{n_img} K{} P{} D{}", cfg.num_keyframes, cfg.num_grid(), cfg.video_width);
    Setup { name, weights, graph, inputs, flops }
}

fn median_secs(mut f: impl FnMut(), n: usize) -> f64 {
    f();
    let mut t: Vec<f64> = (0..n)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(|a, b| a.partial_cmp(b).unwrap());
    t[n / 2]
}

fn main() {
    // First: the CPU adapter's vector width (an environment variable the driver reads).
    sgwam::backend::wgpu::device::prefer_wide_cpu_vectors();
    let mut c = Criterion::default().configure_from_args();
    let gpu = WgpuBackend::open(None).expect("the heads bench needs a wgpu adapter");
    println!("device: {}", gpu.name());
    let mut summary = vec![];
    for (preset, views, n_img) in [("tiny", 2, 12), ("small", 2, 64)] {
        let s = setup(preset, views, n_img);
        let mut exec = gpu.compile_exec(&s.graph, &s.weights).unwrap();
        let mut cpu = CpuBackend.compile(&s.graph, &s.weights).unwrap();
        let before = exec.counters();
        exec.run(&s.inputs).unwrap();
        let after = exec.counters();
        let dispatches = after.dispatches - before.dispatches;
        assert_eq!(dispatches as usize, exec.stats.dispatches);
        {
            // Few samples: a `small` CPU-reference forward takes seconds.
            let mut g = c.benchmark_group(format!("heads {}", s.name));
            g.sample_size(10);
            g.bench_function("wgpu", |b| b.iter(|| exec.run(&s.inputs).unwrap()));
            g.bench_function("cpu", |b| b.iter(|| cpu.run(&s.inputs).unwrap()));
            g.finish();
        }
        let tg = median_secs(|| drop(exec.run(&s.inputs).unwrap()), 9);
        let tc = median_secs(|| drop(cpu.run(&s.inputs).unwrap()), 3);
        summary.push(format!(
            "{}: {} dispatches/forward, {:.2} MFLOP; wgpu {:.3} ms ({:.2} GFLOP/s), cpu {:.3} ms; cpu/wgpu = {:.2}x",
            s.name,
            dispatches,
            s.flops / 1e6,
            tg * 1e3,
            s.flops / tg / 1e9,
            tc * 1e3,
            tc / tg
        ));
    }
    c.final_summary();
    for l in summary {
        println!("{l}");
    }
}
