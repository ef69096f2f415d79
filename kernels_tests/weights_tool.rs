//! The `weights_tool` binary end to end: init → inspect, spec files, and convert from
//! upstream-layout checkpoint directories (built here from a tiny init bundle) back into a
//! bundle with bit-identical tensors; plus its error paths.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use sgwam::bundle::writer::{SafetensorsWriter, TensorMeta};
use sgwam::bundle::{Bundle, Component, LoadOptions, NormMode};
use sgwam::policy::params::component_params;
use sgwam::tensor::DType;
use sgwam::weights::WeightStore;

use crate::bundle::Scratch;

pub fn tool(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_weights_tool")).args(args).output().expect("weights_tool runs");
    (out.status.success(), String::from_utf8_lossy(&out.stdout).to_string(), String::from_utf8_lossy(&out.stderr).to_string())
}

fn ok(args: &[&str]) -> String {
    let (s, o, e) = tool(args);
    assert!(s, "weights_tool {args:?} failed:\n{e}\n{o}");
    o
}

fn fails(args: &[&str]) -> String {
    let (s, o, e) = tool(args);
    assert!(!s, "weights_tool {args:?} should fail:\n{o}");
    e
}

pub fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// `weights_tool convert` of the upstream layout `upstream_from` writes under `up`, into `out`.
pub fn convert_args(up: &Path, out: &Path) -> Vec<String> {
    [
        "convert",
        "--qwen",
        p(&up.join("qwen")),
        "--t5",
        p(&up.join("repo/text_encoder")),
        "--ltx",
        p(&up.join("repo")),
        "--vae",
        p(&up.join("repo")),
        "--heads",
        p(&up.join("heads.safetensors")),
        "--out",
        p(out),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

fn expect(c: Component, cfg: &serde_json::Value) -> sgwam::Result<Vec<(String, Vec<usize>)>> {
    component_params(c, cfg)
}

#[test]
fn cli_init_and_inspect() {
    let s = Scratch::new("cli_init");
    let out = s.path().join("b");
    ok(&["init", "--preset", "tiny", "--seed", "3", "--out", p(&out), "--cameras", "front,wrist"]);
    let txt = ok(&["inspect", p(&out), "--check"]);
    for want in [
        "preset tiny",
        "cameras: front, wrist",
        "mode fast, 10 steps",
        "H = 8 × A = 7",
        "wam",
        "sgwam.resampler_tg",
        "check: tensors match",
    ] {
        assert!(txt.contains(want), "inspect output lacks {want:?}:\n{txt}");
    }
    let t = ok(&["inspect", p(&out), "--tensors"]);
    assert!(t.contains("model.language_model.layers.0.linear_attn.A_log f32 [4]"), "{t}");
    // a second init into the same directory needs --force, and is bit-identical for the same seed
    let e = fails(&["init", "--preset", "tiny", "--out", p(&out)]);
    assert!(e.contains("not empty") && e.contains("--force"), "{e}");
    let before = std::fs::read(out.join("wam/model.safetensors")).unwrap();
    ok(&["init", "--preset", "tiny", "--seed", "3", "--out", p(&out), "--force", "--threads", "1"]);
    assert_eq!(before, std::fs::read(out.join("wam/model.safetensors")).unwrap());
    // f32 storage
    let o32 = s.path().join("b32");
    ok(&["init", "--preset", "tiny", "--out", p(&o32), "--dtype", "f32"]);
    let b = Bundle::open(&o32).unwrap();
    assert!(b.store(Component::Wam).iter().all(|(_, w)| w.dtype == DType::F32));
    // errors
    assert!(fails(&["init", "--preset", "huge", "--out", p(&s.path().join("x"))]).contains("known: tiny, small, sgwam-2b"));
    assert!(fails(&["init", "--preset", "tiny", "--dtype", "f64", "--out", p(&s.path().join("y"))]).contains("--dtype"));
    let e = fails(&["inspect", p(&s.path().join("missing"))]);
    assert!(e.contains("does not exist"), "{e}");
}

#[test]
fn cli_init_from_spec_file() {
    let s = Scratch::new("cli_spec");
    let cfg = sgwam::policy::params::param_specs("tiny").unwrap();
    let mut comps = serde_json::Map::new();
    for c in &cfg {
        let mut o = serde_json::json!({"config": c.config});
        if c.component == Component::Vae {
            // explicit (fake) parameter list for one component, derived lists for the others
            o["params"] =
                serde_json::json!([["latents_mean", [16]], ["latents_std", [16]], ["encoder.conv_in.conv.weight", [4, 48, 3, 3, 3]]]);
        }
        for (k, v) in [("tokenizer", &c.tokenizer), ("preprocessor", &c.preprocessor), ("scheduler", &c.scheduler)] {
            if let Some(v) = v {
                o[k] = v.clone();
            }
        }
        comps.insert(c.component.name().into(), o);
    }
    let spec = s.path().join("spec.json");
    std::fs::write(&spec, serde_json::to_string(&serde_json::json!({"preset": "fake", "components": comps})).unwrap()).unwrap();
    let out = s.path().join("b");
    // a hand-made parameter list is what `sgwam run` refuses: so does init, unless told
    let e = fails(&["init", "--spec", p(&spec), "--out", p(&out)]);
    assert!(e.contains("vae: missing tensor") && e.contains("nothing was written"), "{e}");
    assert!(!out.exists(), "a refused init leaves no output directory");
    assert_eq!(std::fs::read_dir(s.path()).unwrap().count(), 1, "no staging directory is left behind");
    ok(&["init", "--spec", p(&spec), "--out", p(&out), "--no-validate"]);
    let b = Bundle::open(&out).unwrap();
    assert_eq!(b.store(Component::Vae).len(), 3);
    assert_eq!(b.manifest.preset.as_deref(), Some("fake"));
    std::fs::write(&spec, r#"{"components": {"vae": {"config": {}, "params": [["x", "oops"]]}}}"#).unwrap();
    let e = fails(&["init", "--spec", p(&spec), "--out", p(&s.path().join("c"))]);
    assert!(e.contains("components.vae.params[0]"), "{e}");
}

fn write_st(path: &Path, tensors: &[(String, DType, Vec<usize>, Vec<u8>)], meta: &BTreeMap<String, String>) {
    let metas = tensors.iter().map(|(n, d, s, _)| TensorMeta::new(n.clone(), *d, s)).collect();
    let mut w = SafetensorsWriter::create(path, metas, meta).unwrap();
    for m in w.order().to_vec() {
        w.write_tensor(&m.name, &tensors.iter().find(|t| t.0 == m.name).unwrap().3).unwrap();
    }
    w.finish().unwrap();
}

type Tensors = Vec<(String, DType, Vec<usize>, Vec<u8>)>;

fn tensors_of(store: &WeightStore, keep: impl Fn(&str) -> bool) -> Tensors {
    store.iter().filter(|(n, _)| keep(n)).map(|(n, w)| (n.clone(), w.dtype, w.shape.clone(), w.bytes().unwrap().to_vec())).collect()
}

fn json(path: &Path, v: &serde_json::Value) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, serde_json::to_string_pretty(v).unwrap()).unwrap();
}

/// Lays a bundle out as upstream checkpoints: Qwen dir (2 shards + index, plus lm_head/mtp
/// tensors convert must drop), T5 dir (decoder + duplicate embedding to drop; tokenizer in a
/// sibling tokenizer/ dir), LTX repo root (transformer/ + scheduler/), VAE dir, heads file +
/// heads config (with normalization statistics and cameras).
pub fn upstream_from(b: &Bundle, root: &Path) {
    let planner = b.store(Component::Planner);
    let all = tensors_of(planner, |_| true);
    let (a, rest): (Tensors, Tensors) = all.into_iter().partition(|t| t.0.starts_with("model.visual"));
    let mut rest = rest;
    let q = root.join("qwen");
    std::fs::create_dir_all(&q).unwrap();
    let h = b.config(Component::Planner)["text_config"]["hidden_size"].as_u64().unwrap() as usize;
    rest.push(("lm_head.weight".into(), DType::F32, vec![2, h], vec![0; 8 * h]));
    rest.push(("mtp.layers.0.w".into(), DType::F32, vec![1], vec![0; 4]));
    write_st(&q.join("model-00001-of-00002.safetensors"), &a, &BTreeMap::new());
    write_st(&q.join("model-00002-of-00002.safetensors"), &rest, &BTreeMap::new());
    let mut wm = serde_json::Map::new();
    for t in &a {
        wm.insert(t.0.clone(), "model-00001-of-00002.safetensors".into());
    }
    for t in &rest {
        wm.insert(t.0.clone(), "model-00002-of-00002.safetensors".into());
    }
    json(&q.join("model.safetensors.index.json"), &serde_json::json!({"metadata": {}, "weight_map": wm}));
    json(&q.join("config.json"), b.config(Component::Planner));
    json(&q.join("preprocessor_config.json"), b.preprocessor());
    std::fs::copy(b.tokenizer_path(Component::Planner).unwrap(), q.join("tokenizer.json")).unwrap();
    std::fs::write(q.join("tokenizer_config.json"), "{}").unwrap();

    let t5 = root.join("repo/text_encoder");
    std::fs::create_dir_all(&t5).unwrap();
    let mut tt = tensors_of(b.store(Component::TextEncoder), |_| true);
    let shared = tt.iter().find(|t| t.0 == "shared.weight").unwrap().clone();
    tt.push(("encoder.embed_tokens.weight".into(), shared.1, shared.2.clone(), shared.3.clone()));
    tt.push(("decoder.block.0.layer.0.SelfAttention.q.weight".into(), DType::BF16, vec![2, 2], vec![0; 8]));
    write_st(&t5.join("model.safetensors"), &tt, &BTreeMap::new());
    json(&t5.join("config.json"), b.config(Component::TextEncoder));
    std::fs::create_dir_all(root.join("repo/tokenizer")).unwrap();
    std::fs::copy(b.tokenizer_path(Component::TextEncoder).unwrap(), root.join("repo/tokenizer/tokenizer.json")).unwrap();

    let heads = |n: &str| n.starts_with("sgwam.") || n.starts_with("action_expert.") || n.contains(".attn_guid.");
    let wam = b.store(Component::Wam);
    let ltx = root.join("repo/transformer");
    std::fs::create_dir_all(&ltx).unwrap();
    write_st(&ltx.join("diffusion_pytorch_model.safetensors"), &tensors_of(wam, |n| !heads(n)), &BTreeMap::new());
    let mut lcfg = b.config(Component::Wam)["transformer"].clone();
    lcfg["_class_name"] = "LTXVideoTransformer3DModel".into();
    lcfg["_diffusers_version"] = "0.43.0".into();
    json(&ltx.join("config.json"), &lcfg);
    json(&root.join("repo/scheduler/scheduler_config.json"), b.entry(Component::Wam).scheduler.as_ref().unwrap());

    let vae = root.join("repo/vae");
    std::fs::create_dir_all(&vae).unwrap();
    write_st(&vae.join("diffusion_pytorch_model.safetensors"), &tensors_of(b.store(Component::Vae), |_| true), &BTreeMap::new());
    json(&vae.join("config.json"), b.config(Component::Vae));

    write_st(&root.join("heads.safetensors"), &tensors_of(wam, heads), &BTreeMap::new());
    let mut hc = b.config(Component::Wam).clone();
    hc.as_object_mut().unwrap().remove("transformer");
    hc["normalization"] = serde_json::json!({
        "action": {"mode": "quantile", "q01": [-1.0, -1.0, -1.0, -0.5, -0.5, -0.5, 0.0], "q99": [1.0, 1.0, 1.0, 0.5, 0.5, 0.5, 1.0]},
        "state": {"mode": "mean_std", "mean": vec![0.0; 8], "std": vec![1.0; 8], "eps": 1e-6}
    });
    hc["cameras"] = serde_json::json!(["agentview", "wrist"]);
    json(&root.join("heads.json"), &hc);
}

fn same_tensors(a: &WeightStore, b: &WeightStore, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: tensor counts");
    for (n, w) in a.iter() {
        let v = b.get(n).unwrap_or_else(|_| panic!("{what}: {n} missing"));
        assert_eq!((w.dtype, &w.shape), (v.dtype, &v.shape), "{what}: {n}");
        assert_eq!(w.bytes().unwrap(), v.bytes().unwrap(), "{what}: {n} bytes differ");
    }
}

#[test]
fn cli_convert_roundtrip() {
    let s = Scratch::new("cli_convert");
    let src = s.path().join("src");
    ok(&["init", "--preset", "tiny", "--seed", "11", "--out", p(&src)]);
    let orig = Bundle::open(&src).unwrap();
    let up = s.path().join("up");
    upstream_from(&orig, &up);
    let out = s.path().join("out");
    let base = |out: &Path| convert_args(&up, out);
    let args = base(&out);
    let (succ, _, err) = tool(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(succ, "convert failed:\n{err}");
    assert!(err.contains("planner: left out 2 tensor(s)") && err.contains("text_encoder: left out 2 tensor(s)"), "{err}");
    let b = Bundle::load(&out, &LoadOptions { check_finite: true, expected: Some(&expect), ..LoadOptions::default() }).unwrap();
    for c in Component::ALL {
        same_tensors(orig.store(c), b.store(c), c.name());
    }
    assert_eq!(b.config(Component::Planner), orig.config(Component::Planner));
    assert_eq!(b.config(Component::Wam), orig.config(Component::Wam), "heads config + LTX transformer config = the wam config");
    assert_eq!(b.cameras(), &["agentview".to_string(), "wrist".to_string()]);
    assert_eq!(b.normalization().action.mode, NormMode::Quantile);
    assert_eq!(b.unnormalize_actions(&[1.0, -1.0, 0.0, 1.0, -1.0, 0.0, 0.5]).unwrap(), vec![1.0, -1.0, 0.0, 0.5, -0.5, 0.0, 0.75]);
    assert!(out.join("planner/tokenizer_config.json").is_file());
    assert_eq!(b.entry(Component::Planner).files, vec!["planner/tokenizer_config.json".to_string()]);

    // --dtype f32: values widened exactly; f32 tensors stay f32
    let out32 = s.path().join("out32");
    let mut a32 = base(&out32);
    a32.extend(["--dtype".into(), "f32".into(), "--shard-size-gb".into(), "0.0001".into()]);
    ok(&a32.iter().map(String::as_str).collect::<Vec<_>>());
    let b32 = Bundle::open(&out32).unwrap();
    assert!(b32.entry(Component::Planner).weights.len() > 1, "small shard size splits the planner");
    for (n, w) in orig.store(Component::Wam).iter() {
        let v = b32.store(Component::Wam).get(n).unwrap();
        assert_eq!(v.dtype, DType::F32);
        assert_eq!(v.to_f32().unwrap(), w.to_f32().unwrap(), "{n}");
    }

    // openpi statistics need --norm-mode
    let stats = s.path().join("norm_stats.json");
    json(
        &stats,
        &serde_json::json!({"norm_stats": {
        "actions": {"mean": vec![0.0; 7], "std": vec![2.0; 7], "q01": vec![-1.0; 7], "q99": vec![1.0; 7]},
        "state": {"mean": vec![0.0; 8], "std": vec![1.0; 8], "q01": vec![-1.0; 8], "q99": vec![1.0; 8]}}}),
    );
    let o2 = s.path().join("o2");
    let mut a2 = base(&o2);
    a2.extend(["--stats".into(), p(&stats).into(), "--cameras".into(), "c1".into()]);
    let e = fails(&a2.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(e.contains("--norm-mode"), "{e}");
    a2.extend(["--norm-mode".into(), "mean_std".into()]);
    ok(&a2.iter().map(String::as_str).collect::<Vec<_>>());
    let b2 = Bundle::open(&o2).unwrap();
    assert_eq!(b2.cameras(), &["c1".to_string()]);
    assert_eq!(b2.normalization().action.std, Some(vec![2.0; 7]));

    // a NaN in the heads: no sgwam.json, the tensor named
    let mut heads = WeightStore::new();
    heads.load_safetensors(&up.join("heads.safetensors")).unwrap();
    let mut t = tensors_of(&heads, |_| true);
    drop(heads);
    let (_, d, _, bytes) = t.iter_mut().find(|x| x.0 == "sgwam.fusion.gate").unwrap();
    assert_eq!(*d, DType::BF16);
    bytes[..2].copy_from_slice(&half::bf16::NAN.to_bits().to_le_bytes());
    write_st(&up.join("heads.safetensors"), &t, &BTreeMap::new());
    let o3 = s.path().join("o3");
    let e = fails(&base(&o3).iter().map(String::as_str).collect::<Vec<_>>());
    assert!(e.contains("sgwam.fusion.gate") && e.contains("NaN/Inf"), "{e}");
    assert!(!o3.join("sgwam.json").exists());

    // heads config disagreeing with the LTX checkpoint
    let mut hc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(up.join("heads.json")).unwrap()).unwrap();
    hc["transformer"] = serde_json::json!({"num_layers": 5});
    json(&up.join("bad_heads.json"), &hc);
    let mut a4 = base(&s.path().join("o4"));
    a4.extend(["--heads-config".into(), p(&up.join("bad_heads.json")).into()]);
    let e = fails(&a4.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(e.contains("transformer.num_layers = 5"), "{e}");

    // missing inputs are named
    std::fs::remove_file(up.join("qwen/preprocessor_config.json")).unwrap();
    let e = fails(&base(&s.path().join("o5")).iter().map(String::as_str).collect::<Vec<_>>());
    assert!(e.contains("preprocessor_config.json is missing"), "{e}");
}
