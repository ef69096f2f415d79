//! Planner trunk (Qwen3.5 vision tower + hybrid decoder) forward: the tiny golden
//! checkpoint (`tiny_f32`) on wgpu and on the CPU reference (with their time
//! ratio), and a mid-size random checkpoint (hidden 512, 8 layers, 4-block ViT of
//! width 256) on wgpu. Reports dispatches, submits and creations per forward.
//!
//!     cargo bench --bench planner -- --warm-up-time 1 --measurement-time 2
//!
//! `SGWAM_PLANNER_BUNDLE=DIR` first times the full-size planner of a sgwam-2b bundle on the
//! shape of `benches/torch_compare.py --full-planner` (90 tokens, one 256 × 256 image);
//! `SGWAM_PLANNER_PROFILE=1` adds a forward with every dispatch timed, by op and kernel.

mod common;

use std::path::Path;
use std::time::Instant;

use criterion::{criterion_group, Criterion, Throughput};
use sgwam::backend::cpu::CpuBackend;
use sgwam::backend::wgpu::{WgpuBackend, WgpuExec};
use sgwam::backend::{Backend, Executable};
use sgwam::golden::Golden;
use sgwam::graph::{Graph, GraphBuilder};
use sgwam::model::qwen3_5::vision::PATCH_LINEAR;
use sgwam::model::qwen3_5::{prepare_weights, trunk, Qwen35, Qwen35Config, INPUT_IDS, PIXEL_VALUES};
use sgwam::tensor::Tensors;
use sgwam::tensor::{DType, Rng, Tensor};
use sgwam::weights::WeightStore;

struct Setup {
    name: String,
    weights: WeightStore,
    graph: Graph,
    inputs: Tensors,
    tokens: usize,
}

fn build_graph(weights: &WeightStore, cfg: &Qwen35Config, ids: &[i32], grids: &[[usize; 3]]) -> Graph {
    let mut b = GraphBuilder::new(weights);
    let out = trunk(&mut b, cfg, ids, None, grids).expect("trunk graph");
    b.output("last_hidden_state", out.last_hidden_state);
    if let Some(ie) = out.image_embeds {
        b.output("image_embeds", ie);
    }
    b.finish()
}

fn tiny() -> Setup {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("kernels_tests/golden/qwen3_5/tiny_f32");
    let model = Qwen35::load(&dir).expect("tiny_f32 checkpoint");
    let g = Golden::open(&dir.join("golden.safetensors")).unwrap();
    let ids = g.ids("input_ids").unwrap().i32().unwrap().to_vec();
    let (_, gr) = g.ints("image_grid_thw").unwrap();
    let grids: Vec<[usize; 3]> = gr.chunks(3).map(|c| [c[0] as usize, c[1] as usize, c[2] as usize]).collect();
    let graph = build_graph(&model.weights, &model.config, &ids, &grids);
    let mut inputs = Tensors::new();
    inputs.insert(INPUT_IDS.into(), Tensor::new_i32(&[1, ids.len()], ids.clone()).unwrap());
    inputs.insert(PIXEL_VALUES.into(), g.f32("pixel_values").unwrap());
    Setup { name: "tiny_f32".into(), weights: model.weights, graph, inputs, tokens: ids.len() }
}

/// A mid-size config: every dimension as a Qwen3.5 `config.json` would give it.
fn mid_config() -> Qwen35Config {
    let v = serde_json::json!({
        "model_type": "qwen3_5",
        "image_token_id": 1017, "video_token_id": 1018, "vision_start_token_id": 1015, "vision_end_token_id": 1016,
        "tie_word_embeddings": true,
        "text_config": {
            "vocab_size": 1024, "hidden_size": 512, "intermediate_size": 1536, "num_hidden_layers": 8,
            "layer_types": ["linear_attention", "linear_attention", "linear_attention", "full_attention",
                            "linear_attention", "linear_attention", "linear_attention", "full_attention"],
            "rms_norm_eps": 1e-6, "hidden_act": "silu",
            "num_attention_heads": 8, "num_key_value_heads": 2, "head_dim": 64, "attention_bias": false,
            "rope_parameters": {"rope_type": "default", "rope_theta": 1e7, "partial_rotary_factor": 0.25,
                                "mrope_section": [3, 3, 2], "mrope_interleaved": true},
            "linear_conv_kernel_dim": 4, "linear_key_head_dim": 64, "linear_value_head_dim": 64,
            "linear_num_key_heads": 4, "linear_num_value_heads": 8
        },
        "vision_config": {
            "depth": 4, "hidden_size": 256, "intermediate_size": 1024, "num_heads": 4, "in_channels": 3,
            "patch_size": 16, "temporal_patch_size": 2, "spatial_merge_size": 2, "out_hidden_size": 512,
            "num_position_embeddings": 256, "hidden_act": "gelu_pytorch_tanh",
            "rope_parameters": {"rope_type": "axial", "rope_theta": 10000.0}
        }
    });
    Qwen35Config::from_json(&v, "mid-size config").unwrap()
}

/// Random values of plausible scale for one parameter, by its name and shape.
fn init(rng: &mut Rng, name: &str, shape: &[usize]) -> Vec<f32> {
    let n: usize = shape.iter().product();
    let fan_in = *shape.last().unwrap() as f32;
    let base = name.trim_end_matches(".weight").trim_end_matches(".bias");
    if name.ends_with("A_log") {
        (0..n).map(|_| (1.0 + rng.uniform() * 15.0).ln()).collect()
    } else if name.ends_with("dt_bias") || name.ends_with(".bias") {
        rng.normal_vec(n, 0.05)
    } else if base.ends_with("linear_attn.norm") || base.ends_with("norm1") || base.ends_with("norm2") || base.ends_with("merger.norm") {
        // Plain-w norms (gated RMSNorm, LayerNorms): around 1.
        rng.normal_vec(n, 0.1).into_iter().map(|x| 1.0 + x).collect()
    } else if base.ends_with("norm") || base.ends_with("layernorm") {
        // (1 + w) RMSNorms: around 0.
        rng.normal_vec(n, 0.1)
    } else if name.ends_with("embed_tokens.weight") || name.ends_with("pos_embed.weight") {
        rng.normal_vec(n, 0.5)
    } else {
        rng.normal_vec(n, 1.0 / fan_in.sqrt())
    }
}

fn mid() -> Setup {
    let cfg = mid_config();
    let side = 128; // one 128×128 view: 8×8 patches → 16 image tokens
    let grids = [[1, side / 16, side / 16]];
    let pads = grids[0][1] * grids[0][2] / 4;
    let mut rng = Rng::new(42);
    let mut ids = vec![1013, 1019, 1021, cfg.vision_start_token_id];
    ids.extend(std::iter::repeat_n(cfg.image_token_id, pads));
    ids.push(cfg.vision_end_token_id);
    ids.extend((0..110).map(|_| rng.below(1000) as i32));
    // Every parameter the model code asks for, from the model code itself.
    let empty = WeightStore::new();
    let recorded = {
        let mut b = GraphBuilder::recording(&empty);
        trunk(&mut b, &cfg, &ids, None, &grids).expect("recording the mid-size trunk");
        b.recorded().to_vec()
    };
    let mut weights = WeightStore::new();
    // The derived patch-embed linear is made from the Conv3d kernel by prepare_weights.
    let recorded: Vec<_> = recorded.into_iter().filter(|(n, _)| !n.contains(PATCH_LINEAR)).collect();
    for (name, shape) in &recorded {
        let dt = if name.contains("A_log") || name.ends_with("linear_attn.norm.weight") { DType::F32 } else { DType::BF16 };
        weights.insert_as(name, dt, shape, &init(&mut rng, name, shape));
    }
    prepare_weights(&mut weights, &cfg).unwrap();
    let graph = build_graph(&weights, &cfg, &ids, &grids);
    let n = grids[0][1] * grids[0][2];
    let mut inputs = Tensors::new();
    inputs.insert(INPUT_IDS.into(), Tensor::new_i32(&[1, ids.len()], ids.clone()).unwrap());
    inputs.insert(PIXEL_VALUES.into(), Tensor::new(&[n, cfg.vision.patch_dim()], rng.normal_vec(n * cfg.vision.patch_dim(), 0.5)).unwrap());
    eprintln!(
        "mid-size: {} parameters in {} tensors (bf16), L = {}",
        recorded.iter().map(|(_, s)| s.iter().product::<usize>()).sum::<usize>(),
        recorded.len(),
        ids.len()
    );
    Setup { name: "mid_h512_l8_vit256x4".into(), weights, graph, inputs, tokens: ids.len() }
}

/// `SGWAM_PLANNER_BUNDLE=DIR` (a `weights_tool init --preset sgwam-2b` bundle): the planner's
/// trunk (vision tower + language model, no heads) with the bundle's config and bf16 weights, on
/// one 256 × 256 image (64 image tokens) in a sequence of 90 tokens: the shape
/// `benches/torch_compare.py --full-planner` times in PyTorch (random ids fill the text, as there).
/// Compile + upload, a first forward, then the median of `SGWAM_PLANNER_RUNS` (2) warm ones.
fn full_planner(gpu: &WgpuBackend, dir: &Path) {
    use sgwam::bundle::{Bundle, Component, LoadOptions};
    let bundle = Bundle::load(dir, &LoadOptions { check_finite: false, ..Default::default() }).expect("the planner bundle");
    let cfg = Qwen35Config::from_json(bundle.config(Component::Planner), "sgwam.json planner config").expect("planner config");
    let mut weights = bundle.store(Component::Planner).clone();
    prepare_weights(&mut weights, &cfg).unwrap();
    let side = 256;
    let p = cfg.vision.patch_size;
    let grids = [[1, side / p, side / p]];
    let m = cfg.vision.spatial_merge_size;
    let pads = grids[0][1] * grids[0][2] / (m * m);
    let mut rng = Rng::new(7);
    let mut ids = vec![cfg.vision_start_token_id];
    ids.extend(std::iter::repeat_n(cfg.image_token_id, pads));
    ids.push(cfg.vision_end_token_id);
    while ids.len() < 90 {
        ids.push(rng.below(1000) as i32 + 1000);
    }
    let graph = build_graph(&weights, &cfg, &ids, &grids);
    let n = grids[0][1] * grids[0][2];
    let mut inputs = Tensors::new();
    inputs.insert(INPUT_IDS.into(), Tensor::new_i32(&[1, ids.len()], ids.clone()).unwrap());
    inputs.insert(PIXEL_VALUES.into(), Tensor::new(&[n, cfg.vision.patch_dim()], rng.normal_vec(n * cfg.vision.patch_dim(), 0.5)).unwrap());
    let t = Instant::now();
    let mut exec = gpu.compile_exec(&graph, &weights).unwrap();
    let compile_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let out = exec.run(&inputs).unwrap();
    let first_s = t.elapsed().as_secs_f64();
    assert!(out["last_hidden_state"].f32().unwrap().iter().all(|x| x.is_finite()), "full-size planner output is not finite");
    let (runs, med) = common::median_warm_runs("SGWAM_PLANNER_RUNS", first_s, || drop(exec.run(&inputs).unwrap()));
    eprintln!(
        "full-size planner ({} tokens, {pads} image tokens) on {}: compile + upload {compile_s:.1} s, first forward {first_s:.2} s, median of {runs} warm {:.2} s, {} dispatches",
        ids.len(),
        gpu.name(),
        med,
        exec.stats.dispatches
    );
    // SGWAM_PLANNER_PROFILE=1: one more forward with each dispatch timed alone, by op and kernel.
    if std::env::var("SGWAM_PLANNER_PROFILE").is_ok_and(|v| v == "1") {
        match common::profiled_run(gpu, "planner", || drop(exec.run(&inputs).unwrap())) {
            Some(table) => eprint!("{table}"),
            None => eprintln!("SGWAM_PLANNER_PROFILE: {} cannot time dispatches", gpu.name()),
        }
    }
}

fn report(s: &Setup, exec: &mut WgpuExec) {
    exec.run(&s.inputs).unwrap();
    let c0 = exec.counters();
    exec.run(&s.inputs).unwrap();
    let d = exec.counters() - c0;
    eprintln!(
        "{}: {} dispatches per forward ({} recorded), {} submit(s), {} creations on a warm run, {:.1} MB weights, {:.1} MB activations [{}]",
        s.name,
        d.dispatches,
        exec.stats.dispatches,
        d.submits,
        d.creations(),
        exec.stats.weight_bytes as f64 / 1e6,
        exec.stats.peak_activation_bytes as f64 / 1e6,
        exec.stats.variants
    );
    eprintln!("{}: ops {:?}", s.name, s.graph.op_histogram());
}

fn mean_secs(exec: &mut dyn Executable, inputs: &Tensors, n: usize) -> f64 {
    exec.run(inputs).unwrap();
    let t = Instant::now();
    for _ in 0..n {
        exec.run(inputs).unwrap();
    }
    t.elapsed().as_secs_f64() / n as f64
}

fn bench(c: &mut Criterion) {
    let gpu = WgpuBackend::open(None).expect("a wgpu adapter");
    if let Ok(dir) = std::env::var("SGWAM_PLANNER_BUNDLE") {
        full_planner(&gpu, Path::new(&dir));
    }
    let mut group = c.benchmark_group("planner");
    group.sample_size(10);
    let t = tiny();
    let mut wexec = gpu.compile_exec(&t.graph, &t.weights).unwrap();
    let mut cexec = CpuBackend.compile(&t.graph, &t.weights).unwrap();
    report(&t, &mut wexec);
    let (tw, tc) = (mean_secs(&mut wexec, &t.inputs, 10), mean_secs(cexec.as_mut(), &t.inputs, 5));
    eprintln!("{}: wgpu {:.2} ms, cpu reference {:.2} ms per forward: cpu / wgpu = {:.2}", t.name, tw * 1e3, tc * 1e3, tc / tw);
    group.throughput(Throughput::Elements(t.tokens as u64));
    group.bench_function(format!("{}/wgpu", t.name), |bch| bch.iter(|| wexec.run(&t.inputs).unwrap()));
    group.bench_function(format!("{}/cpu", t.name), |bch| bch.iter(|| cexec.run(&t.inputs).unwrap()));
    let m = mid();
    let mut mexec = gpu.compile_exec(&m.graph, &m.weights).unwrap();
    report(&m, &mut mexec);
    group.throughput(Throughput::Elements(m.tokens as u64));
    group.bench_function(format!("{}/wgpu", m.name), |bch| bch.iter(|| mexec.run(&m.inputs).unwrap()));
    group.finish();
}

/// The two new kernels alone at 2B-like layer sizes (one view, L = 256): the
/// causal conv over the 6144 qkv channels and the gated delta rule with 16 heads
/// of 128 × 128, on the adapter's default variant and on the GPU tiling (chunked WY form).
fn bench_kernels(c: &mut Criterion) {
    use sgwam::backend::wgpu::{Tiling, Variants};
    use sgwam::graph::DeltaCfg;
    let gpu = WgpuBackend::open(None).expect("a wgpu adapter");
    let mut group = c.benchmark_group("planner_kernels");
    group.sample_size(10);
    let (l, nh, d, k) = (256, 16, 128, 4);
    let cfg = DeltaCfg { n_k_heads: nh, n_v_heads: nh, k_dim: d, v_dim: d };
    let ch = cfg.channels();
    let mut rng = Rng::new(9);
    let mut ws = WeightStore::new();
    ws.insert_as("conv.weight", DType::BF16, &[ch, 1, k], &rng.normal_vec(ch * k, 0.5));
    ws.insert_f32("A_log", &[nh], (0..nh).map(|_| (1.0 + rng.uniform() * 15.0).ln()).collect());
    ws.insert_f32("dt_bias", &[nh], rng.normal_vec(nh, 1.0));
    let mut inputs = Tensors::new();
    inputs.insert("x".into(), Tensor::new(&[1, l, ch], rng.normal_vec(l * ch, 1.0)).unwrap());
    inputs.insert("a".into(), Tensor::new(&[1, l, nh], rng.normal_vec(l * nh, 1.0)).unwrap());
    inputs.insert("b".into(), Tensor::new(&[1, l, nh], rng.normal_vec(l * nh, 1.0)).unwrap());
    let graph = |conv: bool| {
        let mut b = GraphBuilder::new(&ws);
        let x = b.input("x", &[1, l, ch], DType::F32);
        let y = if conv {
            let w = b.weight("conv.weight", &[ch, 1, k]).unwrap();
            b.causal_conv1d(x, w, true).unwrap()
        } else {
            let a = b.input("a", &[1, l, nh], DType::F32);
            let bb = b.input("b", &[1, l, nh], DType::F32);
            let al = b.weight("A_log", &[nh]).unwrap();
            let dt = b.weight("dt_bias", &[nh]).unwrap();
            b.gated_delta_rule(x, a, bb, al, dt, cfg).unwrap()
        };
        b.output("y", y);
        b.finish()
    };
    let gpu_tiling = gpu.with_variants(Variants {
        tiling: Tiling::Gpu,
        subgroups: false,
        f16: false,
        textures: false,
        copies: false,
        flash: true,
        linear_fusions: true,
    });
    for (name, conv) in [("causal_conv1d L256 C6144", true), ("gated_delta_rule L256 16x128x128", false)] {
        // Inputs the graph does not read (a, b for the conv) are ignored.
        let (g, ins) = (graph(conv), &inputs);
        for (tag, be) in [("default", &gpu), ("gpu-tiling", &gpu_tiling)] {
            let mut e = be.compile_exec(&g, &ws).unwrap();
            e.run(ins).unwrap();
            group.throughput(Throughput::Elements(l as u64));
            group.bench_function(format!("{name}/{tag} [{}]", e.stats.variants), |bch| bch.iter(|| e.run(ins).unwrap()));
        }
    }
    group.finish();
}

criterion_group!(benches, bench, bench_kernels);
// criterion_main!, with the CPU adapter's vector width chosen first (an environment variable the
// driver reads, set before any thread starts).
fn main() {
    sgwam::backend::wgpu::device::prefer_wide_cpu_vectors();
    benches();
    Criterion::default().configure_from_args().final_summary();
}
