//! World-action model benches: one DiT block (video stream, with the guidance branch) and one
//! action-expert step in `fast` mode (cached K/V as inputs), at the tiny size (wam_tiny golden
//! weights) and a mid size (D = 512, 8 × 64 heads, D_a = 256, 4 blocks, 2 views × 8 × 8 video
//! tokens, H = 36). Reports per run: wgpu time (criterion), dispatches, bytes uploaded and
//! downloaded (`exec.counters()` deltas), and the CPU reference's time and its ratio to wgpu.
//!
//! `cargo bench --bench wam -- --warm-up-time 1 --measurement-time 2`

use std::path::Path;
use std::time::Instant;

use criterion::{criterion_group, Criterion};
use sgwam::backend::cpu::CpuBackend;
use sgwam::backend::wgpu::WgpuBackend;
use sgwam::backend::{Backend, Executable};
use sgwam::graph::{Graph, GraphBuilder};
use sgwam::model::ltx::rope::{video_rope, video_rope_cfg, VideoCoords};
use sgwam::model::ltx::transformer::{mask_to_bias, VideoStream};
use sgwam::model::ltx::{LtxConfig, VideoGrid};
use sgwam::model::wam::{self, joint, ActionExpertConfig, KvCache, SamplerConfig, WamConfig, WamSpec};
use sgwam::tensor::Tensors;
use sgwam::tensor::{DType, Rng, Tensor};
use sgwam::weights::WeightStore;

struct Size {
    name: &'static str,
    cfg: WamConfig,
    weights: WeightStore,
    spec: WamSpec,
}

fn mid_config() -> WamConfig {
    let t = LtxConfig {
        in_channels: 128,
        out_channels: 128,
        num_attention_heads: 8,
        attention_head_dim: 64,
        cross_attention_dim: 512,
        num_layers: 4,
        caption_channels: 512,
        ..LtxConfig::ltx_2b()
    };
    WamConfig {
        transformer: t,
        guidance_branch: true,
        rope_interpolation_scale: [0.32, 32.0, 32.0],
        action_expert: ActionExpertConfig {
            hidden_size: 256,
            num_layers: 4,
            state_dim: 8,
            action_dim: 7,
            action_horizon: 36,
            rope_theta: 10000.0,
            ffn_mult: 4,
            norm_eps: 1e-6,
        },
        sampler: SamplerConfig::default(),
    }
}

/// Random bf16 weights for every tensor the joint graph asks for (the sgwam_ref init scales).
fn random_weights(cfg: &WamConfig, spec: &WamSpec, seed: u64) -> WeightStore {
    let empty = WeightStore::new();
    let mut b = GraphBuilder::recording(&empty);
    joint::build_joint_into(&mut b, cfg, spec, false).expect("mid graph builds");
    let mut rng = Rng::new(seed);
    let mut ws = WeightStore::new();
    for (name, shape) in b.recorded() {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = if name.ends_with("norm_q.weight") || name.ends_with("norm_k.weight") {
            (0..n).map(|_| 0.5 + rng.uniform()).collect()
        } else if name.ends_with("scale_shift_table") {
            rng.normal_vec(n, 0.3)
        } else if name.ends_with(".bias") {
            rng.normal_vec(n, 0.1)
        } else {
            rng.normal_vec(n, 1.0 / (shape[1] as f32).sqrt())
        };
        ws.insert_as(name, DType::BF16, shape, &v);
    }
    ws
}

fn sizes() -> Vec<Size> {
    let (cfg, weights) = wam::load_bundle(Path::new("kernels_tests/golden/sgwam/wam_tiny")).expect("wam_tiny bundle");
    let tiny = WamSpec { views: 1, grid: VideoGrid::new(1, 3, 4), text_len: 8, guidance_tokens: Some(32), per_token_timestep: false };
    let mid_cfg = mid_config();
    let mid =
        WamSpec { views: 2, grid: VideoGrid::new(1, 8, 8), text_len: 16, guidance_tokens: Some(2 * 2 * 64), per_token_timestep: false };
    let mid_w = random_weights(&mid_cfg, &mid, 7);
    vec![Size { name: "tiny", cfg, weights, spec: tiny }, Size { name: "mid", cfg: mid_cfg, weights: mid_w, spec: mid }]
}

fn rand(rng: &mut Rng, shape: &[usize]) -> Tensor {
    Tensor::new(shape, rng.normal_vec(shape.iter().product(), 1.0)).unwrap()
}

/// One video block (block 0: modulation, attn1 with qk-norm + 3D rope, text cross-attention,
/// guidance branch, FFN) on already-embedded inputs `x` [V, N, D], `temb` [V, 1, 6D],
/// `ctx` [1, L, D], `text_mask` [1, L], `guidance` [1, Nz, D].
fn block_graph(s: &Size) -> (Graph, Tensors) {
    let t = &s.cfg.transformer;
    let d = t.dim();
    let (v, n, l, nz) = (s.spec.views, s.spec.tokens(), s.spec.text_len, s.spec.guidance_tokens.unwrap());
    let mut b = GraphBuilder::new(&s.weights);
    let x = b.input("x", &[v, n, d], DType::F32);
    let temb = b.input("temb", &[v, 1, 6 * d], DType::F32);
    let ctx = b.input("ctx", &[1, l, d], DType::F32);
    let mask = b.input("text_mask", &[1, l], DType::F32);
    let z = b.input("guidance", &[1, nz, d], DType::F32);
    let bias = mask_to_bias(&mut b, mask);
    let e = b.input("e", &[v, 1, d], DType::F32);
    let tables = video_rope(d, s.spec.grid, &VideoCoords::Scaled(s.cfg.rope_interpolation_scale)).unwrap();
    let (cos, sin) = tables.constants(&mut b, "rope").unwrap();
    let st = VideoStream { x, e, temb, cos, sin, rope: video_rope_cfg(d), ctx: Some(ctx), bias };
    let pre = t.block_pre(&mut b, 0, x, &st, false).unwrap();
    let y = t.block_post(&mut b, 0, x, &pre, &st, Some(z)).unwrap();
    b.output("y", y);
    let mut rng = Rng::new(1);
    let mut ins = Tensors::new();
    ins.insert("x".into(), rand(&mut rng, &[v, n, d]));
    ins.insert("temb".into(), Tensor::new(&[v, 1, 6 * d], rng.normal_vec(v * 6 * d, 0.3)).unwrap());
    ins.insert("e".into(), rand(&mut rng, &[v, 1, d]));
    ins.insert("ctx".into(), rand(&mut rng, &[1, l, d]));
    let mut m = vec![1.0; l];
    m[l - 1] = 0.0;
    ins.insert("text_mask".into(), Tensor::new(&[1, l], m).unwrap());
    ins.insert("guidance".into(), rand(&mut rng, &[1, nz, d]));
    (b.finish(), ins)
}

/// One fast-mode action step against a cache from the real video-KV graph (`batch` = 1, or 2 for
/// a batched CFG step).
fn step_graph(s: &Size, batch: usize) -> (Graph, Tensors) {
    let t = &s.cfg.transformer;
    let a = &s.cfg.action_expert;
    let mut rng = Rng::new(2);
    let vin = wam::VideoInputs {
        latents: rand(&mut rng, &[s.spec.views, s.spec.tokens(), t.in_channels]),
        timestep: vec![0.0; s.spec.views],
        text_embeds: rand(&mut rng, &[1, s.spec.text_len, t.caption_channels]),
        text_mask: vec![1.0; s.spec.text_len],
        guidance: Some(rand(&mut rng, &[1, s.spec.guidance_tokens.unwrap(), t.dim()])),
    };
    let kvg = wam::build_video_kv_graph(&s.cfg, &s.weights, &s.spec).unwrap();
    let mut out = CpuBackend.compile(&kvg, &s.weights).unwrap().run(&wam::video_inputs(&s.spec, &vin).unwrap()).unwrap();
    let cache = KvCache::from_outputs(&mut out, t.num_layers).unwrap();
    let cache = KvCache::stack(&vec![&cache; batch]).unwrap();
    let state = rand(&mut rng, &[batch, a.state_dim]);
    let acts = rand(&mut rng, &[batch, a.action_horizon, a.action_dim]);
    let mut ins = wam::action_inputs(&state, &acts, &vec![625.0; batch]).unwrap();
    cache.insert_into(&mut ins);
    (wam::build_action_step_graph(&s.cfg, &s.weights, &s.spec, batch).unwrap(), ins)
}

fn bench(c: &mut Criterion) {
    let gpu = WgpuBackend::open(None).expect("a wgpu adapter");
    eprintln!("device: {}", gpu.name());
    let mut rows = vec![];
    for s in sizes() {
        let cases: Vec<(String, (Graph, Tensors))> = vec![
            (format!("{} dit_block", s.name), block_graph(&s)),
            (format!("{} action_step", s.name), step_graph(&s, 1)),
            (format!("{} action_step_cfg2", s.name), step_graph(&s, 2)),
        ];
        for (name, (g, ins)) in cases {
            let mut ex = gpu.compile_exec(&g, &s.weights).unwrap();
            ex.run(&ins).unwrap();
            let c0 = ex.counters();
            ex.run(&ins).unwrap();
            let d = ex.counters() - c0;
            c.bench_function(&name, |bch| bch.iter(|| ex.run(&ins).unwrap()));
            let t0 = Instant::now();
            let reps = 5;
            for _ in 0..reps {
                ex.run(&ins).unwrap();
            }
            let gpu_ms = t0.elapsed().as_secs_f64() * 1e3 / reps as f64;
            let mut cpu = CpuBackend.compile(&g, &s.weights).unwrap();
            let t0 = Instant::now();
            let cpu_reps = if s.name == "tiny" { 5 } else { 1 };
            for _ in 0..cpu_reps {
                cpu.run(&ins).unwrap();
            }
            let cpu_ms = t0.elapsed().as_secs_f64() * 1e3 / cpu_reps as f64;
            assert_eq!(d.creations(), 0, "{name}: a warm run created buffers/pipelines/bind groups");
            assert_eq!(d.dispatches as usize, ex.stats.dispatches);
            rows.push((name, d.submits, d.dispatches, d.bytes_uploaded, d.bytes_downloaded, gpu_ms, cpu_ms));
        }
    }
    println!(
        "\n{:<24} {:>10} {:>12} {:>14} {:>12} {:>10} {:>10} {:>9}",
        "case", "dispatches", "submits/run", "uploaded B", "download B", "wgpu ms", "cpu ms", "cpu/wgpu"
    );
    for (name, subs, dd, up, down, g, cpu) in rows {
        println!("{name:<24} {dd:>10} {subs:>12} {up:>14} {down:>12} {g:>10.3} {cpu:>10.3} {:>9.2}", cpu / g);
    }
}

criterion_group!(benches, bench);
// criterion_main!, with the CPU adapter's vector width chosen first (an environment variable the
// driver reads, set before any thread starts).
fn main() {
    sgwam::backend::wgpu::device::prefer_wide_cpu_vectors();
    benches();
    Criterion::default().configure_from_args().final_summary();
}
