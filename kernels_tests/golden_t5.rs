//! T5 v1.1 encoder: the committed goldens (transformers 5.27.1, docs/golden/t5.md)
//! on the CPU reference (≤ 1e-4) and on wgpu (≤ 1e-3), plus the pieces around
//! the graph: buckets, config, tokenizer, instruction cache, the XXL graph.

use std::path::{Path, PathBuf};

use sgwam::backend::cpu::CpuBackend;
use sgwam::backend::Backend;
use sgwam::golden::Golden;
use sgwam::graph::{GraphBuilder, MaskKind, Op};
use sgwam::model::t5::{self, tokenizer, T5Config};
use sgwam::policy::text_encoder::{TextEncoder, TextEncoderCache};
use sgwam::tensor::{DType, Tensor};
use sgwam::weights::WeightStore;

const CASES: &[&str] = &["tiny_nomask", "tiny_mask"];

fn dir(case: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("kernels_tests/golden/t5").join(case)
}

fn check(case: &str, be: &dyn Backend, tol: f64) {
    let d = dir(case);
    let r = sgwam::verify::verify("t5", &d, &d.join("golden.safetensors"), be, Some(tol)).unwrap_or_else(|e| panic!("t5 {case}: {e}"));
    r.print();
    assert_eq!(r.rows.len(), 2, "{case}: buckets and hidden state compared");
    assert_eq!(r.rows[0].stats.max_rel, 0.0, "{case}: host buckets equal torch's");
    assert!(r.passed(), "t5 {case} on {}: max rel {:.3e} > {tol:.0e}", be.name(), r.max_rel());
}

#[test]
fn t5_goldens_cpu() {
    for c in CASES {
        check(c, &CpuBackend, 1e-4);
    }
}

#[test]
fn t5_goldens_wgpu() {
    for c in CASES {
        check(c, crate::harness::gpu(), 1e-3);
    }
}

/// The GPU tiling, whatever the adapter picks: its gated-GELU feed-forward runs `wi_0` inside
/// `wi_1`'s dispatch (`glu_pair.rs`).
#[test]
fn t5_goldens_wgpu_gpu_tiling() {
    for c in CASES {
        check(c, &crate::harness::gpu_tiling(), 1e-3);
    }
}

/// The goldens exercise both masking modes, and the graph uses the matching attention mask kind.
#[test]
fn t5_golden_modes_and_mask_kinds() {
    for (case, want_mask) in [("tiny_nomask", false), ("tiny_mask", true)] {
        let g = Golden::open(&dir(case).join("golden.safetensors")).unwrap();
        assert_eq!(g.scalar_int("used_mask").unwrap() != 0, want_mask, "{case}");
        let mut cfg = T5Config::from_file(&dir(case).join("config.json")).unwrap();
        cfg.mask_in_encoder = want_mask;
        let mut ws = WeightStore::new();
        ws.load_dir(&dir(case)).unwrap();
        let mut b = GraphBuilder::new(&ws);
        t5::build_graph(&mut b, &cfg, 1, 40).unwrap();
        let graph = b.finish();
        let kinds: Vec<MaskKind> =
            graph.nodes.iter().filter_map(|n| if let Op::Attention(a) = &n.op { Some(a.mask) } else { None }).collect();
        assert_eq!(kinds.len(), cfg.num_layers);
        let want = if want_mask { MaskKind::HeadBiasKeys } else { MaskKind::HeadBias };
        assert!(kinds.iter().all(|&k| k == want), "{case}: {kinds:?}");
        // One bias gather for all layers.
        assert_eq!(graph.nodes.iter().filter(|n| matches!(n.op, Op::Gather)).count(), 2, "{case}: embedding + bias gathers");
    }
}

/// Masking really changes the result: the golden with the mask does not match a run without it.
#[test]
fn t5_mask_mode_matters() {
    let d = dir("tiny_mask");
    let cfg = T5Config::from_file(&d.join("config.json")).unwrap();
    assert!(!cfg.mask_in_encoder, "config.json has no engine field: default is diffusers' no-mask");
    let mut ws = WeightStore::new();
    ws.load_dir(&d).unwrap();
    let g = Golden::open(&d.join("golden.safetensors")).unwrap();
    let ids = g.ids("input_ids").unwrap();
    let mut b = GraphBuilder::new(&ws);
    t5::build_graph(&mut b, &cfg, 1, 40).unwrap();
    let graph = b.finish();
    let inputs = t5::graph_inputs(&cfg, 1, ids.i32().unwrap(), &[1.0; 40]).unwrap();
    let out = CpuBackend.compile(&graph, &ws).unwrap().run(&inputs).unwrap();
    let s = sgwam::tensor::compare(out[t5::OUTPUT].f32().unwrap(), g.f32("last_hidden_state").unwrap().f32().unwrap());
    assert!(s.max_rel > 1e-2, "without the mask the output must differ: {:.3e}", s.max_rel);
}

/// Buckets against torch's on the goldens (both max distances) and a few hand-checked values.
#[test]
fn t5_relative_position_buckets() {
    for case in CASES {
        let cfg = T5Config::from_file(&dir(case).join("config.json")).unwrap();
        let g = Golden::open(&dir(case).join("golden.safetensors")).unwrap();
        let (shape, want) = g.ints("relative_position_bucket").unwrap();
        let got = t5::relative_position_buckets(&cfg, shape[0]);
        let got: Vec<i64> = got.i32().unwrap().iter().map(|&x| x as i64).collect();
        assert_eq!(got, want, "{case}");
    }
    let b = |r| t5::relative_position_bucket(r, 32, 128);
    // r ≤ 0 → lower half, exact up to |r| < 8; r > 0 → upper half.
    assert_eq!((b(0), b(-1), b(-7), b(1), b(7)), (0, 1, 7, 17, 23));
    // log buckets: 8 + trunc(ln(a/8)/ln(16)·8); a = 16 → 10, a = 127 → 15, a ≥ 128 clamps to 15.
    assert_eq!((b(-16), b(-127), b(-128), b(-5000), b(16), b(5000)), (10, 15, 15, 15, 26, 31));
}

#[test]
fn t5_config_parsing_and_errors() {
    let cfg = T5Config::from_file(&dir("tiny_mask").join("config.json")).unwrap();
    assert_eq!((cfg.d_model, cfg.d_kv, cfg.num_heads, cfg.d_ff, cfg.num_layers), (32, 8, 4, 48, 2));
    assert_eq!((cfg.relative_attention_num_buckets, cfg.relative_attention_max_distance, cfg.max_length), (32, 20, 128));
    let ff = cfg.feed_forward().unwrap();
    assert!(ff.gated && ff.act == sgwam::graph::Unary::GeluTanh, "gated-gelu is gelu_new");
    let mut bad = cfg.clone();
    bad.feed_forward_proj = "gated-swoosh".into();
    assert!(bad.validate().unwrap_err().to_string().contains("swoosh"));
    let mut bad = cfg.clone();
    bad.relative_attention_max_distance = 8;
    assert!(bad.validate().unwrap_err().to_string().contains("relative_attention_max_distance"));
    let mut bad = cfg.clone();
    bad.eos_token_id = Some(64);
    assert!(bad.validate().unwrap_err().to_string().contains("eos_token_id"));
    // A missing field names itself and the file.
    let tmp = std::env::temp_dir().join(format!("sgwam_t5_cfg_{}.json", std::process::id()));
    std::fs::write(&tmp, r#"{"vocab_size": 10, "d_model": 8}"#).unwrap();
    let e = T5Config::from_file(&tmp).unwrap_err().to_string();
    std::fs::remove_file(&tmp).ok();
    assert!(e.contains("d_kv") && e.contains("sgwam_t5_cfg"), "{e}");
}

/// The embedding may be stored as encoder.embed_tokens.weight only; a missing or misshapen
/// tensor is an error naming it.
#[test]
fn t5_embedding_name_and_weight_errors() {
    let d = dir("tiny_nomask");
    let cfg = T5Config::from_file(&d.join("config.json")).unwrap();
    let mut ws = WeightStore::new();
    ws.load_dir(&d).unwrap();
    let g = Golden::open(&d.join("golden.safetensors")).unwrap();
    // Copy every tensor, renaming shared.weight.
    let mut renamed = WeightStore::new();
    for (name, w) in ws.iter() {
        let n = if name == "shared.weight" { "encoder.embed_tokens.weight" } else { name.as_str() };
        renamed.insert_as(n, w.dtype, &w.shape, &w.to_f32().unwrap());
    }
    assert_eq!(t5::embedding_name(&renamed), "encoder.embed_tokens.weight");
    let mut b = GraphBuilder::new(&renamed);
    t5::build_graph(&mut b, &cfg, 1, 40).unwrap();
    let graph = b.finish();
    let ids = g.ids("input_ids").unwrap();
    let inputs = t5::graph_inputs(&cfg, 1, ids.i32().unwrap(), &[1.0; 40]).unwrap();
    let out = CpuBackend.compile(&graph, &renamed).unwrap().run(&inputs).unwrap();
    let s = sgwam::tensor::compare(out[t5::OUTPUT].f32().unwrap(), g.f32("last_hidden_state").unwrap().f32().unwrap());
    assert!(s.max_rel <= 1e-4, "{:.3e}", s.max_rel);
    // Neither name → the error names both.
    let mut none = WeightStore::new();
    for (name, w) in renamed.iter().filter(|(n, _)| !n.contains("embed_tokens")) {
        none.insert_as(name, w.dtype, &w.shape, &w.to_f32().unwrap());
    }
    let mut b = GraphBuilder::new(&none);
    let e = t5::build_graph(&mut b, &cfg, 1, 40).unwrap_err().to_string();
    assert!(e.contains("shared.weight") && e.contains("encoder.embed_tokens.weight"), "{e}");
    // A wrong shape names the tensor.
    let mut wrong = renamed.clone();
    wrong.insert_f32("encoder.block.1.layer.1.DenseReluDense.wo.weight", &[32, 47], vec![0.5; 32 * 47]);
    let mut b = GraphBuilder::new(&wrong);
    let e = t5::build_graph(&mut b, &cfg, 1, 40).unwrap_err().to_string();
    assert!(e.contains("encoder.block.1.layer.1.DenseReluDense.wo.weight") && e.contains("[32, 48]"), "{e}");
}

/// The `sgwam-2b` text encoder (T5-XXL, 24 × 4096, 64 heads, FFN 10240) builds from a
/// shape-only store: every parameter named and shaped by the model code, 4.76 B of them.
#[test]
fn t5_xxl_graph_builds_shape_only() {
    let cfg = T5Config::xxl();
    let params = t5::parameter_shapes(&cfg).unwrap();
    assert_eq!(params.len(), 2 + 24 * 9 + 1, "embedding, bias table, 9 per layer, final norm");
    let n: usize = params.iter().map(|(_, s)| s.iter().product::<usize>()).sum();
    assert_eq!(n, cfg.parameters());
    assert!((4_700_000_000..4_800_000_000).contains(&n), "T5-XXL encoder parameters: {n}");
    assert!(params.iter().any(|(k, s)| k == "encoder.block.23.layer.1.DenseReluDense.wo.weight" && s == &[4096, 10240]));
    // Build against a shape-only bf16 store (as the public checkpoint names it) through the
    // normal, shape-checking builder: nothing to run, nothing loaded.
    let mut ws = WeightStore::new();
    for (k, s) in &params {
        let k = if k == "shared.weight" { "encoder.embed_tokens.weight" } else { k.as_str() };
        ws.insert_meta(k, DType::BF16, s);
    }
    let mut b = GraphBuilder::new(&ws);
    t5::build_graph(&mut b, &cfg, 1, cfg.max_length).unwrap();
    let g = b.finish();
    let h = g.op_histogram();
    assert_eq!((h["attention"], h["linear"], h["rms_norm"], h["glu"]), (24, 24 * 7, 49, 24));
    let out = g.outputs[0].1;
    assert_eq!(g.nodes[out].shape, [1, 128, 4096]);
    assert!(CpuBackend.compile(&g, &ws).is_err(), "a shape-only store cannot run");
}

/// The committed tiny tokenizer is exactly what the code builds, fits the tiny vocab and
/// tokenizes as designed.
#[test]
fn t5_tiny_tokenizer_asset() {
    let json = tokenizer::tiny_tokenizer_json().unwrap();
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/tiny/t5_tokenizer.json");
    if std::env::var("SGWAM_WRITE_ASSETS").is_ok() {
        std::fs::write(&path, &json).unwrap();
    }
    let committed = std::fs::read_to_string(&path).unwrap();
    assert_eq!(committed, json, "assets/tiny/t5_tokenizer.json drifted from tiny_tokenizer_json()");
    assert!(committed.len() <= 50_000, "{} bytes", committed.len());
    let cfg = T5Config::tiny();
    let tok = t5::T5Tokenizer::tiny(&cfg).unwrap();
    assert_eq!(tok.inner.get_vocab_size(true), cfg.vocab_size);
    let p = tok.pieces("Pick up the red cube.").unwrap();
    let toks: Vec<String> = p.iter().map(|&i| tok.inner.id_to_token(i as u32).unwrap()).collect();
    assert_eq!(toks, ["▁", "P", "i", "c", "k", "▁up", "▁the", "▁red", "▁cube", "."]);
    let p2 = tok.pieces("pick  up the  blocks").unwrap();
    let toks: Vec<String> = p2.iter().map(|&i| tok.inner.id_to_token(i as u32).unwrap()).collect();
    assert_eq!(toks, ["▁pick", "▁up", "▁the", "▁block", "s"]);
    assert_eq!(tok.inner.decode(&p2.iter().map(|&x| x as u32).collect::<Vec<_>>(), true).unwrap(), "pick up the blocks");
    // Unknown characters map to <unk> (2), never out of the vocab.
    assert!(tok.pieces("放 the cup").unwrap().contains(&2));
    // With special tokens the post-processor appends </s> like T5's own tokenizer.json.
    let e = tok.inner.encode("put it", true).unwrap();
    assert_eq!(e.get_ids().last(), Some(&1));
}

#[test]
fn t5_instruction_padding_and_truncation() {
    let cfg = T5Config { max_length: 8, ..T5Config::tiny() };
    let tok = t5::T5Tokenizer::tiny(&cfg).unwrap();
    let (ids, mask) = tok.encode("open the drawer").unwrap();
    let p = tok.pieces("open the drawer").unwrap();
    assert_eq!(p.len(), 3);
    assert_eq!(&ids[..4], &[p[0], p[1], p[2], 1]);
    assert_eq!(&ids[4..], &[0; 4]);
    assert_eq!(mask, [1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0]);
    // Truncated to max_length − 1 pieces, EOS kept last.
    let long = "pick up the red cube and put it on the blue plate";
    let (ids, mask) = tok.encode(long).unwrap();
    assert_eq!(&ids[..7], &tok.pieces(long).unwrap()[..7]);
    assert_eq!(ids[7], 1);
    assert!(mask.iter().all(|&m| m == 1.0));
    // Empty instruction: EOS alone.
    let (ids, mask) = tok.encode("").unwrap();
    assert_eq!((ids[0], ids[1], mask[0], mask[1]), (1, 0, 1.0, 0.0));
}

/// An episode encodes its instruction once: the second call is a cache hit and does not run
/// the graph; the cache is an LRU of 16.
#[test]
fn t5_encoder_cache_runs_once() {
    let mut enc = TextEncoder::tiny(7).unwrap();
    let be = CpuBackend;
    let (h1, m1) = enc.encode(&be, "pick up the red cube").unwrap();
    assert_eq!(enc.runs(), 1);
    assert_eq!(h1.shape, [1, 32, 32]);
    assert_eq!(m1.shape, [1, 32]);
    assert!(h1.f32().unwrap().iter().all(|x| x.is_finite()));
    let (h2, m2) = enc.encode(&be, "pick up the red cube").unwrap();
    assert_eq!(enc.runs(), 1, "the second call must not run the graph");
    assert_eq!((h1.clone(), m1), (h2, m2));
    let (h3, _) = enc.encode(&be, "open the drawer").unwrap();
    assert_eq!(enc.runs(), 2);
    assert_ne!(h1, h3);
    // Fill past capacity: the oldest instruction is evicted, a recent one stays.
    for i in 0..TextEncoderCache::DEFAULT_CAPACITY {
        enc.encode(&be, &format!("move {i}")).unwrap();
    }
    assert_eq!(enc.cache.len(), TextEncoderCache::DEFAULT_CAPACITY);
    assert!(!enc.cache.contains("pick up the red cube") && enc.cache.contains("move 15"));
    let runs = enc.runs();
    enc.encode(&be, "pick up the red cube").unwrap();
    assert_eq!(enc.runs(), runs + 1, "evicted: runs again");
    // The cached result equals a fresh run on the device backend.
    let mut enc2 = TextEncoder::tiny(7).unwrap();
    let (hg, _) = enc2.encode(crate::harness::gpu(), "pick up the red cube").unwrap();
    let s = sgwam::tensor::compare(hg.f32().unwrap(), h1.f32().unwrap());
    assert!(s.max_rel <= 1e-3, "wgpu vs cpu on the tiny preset: {:.3e}", s.max_rel);
}

/// LRU order: a hit refreshes an entry.
#[test]
fn t5_cache_lru_order() {
    let mut c = TextEncoderCache::new(2);
    let t = |v: f32| (Tensor::new(&[1], vec![v]).unwrap(), Tensor::new(&[1], vec![1.0]).unwrap());
    c.insert("a", t(1.0));
    c.insert("b", t(2.0));
    assert!(c.get("a").is_some());
    c.insert("c", t(3.0));
    assert!(c.contains("a") && c.contains("c") && !c.contains("b"));
    assert_eq!((c.hits, c.misses), (1, 0));
    assert!(c.get("b").is_none());
    assert_eq!(c.misses, 1);
}

/// The full-width golden (T5-XXL widths, bf16 weights, 128 tokens; not committed: GBs, see
/// docs/golden/t5.md for the command that writes it, or gen_full_size.py t5 --f64-reference for
/// all 24 layers): the CPU reference and every wgpu variant named in SGWAM_T5_FULL_VARIANTS
/// (`;`-separated, "cpu" for the reference; default: all the device supports; on lavapipe the
/// Naive and Gpu tilings take hours at these widths, their linears sum in the same order as
/// the others, see ops_precision.rs) against the golden's float64 output, each within
/// `golden::BASELINE_FACTOR`× PyTorch f32's own error against it.
#[test]
#[ignore = "needs SGWAM_T5_FULL_GOLDEN=<dir written by gen_t5.py --xxl-widths --f64-reference>; minutes per variant"]
fn t5_full_width_golden_vs_float64() {
    let d = PathBuf::from(std::env::var("SGWAM_T5_FULL_GOLDEN").expect("SGWAM_T5_FULL_GOLDEN: the full-width golden's directory"));
    let golden = d.join("golden.safetensors");
    let want: Option<Vec<String>> =
        std::env::var("SGWAM_T5_FULL_VARIANTS").ok().map(|s| s.split(';').map(|v| v.trim().to_string()).collect());
    let mut table = vec![];
    let mut run = |name: String, be: &dyn Backend| {
        let t = std::time::Instant::now();
        let r = sgwam::verify::verify("t5", &d, &golden, be, Some(1e-3)).unwrap_or_else(|e| panic!("{name}: {e}"));
        r.print();
        let row = r.rows.iter().find(|r| r.output == "last_hidden_state vs float64").expect("the golden has last_hidden_state_f64");
        let torch = r.rows.iter().find(|r| r.output == "last_hidden_state").unwrap();
        table.push((name, row.stats, row.baseline.unwrap(), torch.stats.max_rel, row.ok(r.tol), t.elapsed().as_secs_f64()));
    };
    // "cpu" in the list selects the CPU reference (always run without a list): at 24 layers its
    // f32 copy of the weights (19 GB) does not fit beside the test's other memory.
    if want.as_ref().is_none_or(|w| w.iter().any(|x| x == "cpu")) {
        run("cpu reference".into(), &CpuBackend);
    }
    for v in crate::harness::variants() {
        if want.as_ref().is_some_and(|w| !w.iter().any(|x| *x == v.describe())) {
            continue;
        }
        run(format!("wgpu {}", v.describe()), &crate::harness::gpu().with_variants(v));
    }
    println!("\n| backend | max_rel vs f64 | nmse vs f64 | × PyTorch f32 (max_rel / √nmse) | max_rel vs PyTorch f32 | s |");
    for (name, s, b, vs_torch, _, secs) in &table {
        println!(
            "| {name} | {:.3e} | {:.3e} | {:.2} / {:.2} | {vs_torch:.3e} | {secs:.0} |",
            s.max_rel,
            s.nmse,
            s.max_rel / b.max_rel,
            (s.nmse / b.nmse).sqrt()
        );
    }
    let b = table[0].2;
    println!("| PyTorch f32 | {:.3e} | {:.3e} | 1 / 1 | 0 | |", b.max_rel, b.nmse);
    assert!(table.iter().any(|r| r.0.starts_with("wgpu")), "no wgpu variant ran (SGWAM_T5_FULL_VARIANTS = {want:?})");
    for (name, s, b, _, ok, _) in &table {
        assert!(ok, "{name}: max_rel {:.3e} nmse {:.3e} vs PyTorch f32's {:.3e} / {:.3e}: above 2×", s.max_rel, s.nmse, b.max_rel, b.nmse);
    }
}
