//! SG-WAM heads (resamplers + fusion) against the PyTorch reference golden
//! `golden/sgwam/resampler_fusion` on CPU (≤ 1e-4) and wgpu (≤ 1e-3), plus graph
//! shape checks at the `sgwam-2b` sizes with a shape-only (recording) builder.

use std::path::PathBuf;

use sgwam::backend::cpu::CpuBackend;
use sgwam::backend::Backend;
use sgwam::graph::GraphBuilder;
use sgwam::model::heads::config::{Branch, HeadsConfig};
use sgwam::model::heads::{fusion, heads, queries, resampler};
use sgwam::model::qwen3_5::prompt::{build_prompt, ChatIds, ImageGrid};
use sgwam::tensor::Tensors;
use sgwam::tensor::{DType, Rng, Tensor};
use sgwam::weights::WeightStore;

fn case_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("kernels_tests/golden/sgwam/resampler_fusion")
}

fn check(backend: &dyn Backend, tol: f64) {
    let d = case_dir();
    let r = sgwam::verify::verify("sgwam_heads", &d, &d.join("golden.safetensors"), backend, Some(tol)).unwrap();
    r.print();
    assert!(r.rows.len() >= 8, "expected F_tg, F_spa, Z, 4 layer states and the PE, got {}", r.rows.len());
    assert!(r.passed(), "sgwam_heads on {}: max rel {:.3e} > {tol:.0e}", backend.name(), r.max_rel());
}

#[test]
fn golden_sgwam_heads_cpu() {
    check(&CpuBackend, 1e-4);
}

#[test]
fn golden_sgwam_heads_wgpu() {
    check(crate::harness::gpu(), 1e-3);
}

/// The GPU tiling, whatever the adapter picks: the resamplers' and the fusion's norms run inside
/// the linears that read them (`prologue.rs`).
#[test]
fn golden_sgwam_heads_wgpu_gpu_tiling() {
    check(&crate::harness::gpu_tiling(), 1e-3);
}

/// The weights the heads request (name, shape) and the shapes of F_tg, F_spa, Z and the query block.
type Recorded = (Vec<(String, Vec<usize>)>, Vec<Vec<usize>>);

/// Every (name, shape) the heads graph asks for at `cfg`, with the graph's output shapes.
fn record(cfg: &HeadsConfig, views: usize, n_img: usize) -> Recorded {
    let store = WeightStore::new();
    let mut b = GraphBuilder::recording(&store);
    let hid = cfg.planner_hidden;
    let e = b.input("image_states", &[views, n_img, hid], DType::F32);
    let q = b.input("query_states", &[views, cfg.num_keyframes, 3 * cfg.num_query_tokens, hid], DType::F32);
    let h = heads(&mut b, cfg, e, q).unwrap();
    let blk = queries::query_block(&mut b, cfg).unwrap();
    let shapes = [h.f_tg, h.f_spa, h.z, blk].iter().map(|&v| b.shape(v).to_vec()).collect();
    (b.recorded().to_vec(), shapes)
}

#[test]
fn sgwam_2b_heads_shapes_without_weights() {
    let cfg = HeadsConfig::preset("sgwam-2b").unwrap();
    let (v, n_img) = (2, 64);
    let (rec, shapes) = record(&cfg, v, n_img);
    let (k, p) = (4, 256);
    assert_eq!(shapes[0], vec![v, k, p, 1024], "F_tg");
    assert_eq!(shapes[1], vec![v, k, p, 2048], "F_spa");
    assert_eq!(shapes[2], vec![1, v * k * p, 2048], "Z");
    assert_eq!(shapes[3], vec![k * 96, 2048], "query block");
    // docs/sgwam_heads.md §1: `sgwam.*` heads hold 64.8 M parameters at sgwam-2b.
    let n: usize = rec.iter().map(|(_, s)| s.iter().product::<usize>()).sum();
    assert_eq!(n, 64_758_785);
    assert!(rec.iter().all(|(n, _)| n.starts_with("sgwam.")));
    let find = |n: &str| rec.iter().find(|(x, _)| x == n).map(|(_, s)| s.clone()).unwrap_or_else(|| panic!("{n} not requested"));
    assert_eq!(find("sgwam.resampler_spa.queries"), vec![256, 1024]);
    assert_eq!(find("sgwam.resampler_tg.mem_proj.weight"), vec![1024, 2048]);
    assert_eq!(find("sgwam.resampler_spa.layers.1.mlp.fc1.weight"), vec![4096, 1024]);
    assert_eq!(find("sgwam.resampler_spa.proj_out.weight"), vec![2048, 1024]);
    assert_eq!(find("sgwam.fusion.proj_spa.weight"), vec![2048, 2048]);
    assert_eq!(find("sgwam.fusion.gate"), vec![1]);
    // The doc's counts for the other presets too.
    let count =
        |name: &str| record(&HeadsConfig::preset(name).unwrap(), 1, 8).0.iter().map(|(_, s)| s.iter().product::<usize>()).sum::<usize>();
    assert_eq!(count("tiny"), 70_417);
    assert_eq!((count("small") as f64 / 1e5).round() / 10.0, 4.1);
}

#[test]
fn sgwam_heads_shape_errors_are_clear() {
    let cfg = HeadsConfig::preset("tiny").unwrap();
    let store = WeightStore::new();
    let mut b = GraphBuilder::recording(&store);
    let e = b.input("e", &[2, 12, 64], DType::F32);
    let bad_m = b.input("m", &[4, 63, 64], DType::F32);
    let err = resampler::resampler(&mut b, &cfg, Branch::Tg, e, bad_m).err().unwrap().to_string();
    assert!(err.contains("2Q"), "{err}");
    let m3 = b.input("m3", &[3, 64, 64], DType::F32);
    assert!(resampler::resampler(&mut b, &cfg, Branch::Spa, e, m3).is_err(), "3 is not a multiple of 2 views");
    assert!(resampler::resampler(&mut b, &cfg, Branch::Base, e, m3).is_err());
    let q = b.input("q", &[2, 3, 96, 64], DType::F32);
    assert!(heads(&mut b, &cfg, e, q).is_err(), "K = 3 vs config 2");
    let ft = b.input("ft", &[4, 16, 32], DType::F32);
    let fs = b.input("fs", &[4, 16, 32], DType::F32);
    assert!(fusion::fusion(&mut b, &cfg, ft, fs).is_err(), "d_spa is 48");
    // Weights with a wrong shape name the tensor.
    let mut ws = WeightStore::new();
    ws.insert_f32("sgwam.resampler_tg.mem_proj.weight", &[32, 63], vec![0.5; 32 * 63]);
    let mut b = GraphBuilder::new(&ws);
    let e = b.input("e", &[1, 12, 64], DType::F32);
    let m = b.input("m", &[2, 64, 64], DType::F32);
    let err = resampler::resampler(&mut b, &cfg, Branch::Tg, e, m).err().unwrap().to_string();
    assert!(err.contains("sgwam.resampler_tg.mem_proj.weight"), "{err}");
}

/// Random weights for every tensor the heads graph records at `cfg` (bf16, like checkpoints).
fn random_heads_weights(cfg: &HeadsConfig, seed: u64) -> WeightStore {
    let (rec, _) = record(cfg, 1, 4);
    let mut rng = Rng::new(seed);
    let mut ws = WeightStore::new();
    for (n, s) in rec {
        let numel: usize = s.iter().product();
        let fan_in = *s.last().unwrap() as f32;
        let v: Vec<f32> = if n.ends_with(".bias") {
            rng.normal_vec(numel, 0.1)
        } else if n.contains("norm") {
            (0..numel).map(|_| 0.5 + rng.uniform()).collect()
        } else if n.ends_with("queries") || n.contains("queries.") || n.ends_with("gate") {
            rng.normal_vec(numel, 1.0)
        } else {
            rng.normal_vec(numel, 1.0 / fan_in.sqrt())
        };
        ws.insert_as(&n, DType::BF16, &s, &v);
    }
    ws
}

#[test]
fn planner_states_and_query_block_feed_the_heads() {
    // A planner-shaped hidden state → E and query states → heads, CPU vs wgpu, and the
    // graph query block equals the host one.
    let cfg = HeadsConfig::preset("tiny").unwrap();
    let ws = random_heads_weights(&cfg, 11);
    let chat = ChatIds::qwen3_5();
    let grids = [ImageGrid { t: 1, h: 4, w: 6 }, ImageGrid { t: 1, h: 2, w: 2 }];
    let prompt = build_prompt(&chat, &grids, 2, &[11, 12, 13]).unwrap().with_queries(cfg.query_layout()).unwrap();
    assert_eq!(prompt.num_image_tokens(), 7);
    let (v, l, hid) = (2, prompt.len(), cfg.planner_hidden);
    let mut b = GraphBuilder::new(&ws);
    let hs = b.input("hidden", &[v, l, hid], DType::F32);
    let (e, q) = queries::planner_states(&mut b, &cfg, hs, &prompt).unwrap();
    assert_eq!(b.shape(e), [v, 7, hid]);
    assert_eq!(b.shape(q), [v, 2, 96, hid]);
    let h = heads(&mut b, &cfg, e, q).unwrap();
    b.output("Z", h.z);
    b.output("E", e);
    let blk = queries::query_block(&mut b, &cfg).unwrap();
    b.output("block", blk);
    let g = b.finish();
    let mut rng = Rng::new(3);
    let mut ins = Tensors::new();
    let hv = rng.normal_vec(v * l * hid, 1.0);
    ins.insert("hidden".into(), Tensor::new(&[v, l, hid], hv.clone()).unwrap());
    let want = CpuBackend.compile(&g, &ws).unwrap().run(&ins).unwrap();
    let got = crate::harness::gpu().compile(&g, &ws).unwrap().run(&ins).unwrap();
    for k in ["Z", "E", "block"] {
        let s = sgwam::tensor::compare(got[k].f32().unwrap(), want[k].f32().unwrap());
        assert!(s.max_rel <= 1e-3 && !s.non_finite, "{k}: {s:?}");
    }
    // E rows are the image_pad rows of view 1, image 2 last.
    let e_cpu = want["E"].f32().unwrap();
    let sp = &prompt.image_spans[1];
    let row = |vv: usize, t: usize| &hv[(vv * l + t) * hid..(vv * l + t + 1) * hid];
    assert_eq!(&e_cpu[(7 + 6) * hid..(7 + 7) * hid], row(1, sp.start));
    assert_eq!(want["block"].f32().unwrap(), queries::query_block_host(&ws, &cfg).unwrap().as_slice());
}

#[test]
fn fusion_pe_layout() {
    // D = 64: h = 10; channels 0–19 keyframe, 20–39 row, 40–59 col, 60–63 zero.
    let pe = fusion::fusion_pe(2, 4, 4, 64, 10000.0);
    let row = |k: usize, r: usize, c: usize| &pe[((k * 4 + r) * 4 + c) * 64..((k * 4 + r) * 4 + c + 1) * 64];
    let x = row(1, 2, 3);
    assert_eq!(&x[60..], &[0.0; 4]);
    assert!((x[0] - 1f32.sin()).abs() < 1e-7 && (x[10] - 1f32.cos()).abs() < 1e-7);
    assert!((x[20] - 2f32.sin()).abs() < 1e-7 && (x[40] - 3f32.sin()).abs() < 1e-7);
    let w1 = (-(10000f64.ln()) / 10.0).exp();
    assert!((x[41] as f64 - (3.0 * w1).sin()).abs() < 1e-7);
    assert_eq!(row(0, 0, 0)[10], 1.0);
}

/// Issue 12: the resampler normalizes and projects the planner's image states once per view,
/// not once per keyframe: every `norm_kv` / `k_proj` / `v_proj` reads V·(N_img + K·2Q) rows.
#[test]
fn resampler_projects_the_memory_once_per_view() {
    let cfg = HeadsConfig::preset("tiny").unwrap();
    let (v, n_img, k) = (2, 12, cfg.num_keyframes);
    assert!(k > 1, "the tiny preset must have several keyframes for this test to mean anything");
    let store = WeightStore::new();
    let mut b = GraphBuilder::recording(&store);
    let hid = cfg.planner_hidden;
    let e = b.input("image_states", &[v, n_img, hid], DType::F32);
    let q = b.input("query_states", &[v, k, 3 * cfg.num_query_tokens, hid], DType::F32);
    heads(&mut b, &cfg, e, q).unwrap();
    let g = b.finish();
    let rows = v * (n_img + k * 2 * cfg.num_query_tokens);
    let mut seen = 0;
    for node in &g.nodes {
        // The node that reads the weight `…norm_kv.weight`, `…k_proj.weight` or `…v_proj.weight`.
        let reads = |w: &str| node.inputs.iter().any(|&i| g.nodes[i].name.ends_with(w));
        let kv = ["norm_kv.weight", "attn.k_proj.weight", "attn.v_proj.weight"].iter().any(|w| reads(w));
        if !kv || !matches!(node.op, sgwam::graph::Op::Linear { .. } | sgwam::graph::Op::LayerNorm { .. }) {
            continue;
        }
        let r: usize = node.shape[..node.shape.len() - 1].iter().product();
        assert_eq!(r, rows, "{} reads {r} memory rows; once per view is {rows}", node.name);
        seen += 1;
    }
    // Two branches (tg, spa), each with `resampler_layers` layers of norm_kv, k_proj, v_proj.
    assert_eq!(seen, 2 * cfg.resampler_layers * 3, "memory projections found");
}
