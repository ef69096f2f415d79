//! Bundles: parameter lists against the golden checkpoints, random init, every validation
//! failure mode (each a clear error, never a panic), normalization, the streaming writer,
//! tokenizers of init bundles, and `.npy` output.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use sgwam::bundle::init::{
    chunk_seed, fill, generate_tensor, glob, rule_for, storage_dtype, write_random_bundle, Init, InitOptions, RULES,
};
use sgwam::bundle::presets::{preset_configs, ComponentSpec, PRESETS};
use sgwam::bundle::validate::{read_header, scan_file_finite};
use sgwam::bundle::writer::{plan_shards, SafetensorsWriter, TensorMeta};
use sgwam::bundle::{Bundle, Component, LoadOptions, NormMode, NormStats, Normalization, ParamList};
use sgwam::error::Error;
use sgwam::policy::params::{component_params, param_specs};
use sgwam::sampler::Mode;
use sgwam::tensor::{numel, DType};
use sgwam::weights::WeightStore;

pub fn golden(rel: &str) -> PathBuf {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/kernels_tests/golden")).join(rel)
}

/// A fresh, empty scratch directory (removed again by `Scratch::drop`).
pub struct Scratch(pub PathBuf);

impl Scratch {
    pub fn new(name: &str) -> Scratch {
        let p = std::env::temp_dir().join(format!("sgwam_test_{name}_{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        Scratch(p)
    }
    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn store_params(path: &Path) -> ParamList {
    let mut s = WeightStore::new();
    s.load_safetensors(path).unwrap();
    s.iter().map(|(n, w)| (n.clone(), w.shape.clone())).collect()
}

fn sorted(mut v: ParamList) -> ParamList {
    v.sort();
    v
}

fn read_cfg(rel: &str) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(golden(rel)).unwrap()).unwrap()
}

#[test]
fn param_lists_match_golden_checkpoints() {
    for case in ["qwen3_5/tiny_f32", "qwen3_5/tiny_bf16_two_images", "qwen3_5/tiny_vheads"] {
        let want = sorted(store_params(&golden(&format!("{case}/model.safetensors"))));
        let got = sorted(component_params(Component::Planner, &read_cfg(&format!("{case}/config.json"))).unwrap());
        assert_eq!(got, want, "planner params of {case}");
    }
    for case in ["t5/tiny_mask", "t5/tiny_nomask"] {
        let want = sorted(store_params(&golden(&format!("{case}/model.safetensors"))));
        let got = sorted(component_params(Component::TextEncoder, &read_cfg(&format!("{case}/config.json"))).unwrap());
        assert_eq!(got, want, "text_encoder params of {case}");
    }
    for case in ["ltx_vae/tiny_091", "ltx_vae/tiny_095"] {
        let want = sorted(store_params(&golden(&format!("{case}/diffusion_pytorch_model.safetensors"))));
        let got = sorted(component_params(Component::Vae, &read_cfg(&format!("{case}/config.json"))).unwrap());
        assert_eq!(got, want, "vae params of {case}");
    }
    // wam = LTX + attn_guid + action_expert (wam_tiny) + sgwam.* heads (resampler_fusion)
    let mut want = store_params(&golden("sgwam/wam_tiny/model.safetensors"));
    want.extend(store_params(&golden("sgwam/resampler_fusion/model.safetensors")));
    let got = sorted(component_params(Component::Wam, &read_cfg("sgwam/wam_tiny/config.json")).unwrap());
    assert_eq!(got, sorted(want), "wam params of the tiny goldens");
}

/// docs/sgwam_heads.md §1 parameter counts of the guidance branch, action expert and heads.
#[test]
fn wam_param_counts_match_the_heads_doc() {
    let count = |preset: &str, f: &dyn Fn(&str) -> bool| -> usize {
        let cfg = preset_configs(preset).unwrap();
        component_params(Component::Wam, &cfg.wam).unwrap().iter().filter(|(n, _)| f(n)).map(|(_, s)| numel(s)).sum()
    };
    for (preset, guid, ae, heads) in
        [("sgwam-2b", 470.1e6, 478.0e6, 64.8e6), ("small", 4.2e6, 4.75e6, 4.1e6), ("tiny", 33.5e3, 50.6e3, 70.4e3)]
    {
        let g = count(preset, &|n| n.contains(".attn_guid."));
        let a = count(preset, &|n| n.starts_with("action_expert."));
        let h = count(preset, &|n| n.starts_with("sgwam."));
        for (what, got, want) in [("guidance", g, guid), ("action expert", a, ae), ("heads", h, heads)] {
            assert!((got as f64 - want).abs() / want < 0.002, "{preset} {what}: {got} vs doc {want}");
        }
    }
}

#[test]
fn presets_fit_spec_sizes() {
    for p in PRESETS {
        let specs = param_specs(p).unwrap();
        assert_eq!(specs.len(), 4);
        let cfg = |c: Component| &specs.iter().find(|s| s.component == c).unwrap().config;
        let wam = cfg(Component::Wam);
        assert_eq!(cfg(Component::Planner)["text_config"]["hidden_size"], wam["planner"]["hidden_size"], "{p}");
        assert_eq!(cfg(Component::TextEncoder)["d_model"], wam["transformer"]["caption_channels"], "{p}");
        assert_eq!(cfg(Component::Vae)["latent_channels"], wam["transformer"]["in_channels"], "{p}");
        for s in &specs {
            let mut names: Vec<&String> = s.params.iter().map(|(n, _)| n).collect();
            names.sort();
            names.dedup();
            assert_eq!(names.len(), s.params.len(), "{p} {}: duplicate names", s.component);
        }
    }
    // SPEC §9 / §2 for sgwam-2b: bf16 bytes per component
    let specs = param_specs("sgwam-2b").unwrap();
    let gb = |c: Component| {
        specs.iter().find(|s| s.component == c).unwrap().params.iter().map(|(_, s)| numel(s)).sum::<usize>() as f64 * 2.0 / 1e9
    };
    let (pl, t5, vae, wam) = (gb(Component::Planner), gb(Component::TextEncoder), gb(Component::Vae), gb(Component::Wam));
    eprintln!("sgwam-2b bf16 GB: planner {pl:.2}, t5 {t5:.2}, vae {vae:.2}, wam {wam:.2}");
    assert!((4.0..4.8).contains(&pl), "planner ≈ 4.4 GB, got {pl}");
    assert!((9.0..10.0).contains(&t5), "T5-XXL encoder ≈ 9.5 GB, got {t5}");
    // LTX-Video 0.9.1's VAE (decoder 256/512/1024 wide, 5–8 resnets per block) is 0.935 B
    // parameters = 1.87 GB in bf16, above SPEC §9's 0.4–1.4 GB estimate (0.9.0's is ~0.4 GB).
    assert!((1.8..1.95).contains(&vae), "VAE 0.9.1 ≈ 1.87 GB, got {vae}");
    assert!((5.5..7.5).contains(&wam), "DiT + guidance 4.8 GB + action expert ~1 GB + heads, got {wam}");
    let tiny = preset_configs("tiny").unwrap();
    assert_eq!(tiny.wam["action_expert"]["action_horizon"], 8);
    assert_eq!(tiny.wam["transformer"]["num_layers"], 2);
    assert!(preset_configs("huge").unwrap_err().to_string().contains("tiny"));
}

// ---- random init ------------------------------------------------------------------

fn fake_params(c: Component) -> ParamList {
    let p = |v: &[(&str, &[usize])]| v.iter().map(|(n, s)| (n.to_string(), s.to_vec())).collect();
    match c {
        Component::Planner => p(&[
            ("model.language_model.embed_tokens.weight", &[272, 64]),
            ("model.language_model.layers.0.linear_attn.A_log", &[4]),
            ("model.language_model.layers.0.input_layernorm.weight", &[64]),
            ("model.language_model.layers.0.mlp.up_proj.weight", &[128, 64]),
        ]),
        Component::TextEncoder => p(&[("shared.weight", &[272, 32]), ("encoder.final_layer_norm.weight", &[32])]),
        Component::Vae => p(&[("latents_mean", &[16]), ("latents_std", &[16]), ("encoder.conv_in.conv.weight", &[8, 48, 3, 3, 3])]),
        Component::Wam => p(&[
            ("proj_in.weight", &[64, 16]),
            ("proj_in.bias", &[64]),
            ("transformer_blocks.0.attn1.norm_q.weight", &[64]),
            ("transformer_blocks.0.scale_shift_table", &[6, 64]),
            ("action_expert.action_out.weight", &[7, 32]),
        ]),
    }
}

/// Tiny preset configs and tokenizers with a handful of fake tensors: fast malformation tests.
pub fn fake_specs() -> Vec<ComponentSpec> {
    param_specs("tiny")
        .unwrap()
        .into_iter()
        .map(|mut s| {
            s.params = fake_params(s.component);
            s
        })
        .collect()
}

fn fake_expected(c: Component, _cfg: &serde_json::Value) -> sgwam::Result<ParamList> {
    Ok(fake_params(c))
}

fn opts_quiet(seed: u64) -> InitOptions {
    InitOptions { seed, threads: 2, progress_min_bytes: u64::MAX, preset: "fake".into(), ..InitOptions::default() }
}

fn load_fake(dir: &Path) -> sgwam::Result<Bundle> {
    Bundle::load(dir, &LoadOptions { check_finite: true, expected: Some(&fake_expected), ..LoadOptions::default() })
}

#[test]
fn init_tiny_preset_loads_and_validates() {
    let s = Scratch::new("init_tiny");
    let specs = param_specs("tiny").unwrap();
    let m = write_random_bundle(s.path(), &specs, &InitOptions { preset: "tiny".into(), ..opts_quiet(7) }).unwrap();
    assert_eq!(m.preset.as_deref(), Some("tiny"));
    let expect = |c: Component, cfg: &serde_json::Value| component_params(c, cfg);
    let b = Bundle::load(s.path(), &LoadOptions { check_finite: true, expected: Some(&expect), ..LoadOptions::default() }).unwrap();
    assert_eq!(b.dims.action_dim, 7);
    assert_eq!(b.dims.state_dim, 8);
    assert_eq!(b.dims.action_horizon, 8);
    assert_eq!(b.sampler.mode, Mode::Fast);
    assert_eq!(b.sampler.num_steps, 10);
    assert_eq!(b.sampler.action_shift, 5.0);
    assert_eq!(b.sampler.guidance_scale, 1.0);
    assert_eq!(b.cameras(), &["image".to_string(), "wrist_image".to_string()]);
    assert_eq!(b.scheduler, sgwam::sampler::FlowMatchConfig::ltx_video());
    for c in Component::ALL {
        let want: usize = specs.iter().find(|s| s.component == c).unwrap().params.iter().map(|(_, s)| numel(s)).sum();
        assert_eq!(b.param_count(c), want, "{c}");
    }
    // upstream dtypes: A_log and the DeltaNet norm f32, the rest bf16
    let st = b.store(Component::Planner);
    assert_eq!(st.get("model.language_model.layers.0.linear_attn.A_log").unwrap().dtype, DType::F32);
    assert_eq!(st.get("model.language_model.layers.0.linear_attn.norm.weight").unwrap().dtype, DType::F32);
    assert_eq!(st.get("model.language_model.embed_tokens.weight").unwrap().dtype, DType::BF16);
    // the same bundle validated against the wrong preset's lists fails, naming tensors
    let small = |c: Component, _: &serde_json::Value| component_params(c, &preset_configs("small").unwrap().config(c).clone());
    let e = Bundle::load(s.path(), &LoadOptions { check_finite: false, expected: Some(&small), ..LoadOptions::default() })
        .unwrap_err()
        .to_string();
    assert!(e.contains("has shape") && e.contains("missing tensor"), "{e}");
    // identity statistics: unnormalize is the identity
    let x = [0.25f32, -1.0, 3.0, 0.0, 1.0, 2.0, -0.5];
    assert_eq!(b.unnormalize_actions(&x).unwrap(), x.to_vec());
    assert!(matches!(b.unnormalize_actions(&x[..6]), Err(Error::Shape(_))));
    assert!(matches!(b.normalize_state(&x), Err(Error::Input(_))));
}

#[test]
fn init_is_deterministic_and_thread_independent() {
    let (a, b, c) = (Scratch::new("det_a"), Scratch::new("det_b"), Scratch::new("det_c"));
    let specs = fake_specs();
    write_random_bundle(a.path(), &specs, &InitOptions { threads: 1, ..opts_quiet(3) }).unwrap();
    write_random_bundle(b.path(), &specs, &InitOptions { threads: 4, ..opts_quiet(3) }).unwrap();
    write_random_bundle(c.path(), &specs, &opts_quiet(4)).unwrap();
    for comp in Component::ALL {
        let f = format!("{}/model.safetensors", comp.name());
        let (x, y, z) = (
            std::fs::read(a.path().join(&f)).unwrap(),
            std::fs::read(b.path().join(&f)).unwrap(),
            std::fs::read(c.path().join(&f)).unwrap(),
        );
        assert_eq!(x, y, "{f}: thread count changed the values");
        assert_ne!(x, z, "{f}: a different seed gave the same values");
    }
    // chunked generation equals a one-shot fill per chunk, and spans chunk boundaries
    let shape = [3, sgwam::bundle::init::CHUNK / 2 + 5];
    let mut got = vec![];
    generate_tensor("wam", "x.weight", &shape, DType::F32, 9, 3, |b| {
        got.extend_from_slice(b);
        Ok(())
    })
    .unwrap();
    assert_eq!(got.len(), numel(&shape) * 4);
    let mut first = vec![0f32; sgwam::bundle::init::CHUNK];
    fill(Init::FanIn, &shape, chunk_seed(9, "wam", "x.weight", 0), &mut first);
    let bytes: Vec<u8> = first.iter().flat_map(|v| v.to_le_bytes()).collect();
    assert_eq!(&got[..bytes.len()], &bytes[..]);
}

#[test]
fn init_rules_give_plausible_values() {
    let draw = |name: &str, shape: &[usize]| -> Vec<f32> {
        let mut v = vec![0f32; numel(shape)];
        fill(rule_for(name, shape).init, shape, 123, &mut v);
        v
    };
    let stats = |v: &[f32]| {
        let m = v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
        (m, (v.iter().map(|&x| (x as f64 - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt())
    };
    let a = draw("model.language_model.layers.0.linear_attn.A_log", &[4096]);
    assert!(a.iter().all(|x| x.exp() >= 0.999 && x.exp() <= 16.01), "A = exp(A_log) in [1, 16]");
    let dt = draw("model.language_model.layers.0.linear_attn.dt_bias", &[4096]);
    assert!(dt.iter().all(|&x| {
        let sp = (1.0 + (x as f64).exp()).ln();
        (0.99e-3..=0.1001).contains(&sp)
    }));
    let (m, _) = stats(&draw("model.language_model.layers.3.input_layernorm.weight", &[4096]));
    assert!(m.abs() < 0.01, "(1 + w) norms are centred at 0, mean {m}");
    let (m, _) = stats(&draw("model.language_model.layers.0.linear_attn.norm.weight", &[4096]));
    assert!((m - 1.0).abs() < 0.01, "plain-w norms are centred at 1, mean {m}");
    let (m, _) = stats(&draw("transformer_blocks.0.attn1.norm_q.weight", &[4096]));
    assert!((m - 1.0).abs() < 0.01, "LTX qk norms ~ 1, mean {m}");
    let (m, sd) = stats(&draw("transformer_blocks.0.ff.net.2.weight", &[64, 1024]));
    assert!(m.abs() < 0.002 && (sd - 1.0 / 32.0).abs() < 0.001, "fan-in std 1/sqrt(1024): mean {m}, std {sd}");
    let (_, sd) = stats(&draw("encoder.down_blocks.0.resnets.0.conv1.conv.weight", &[16, 16, 3, 3, 3]));
    assert!((sd - 1.0 / (16.0f64 * 27.0).sqrt()).abs() < 0.01, "conv fan-in counts kernel taps: {sd}");
    let (_, sd) = stats(&draw("model.language_model.embed_tokens.weight", &[256, 64]));
    assert!((sd - 1.0).abs() < 0.02, "embeddings std 1: {sd}");
    let (_, sd) = stats(&draw("proj_in.bias", &[4096]));
    assert!(sd < 0.03, "biases small: {sd}");
    assert!(draw("latents_std", &[128]).iter().all(|&x| (0.5..=1.5).contains(&x)));
    assert_eq!(draw("decoder.timestep_scale_multiplier", &[]), vec![1000.0]);
    let g = draw("sgwam.fusion.gate", &[1])[0];
    assert!((-1.5..=1.5).contains(&g));
    assert_eq!(storage_dtype("m.linear_attn.A_log", &[4], DType::BF16), DType::F32);
    assert_eq!(storage_dtype("proj_in.weight", &[4, 4], DType::BF16), DType::BF16);
    // every rule is reachable: a name spelled from its pattern, at its lowest rank, selects it
    for r in RULES {
        let probe = r.pattern.replace('*', "x");
        assert!(std::ptr::eq(rule_for(&probe, &vec![2; r.ranks.0]), r), "rule {} {:?} is shadowed", r.pattern, r.ranks);
    }
    assert!(glob("a*c", "abc") && glob("a*c", "ac") && glob("*x*", "axb") && !glob("a*c", "ab") && !glob("a*b*c", "acb"));
}

#[test]
fn multi_shard_bundles_load() {
    let s = Scratch::new("shards");
    let specs = param_specs("tiny").unwrap();
    let m = write_random_bundle(s.path(), &specs, &InitOptions { shard_bytes: 100_000, ..opts_quiet(1) }).unwrap();
    let n_files = m.components["wam"].weights.len();
    assert!(n_files > 3, "wam split into {n_files} shards");
    assert!(m.components["wam"].weights[0].ends_with(&format!("model-00001-of-{n_files:05}.safetensors")));
    for f in &m.components["wam"].weights {
        let h = read_header(&s.path().join(f)).unwrap();
        let data: usize = h.entries.iter().map(|e| e.end - e.begin).sum();
        assert!(data <= 100_000 || h.entries.len() == 1, "{f}: {data} bytes");
        for e in &h.entries {
            assert_eq!(e.begin % e.dtype().unwrap().size(), 0, "{f}: {} misaligned", e.name);
        }
    }
    let expect = |c: Component, cfg: &serde_json::Value| component_params(c, cfg);
    Bundle::load(s.path(), &LoadOptions { check_finite: true, expected: Some(&expect), ..LoadOptions::default() }).unwrap();
}

// ---- malformed bundles --------------------------------------------------------------

fn manifest_json(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("sgwam.json")).unwrap()).unwrap()
}

fn put_manifest(dir: &Path, v: &serde_json::Value) {
    std::fs::write(dir.join("sgwam.json"), serde_json::to_string_pretty(v).unwrap()).unwrap();
}

/// Writes a fake bundle, applies `mutate`, loads it and returns the error text (the load must fail).
fn broken(tag: &str, mutate: impl FnOnce(&Path)) -> String {
    let s = Scratch::new(&format!("bad_{tag}"));
    write_random_bundle(s.path(), &fake_specs(), &opts_quiet(5)).unwrap();
    load_fake(s.path()).unwrap_or_else(|e| panic!("{tag}: the unmodified fake bundle must load: {e}"));
    mutate(s.path());
    match load_fake(s.path()) {
        Ok(_) => panic!("{tag}: a malformed bundle loaded"),
        Err(e) => e.to_string(),
    }
}

fn edit(dir: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let mut v = manifest_json(dir);
    f(&mut v);
    put_manifest(dir, &v);
}

/// Overwrites the first element of tensor `name` in `file` with `bits`.
fn poke(dir: &Path, file: &str, name: &str, index: usize, bits: &[u8]) {
    let p = dir.join(file);
    let h = read_header(&p).unwrap();
    let e = h.entries.iter().find(|e| e.name == name).unwrap();
    let mut b = std::fs::read(&p).unwrap();
    let at = h.data_start + e.begin + index * bits.len();
    b[at..at + bits.len()].copy_from_slice(bits);
    std::fs::write(&p, b).unwrap();
}

fn rewrite_safetensors(path: &Path, edit: impl FnOnce(&mut Vec<(TensorMeta, Vec<u8>)>)) {
    let mut st = WeightStore::new();
    st.load_safetensors(path).unwrap();
    let mut ts: Vec<(TensorMeta, Vec<u8>)> =
        st.iter().map(|(n, w)| (TensorMeta::new(n.clone(), w.dtype, &w.shape), w.bytes().unwrap().to_vec())).collect();
    drop(st);
    edit(&mut ts);
    let mut w = SafetensorsWriter::create(path, ts.iter().map(|(m, _)| m.clone()).collect(), &BTreeMap::new()).unwrap();
    let order = w.order().to_vec();
    for m in order {
        let b = &ts.iter().find(|(t, _)| t.name == m.name).unwrap().1;
        w.write_tensor(&m.name, b).unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn malformed_bundles_give_clear_errors() {
    let has = |e: &str, parts: &[&str]| {
        for p in parts {
            assert!(e.contains(p), "error should mention {p:?}:\n{e}");
        }
    };
    // not a bundle
    let s = Scratch::new("empty");
    has(&load_fake(s.path()).unwrap_err().to_string(), &["no sgwam.json"]);
    has(&load_fake(&s.path().join("nope")).unwrap_err().to_string(), &["does not exist"]);
    // manifest syntax and fields
    has(&broken("json", |d| std::fs::write(d.join("sgwam.json"), "{ not json").unwrap()), &["sgwam.json", "invalid JSON"]);
    has(&broken("unknown_field", |d| edit(d, |v| v["normalisation"] = serde_json::json!({}))), &["unknown field", "normalisation"]);
    has(&broken("version", |d| edit(d, |v| v["format_version"] = 99.into())), &["format_version 99", "newer"]);
    has(
        &broken("no_component", |d| edit(d, |v| drop(v["components"].as_object_mut().unwrap().remove("vae")))),
        &["components.vae is missing"],
    );
    has(
        &broken("extra_component", |d| edit(d, |v| v["components"]["lidar"] = v["components"]["vae"].clone())),
        &["unknown component", "lidar"],
    );
    // files
    has(
        &broken("missing_file", |d| std::fs::remove_file(d.join("vae/model.safetensors")).unwrap()),
        &["vae", "weight file vae/model.safetensors is missing"],
    );
    has(
        &broken("traversal", |d| edit(d, |v| v["components"]["vae"]["weights"] = serde_json::json!(["../x.safetensors"]))),
        &["relative path"],
    );
    has(
        &broken("truncated", |d| {
            let p = d.join("wam/model.safetensors");
            let b = std::fs::read(&p).unwrap();
            std::fs::write(&p, &b[..b.len() - 10]).unwrap();
        }),
        &["wam/model.safetensors", "truncated"],
    );
    has(
        &broken("garbage", |d| std::fs::write(d.join("text_encoder/model.safetensors"), b"0123").unwrap()),
        &["text_encoder", "not a safetensors file"],
    );
    has(
        &broken("dup_across_shards", |d| {
            std::fs::copy(d.join("wam/model.safetensors"), d.join("wam/copy.safetensors")).unwrap();
            edit(d, |v| v["components"]["wam"]["weights"].as_array_mut().unwrap().push("wam/copy.safetensors".into()));
        }),
        &["duplicate tensor", "proj_in.weight", "wam/copy.safetensors"],
    );
    // tensors vs the expected list
    has(
        &broken("missing_tensor", |d| {
            rewrite_safetensors(&d.join("wam/model.safetensors"), |ts| ts.retain(|(m, _)| m.name != "proj_in.bias"))
        }),
        &["wam: missing tensor proj_in.bias", "[64]"],
    );
    has(
        &broken("extra_tensor", |d| {
            rewrite_safetensors(&d.join("vae/model.safetensors"), |ts| {
                ts.push((TensorMeta::new("decoder.stray", DType::F32, &[2]), vec![0; 8]))
            })
        }),
        &["vae: unexpected tensor", "decoder.stray", "model.safetensors"],
    );
    has(
        &broken("shape", |d| {
            rewrite_safetensors(&d.join("wam/model.safetensors"), |ts| {
                let t = ts.iter_mut().find(|(m, _)| m.name == "proj_in.weight").unwrap();
                t.0.shape = vec![16, 64];
            })
        }),
        &["wam: tensor proj_in.weight", "shape [16, 64], expected [64, 16]"],
    );
    has(
        &broken("i32", |d| {
            rewrite_safetensors(&d.join("wam/model.safetensors"), |ts| {
                let t = ts.iter_mut().find(|(m, _)| m.name == "proj_in.bias").unwrap();
                t.0.dtype = DType::I32;
                t.1 = vec![0; 64 * 4];
            })
        }),
        &["proj_in.bias", "i32"],
    );
    has(
        &broken("f64", |d| {
            // a dtype the engine does not load at all: write the header by hand
            let p = d.join("text_encoder/model.safetensors");
            let hdr = br#"{"shared.weight":{"dtype":"F64","shape":[1],"data_offsets":[0,8]}}"#;
            let mut b = (hdr.len() as u64).to_le_bytes().to_vec();
            b.extend_from_slice(hdr);
            b.extend_from_slice(&[0; 8]);
            std::fs::write(p, b).unwrap();
        }),
        &["text_encoder", "shared.weight", "F64"],
    );
    // NaN / Inf, named by tensor and index
    has(
        &broken("nan_bf16", |d| {
            poke(d, "planner/model.safetensors", "model.language_model.embed_tokens.weight", 70, &0x7FC0u16.to_le_bytes())
        }),
        &["planner", "model.language_model.embed_tokens.weight", "NaN", "flat index 70"],
    );
    has(
        &broken("inf_f32", |d| {
            poke(d, "planner/model.safetensors", "model.language_model.layers.0.linear_attn.A_log", 2, &f32::INFINITY.to_le_bytes())
        }),
        &["linear_attn.A_log", "Inf", "flat index 2"],
    );
    // statistics
    has(
        &broken("stats_len", |d| edit(d, |v| v["normalization"]["action"]["std"] = serde_json::json!(vec![1.0; 6]))),
        &["normalization.action.std", "6 values", "dimension is 7"],
    );
    has(
        &broken("stats_order", |d| {
            edit(d, |v| v["normalization"]["action"] = serde_json::json!({"mode": "quantile", "q01": vec![1.0; 7], "q99": vec![0.0; 7]}))
        }),
        &["normalization.action", "q99[0]", "below q01[0]"],
    );
    has(
        &broken("stats_zero_std", |d| edit(d, |v| v["normalization"]["state"]["std"][3] = 0.0.into())),
        &["normalization.state", "std[3] = 0", "eps"],
    );
    has(&broken("stats_nan", |d| edit(d, |v| v["normalization"]["state"]["mean"][1] = serde_json::json!(null))), &["sgwam.json"]);
    has(
        &broken("stats_mode", |d| {
            edit(d, |v| v["normalization"]["state"] = serde_json::json!({"mode": "quantile", "mean": vec![0.0; 8], "std": vec![1.0; 8]}))
        }),
        &["normalization.state.q01 is missing"],
    );
    // tokenizers, preprocessor
    has(
        &broken("tok_missing", |d| std::fs::remove_file(d.join("planner/tokenizer.json")).unwrap()),
        &["planner", "tokenizer file planner/tokenizer.json is missing"],
    );
    has(&broken("tok_bad", |d| std::fs::write(d.join("text_encoder/tokenizer.json"), "{").unwrap()), &["text_encoder", "not valid JSON"]);
    has(
        &broken("tok_field", |d| edit(d, |v| drop(v["components"]["planner"].as_object_mut().unwrap().remove("tokenizer")))),
        &["components.planner.tokenizer is missing"],
    );
    has(
        &broken("preproc", |d| edit(d, |v| drop(v["components"]["planner"]["preprocessor"].as_object_mut().unwrap().remove("image_mean")))),
        &["preprocessor.image_mean is missing"],
    );
    // sampler, cameras, dims, cross-component widths
    has(
        &broken("mode", |d| edit(d, |v| v["components"]["wam"]["config"]["sampler"]["mode"] = "slow".into())),
        &["sampler.mode", "\"slow\""],
    );
    has(&broken("steps", |d| edit(d, |v| v["components"]["wam"]["config"]["sampler"]["num_steps"] = 0.into())), &["sampler.num_steps"]);
    has(&broken("sampler_key", |d| edit(d, |v| v["components"]["wam"]["config"]["sampler"]["stepz"] = 3.into())), &["sampler.stepz"]);
    has(&broken("no_cameras", |d| edit(d, |v| v["cameras"] = serde_json::json!([]))), &["cameras lists no camera"]);
    has(&broken("dup_cameras", |d| edit(d, |v| v["cameras"] = serde_json::json!(["a", "a"]))), &["camera \"a\" is listed twice"]);
    has(
        &broken("no_dim", |d| {
            edit(d, |v| drop(v["components"]["wam"]["config"]["action_expert"].as_object_mut().unwrap().remove("action_dim")))
        }),
        &["action_expert.action_dim is missing"],
    );
    has(
        &broken("cross", |d| edit(d, |v| v["components"]["vae"]["config"]["latent_channels"] = 32.into())),
        &["vae.config.latent_channels = 32", "transformer.in_channels = 16"],
    );
    has(
        &broken("scheduler", |d| edit(d, |v| v["components"]["wam"]["scheduler"]["use_karras_sigmas"] = true.into())),
        &["use_karras_sigmas"],
    );
    // several problems: all reported at once
    let e = broken("many", |d| {
        std::fs::remove_file(d.join("vae/model.safetensors")).unwrap();
        edit(d, |v| {
            v["cameras"] = serde_json::json!([]);
            v["normalization"]["action"]["mean"] = serde_json::json!(vec![0.0; 3]);
        });
    });
    has(&e, &["3 problems", "vae/model.safetensors is missing", "cameras", "normalization.action.mean"]);
}

/// `vae_frame`: written by init, absent in older manifests (the default then), every bad value
/// an error naming the field.
#[test]
fn vae_frame_setting_loads_defaults_and_names_bad_fields() {
    use sgwam::bundle::{ResizeMode, VaeFrame};
    use sgwam::pil_resize::Filter;
    let s = Scratch::new("vae_frame");
    write_random_bundle(s.path(), &fake_specs(), &opts_quiet(6)).unwrap();
    let written = manifest_json(s.path());
    assert_eq!(written["vae_frame"], serde_json::json!({"height": 256, "width": 256, "resample": "lanczos", "resize_mode": "default"}));
    assert_eq!(load_fake(s.path()).unwrap().vae_frame, VaeFrame::default());
    // a manifest from before the field: the default
    edit(s.path(), |v| {
        v.as_object_mut().unwrap().remove("vae_frame");
    });
    assert_eq!(load_fake(s.path()).unwrap().vae_frame, VaeFrame::default());
    // only the sides: the filter and mode default
    edit(s.path(), |v| v["vae_frame"] = serde_json::json!({"height": 480, "width": 640}));
    let f = load_fake(s.path()).unwrap().vae_frame;
    assert_eq!((f.height, f.width, f.resample, f.resize_mode), (480, 640, Filter::Lanczos, ResizeMode::Default));
    edit(s.path(), |v| v["vae_frame"] = serde_json::json!({"height": 224, "width": 320, "resample": "bicubic", "resize_mode": "crop"}));
    let f = load_fake(s.path()).unwrap().vae_frame;
    assert_eq!((f.resample, f.resize_mode), (Filter::Bicubic, ResizeMode::Crop));
    let has = |e: &str, parts: &[&str]| {
        for p in parts {
            assert!(e.contains(p), "error should mention {p:?}:\n{e}");
        }
    };
    let bad = |tag: &str, frame: serde_json::Value| broken(tag, |d| edit(d, |v| v["vae_frame"] = frame));
    has(&bad("vf_side", serde_json::json!({"height": 250, "width": 256})), &["vae_frame.height = 250", "multiple of 32", "224 or 256"]);
    has(&bad("vf_zero", serde_json::json!({"height": 256, "width": 0})), &["vae_frame.width = 0"]);
    has(
        &bad("vf_huge", serde_json::json!({"height": 1u64 << 40, "width": 256})),
        &["vae_frame.height = 1099511627776", "sane maximum 4096"],
    );
    has(
        &bad("vf_filter", serde_json::json!({"height": 256, "width": 256, "resample": "nearest"})),
        &["vae_frame.resample \"nearest\"", "lanczos"],
    );
    has(&bad("vf_mode", serde_json::json!({"height": 256, "width": 256, "resize_mode": "pad"})), &["sgwam.json", "pad", "crop"]);
    has(&bad("vf_neg", serde_json::json!({"height": -32, "width": 256})), &["sgwam.json", "-32"]);
    has(&bad("vf_missing", serde_json::json!({"height": 256})), &["sgwam.json", "width"]);
    has(&bad("vf_typo", serde_json::json!({"height": 256, "width": 256, "resampel": "lanczos"})), &["sgwam.json", "resampel"]);
}

#[test]
fn validate_after_open() {
    let s = Scratch::new("validate");
    write_random_bundle(s.path(), &fake_specs(), &opts_quiet(2)).unwrap();
    let b = Bundle::open(s.path()).unwrap();
    let mut exp: sgwam::bundle::Expected = Component::ALL.into_iter().map(|c| (c, fake_params(c))).collect();
    b.validate(&exp).unwrap();
    exp.get_mut(&Component::Wam).unwrap().push(("proj_out.weight".into(), vec![16, 64]));
    let e = b.validate(&exp).unwrap_err().to_string();
    assert!(e.contains("wam: missing tensor proj_out.weight"), "{e}");
    // the streaming NaN scan reports every bad tensor with a count
    poke(s.path(), "wam/model.safetensors", "proj_in.bias", 1, &half::bf16::NEG_INFINITY.to_bits().to_le_bytes());
    poke(s.path(), "wam/model.safetensors", "proj_in.bias", 5, &half::bf16::NAN.to_bits().to_le_bytes());
    let bad = scan_file_finite(&s.path().join("wam/model.safetensors"), |_| {}).unwrap();
    assert_eq!(bad.len(), 1);
    assert_eq!((bad[0].name.as_str(), bad[0].first, bad[0].count, bad[0].first_is_nan), ("proj_in.bias", 1, 2, false));
}

// ---- normalization --------------------------------------------------------------------

#[test]
fn normalization_formulas() {
    let q = NormStats::quantile(vec![-2.0, 0.0], vec![4.0, 1.0]);
    // a = (x + 1)/2 · (q99 − q01) + q01
    assert_eq!(q.unnormalize(&[-1.0, -1.0, 1.0, 1.0, 0.0, 0.5]).unwrap(), vec![-2.0, 0.0, 4.0, 1.0, 1.0, 0.75]);
    let x = [0.3f32, -0.7, 0.9, 0.1];
    let back = q.normalize(&q.unnormalize(&x).unwrap()).unwrap();
    assert!(x.iter().zip(&back).all(|(a, b)| (a - b).abs() < 1e-6), "{back:?}");
    let ms = NormStats::mean_std(vec![1.0, -1.0, 0.0], vec![2.0, 0.5, 1.0]);
    // a = x · std + mean
    assert_eq!(ms.unnormalize(&[1.0, 2.0, 3.0]).unwrap(), vec![3.0, 0.0, 3.0]);
    assert_eq!(ms.normalize(&[3.0, 0.0, 3.0]).unwrap(), vec![1.0, 2.0, 3.0]);
    let eps = NormStats { eps: 1e-6, ..NormStats::mean_std(vec![0.0], vec![0.0]) };
    assert_eq!(eps.normalize(&[1e-6]).unwrap(), vec![1.0]);
    assert!(matches!(ms.unnormalize(&[1.0, 2.0]), Err(Error::Shape(_))));
    assert!(NormStats::mean_std(vec![0.0], vec![0.0]).normalize(&[1.0]).is_err());
    assert!(NormStats { q01: None, ..q.clone() }.unnormalize(&[0.0]).is_err());
    let n = Normalization { action: q.clone(), state: ms.clone() };
    assert!(n.problems(2, 3).is_empty());
    let p = n.problems(3, 3);
    assert!(p.len() == 2 && p[0].contains("q01 has 2 values"), "{p:?}");
    // serde spelling
    let j = serde_json::to_value(&n).unwrap();
    assert_eq!(j["action"]["mode"], "quantile");
    assert_eq!(j["state"]["mode"], "mean_std");
    assert!(j["state"].get("q01").is_none());
    // openpi norm_stats.json
    let openpi = serde_json::json!({"norm_stats": {
        "actions": {"mean": [0.0, 1.0], "std": [1.0, 2.0], "q01": [-1.0, -2.0], "q99": [1.0, 2.0]},
        "state": {"mean": [0.5], "std": [0.1], "q01": [0.0], "q99": [1.0]}}});
    let o = Normalization::from_openpi(&openpi, NormMode::Quantile, "norm_stats.json").unwrap();
    assert_eq!(o.action.mode, NormMode::Quantile);
    assert!(o.action.mean.is_none() && o.action.eps == 1e-6);
    assert_eq!(o.action.q99, Some(vec![1.0, 2.0]));
    let o = Normalization::from_openpi(&openpi, NormMode::MeanStd, "norm_stats.json").unwrap();
    assert_eq!(o.state.mean, Some(vec![0.5]));
    assert!(Normalization::from_openpi(&serde_json::json!({"norm_stats": {}}), NormMode::MeanStd, "x.json")
        .unwrap_err()
        .to_string()
        .contains("actions"));
}

// ---- writer -----------------------------------------------------------------------------

#[test]
fn streaming_writer_roundtrip() {
    let s = Scratch::new("writer");
    let p = s.path().join("t.safetensors");
    let metas = vec![
        TensorMeta::new("b16", DType::BF16, &[3, 5]),
        TensorMeta::new("f32", DType::F32, &[7]),
        TensorMeta::new("empty", DType::F32, &[0, 4]),
        TensorMeta::new("h16", DType::F16, &[1]),
        TensorMeta::new("scalar", DType::F32, &[]),
    ];
    let mut meta = BTreeMap::new();
    meta.insert("k".to_string(), "v".to_string());
    let mut w = SafetensorsWriter::create(&p, metas.clone(), &meta).unwrap();
    let order: Vec<String> = w.order().iter().map(|m| m.name.clone()).collect();
    assert_eq!(order, ["empty", "f32", "scalar", "b16", "h16"], "widest dtype first, then by name");
    // write everything in odd-sized chunks that span tensors
    let total: usize = metas.iter().map(|m| m.nbytes()).sum();
    let data: Vec<u8> = (0..total).map(|i| (i * 7 % 251) as u8).collect();
    for c in data.chunks(3) {
        w.write(c).unwrap();
    }
    assert!(w.write(&[0]).is_err(), "more bytes than declared is an error");
    w.finish().unwrap();
    let bytes = std::fs::read(&p).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("the safetensors crate reads what we write");
    assert_eq!(st.len(), 5);
    let mut off = 0;
    for name in &order {
        let t = st.tensor(name).unwrap();
        assert_eq!(t.data(), &data[off..off + t.data().len()], "{name}");
        off += t.data().len();
    }
    let h = read_header(&p).unwrap();
    assert_eq!(h.metadata.get("k").map(String::as_str), Some("v"));
    assert_eq!(h.data_start % 8, 0);
    // too little data, wrong order, duplicates
    let mut w = SafetensorsWriter::create(&p, metas.clone(), &BTreeMap::new()).unwrap();
    w.write(&[1, 2, 3]).unwrap();
    assert!(w.finish().unwrap_err().to_string().contains("only 3 of"));
    let mut w = SafetensorsWriter::create(&p, metas.clone(), &BTreeMap::new()).unwrap();
    assert!(w.write_tensor("b16", &[0; 30]).unwrap_err().to_string().contains("expected tensor f32"));
    let dup = vec![TensorMeta::new("a", DType::F32, &[1]), TensorMeta::new("a", DType::F32, &[1])];
    assert!(SafetensorsWriter::create(&p, dup, &BTreeMap::new()).is_err());
    // shard planning
    let ts: Vec<TensorMeta> = (0..10).map(|i| TensorMeta::new(format!("t{i}"), DType::F32, &[100])).collect();
    let shards = plan_shards(ts, 1000);
    assert_eq!(shards.iter().map(|s| s.len()).collect::<Vec<_>>(), vec![2; 5]);
    let big = plan_shards(vec![TensorMeta::new("huge", DType::F32, &[1000]), TensorMeta::new("x", DType::F32, &[1])], 100);
    assert_eq!(big.len(), 2);
}

// ---- tokenizers of init bundles ------------------------------------------------------------

#[test]
fn init_tokenizers_work() {
    for preset in ["tiny", "sgwam-2b"] {
        let specs = param_specs(preset).unwrap();
        let planner = specs.iter().find(|s| s.component == Component::Planner).unwrap();
        let tok = tokenizers::Tokenizer::from_bytes(serde_json::to_vec(planner.tokenizer.as_ref().unwrap()).unwrap()).unwrap();
        let cfg = &planner.config;
        let enc = tok.encode("<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|>pick up the cube<|im_end|>", false).unwrap();
        let ids = enc.get_ids();
        let im_start = tok.token_to_id("<|im_start|>").unwrap();
        assert_eq!(ids[0], im_start, "{preset}");
        assert_eq!(im_start, if preset == "tiny" { 257 } else { 248045 });
        assert!(ids.contains(&(cfg["image_token_id"].as_u64().unwrap() as u32)), "{preset}: {ids:?}");
        assert!(ids.contains(&(cfg["vision_start_token_id"].as_u64().unwrap() as u32)));
        assert!(ids.contains(&(cfg["vision_end_token_id"].as_u64().unwrap() as u32)));
        assert_eq!(*ids.last().unwrap(), cfg["text_config"]["eos_token_id"].as_u64().unwrap() as u32);
        let vocab = cfg["text_config"]["vocab_size"].as_u64().unwrap() as u32;
        assert!(ids.iter().all(|&i| i < vocab), "{preset}: ids below vocab_size");
        assert_eq!(tok.decode(&ids[1..5], false).unwrap(), "user");
        let t5 = specs.iter().find(|s| s.component == Component::TextEncoder).unwrap();
        let tok = tokenizers::Tokenizer::from_bytes(serde_json::to_vec(t5.tokenizer.as_ref().unwrap()).unwrap()).unwrap();
        let enc = tok.encode("Pick up the red block", true).unwrap();
        assert_eq!(*enc.get_ids().last().unwrap(), 1, "T5: </s> appended");
        assert!(enc.get_ids()[..enc.get_ids().len() - 1].iter().all(|&i| (3..259).contains(&i)));
    }
}

// ---- npy ------------------------------------------------------------------------------------

#[test]
fn npy_matches_numpy() {
    use sgwam::npy;
    // bytes numpy 2.x writes for np.save(np.arange(6, dtype=np.float32).reshape(2, 3))
    let b = npy::encode_f32(&[2, 3], &[0.0, 1.0, 2.0, 3.0, 4.0, 5.0]).unwrap();
    let head = b"\x93NUMPY\x01\x00v\x00{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }";
    assert_eq!(&b[..head.len()], head);
    assert_eq!(b.len(), 128 + 24);
    assert_eq!(b[127], b'\n');
    assert!(b[head.len()..127].iter().all(|&c| c == b' '));
    assert_eq!(&b[128..132], &0f32.to_le_bytes());
    for (shape, lit, total) in [(vec![], "()", 132), (vec![0], "(0,)", 128), (vec![4], "(4,)", 144)] {
        let n = numel(&shape);
        let b = npy::encode_f32(&shape, &vec![1.5; n]).unwrap();
        assert_eq!(b.len(), total, "{lit}");
        assert!(String::from_utf8_lossy(&b[10..128]).contains(&format!("'shape': {lit}, }}")));
    }
    // roundtrip through a file, and the errors
    let s = Scratch::new("npy");
    let p = s.path().join("a.npy");
    let data: Vec<f32> = (0..36 * 7).map(|i| i as f32 * 0.25 - 3.0).collect();
    npy::write_f32(&p, &[36, 7], &data).unwrap();
    let r = npy::read(&p).unwrap();
    assert_eq!((r.shape.as_slice(), r.descr.as_str()), (&[36usize, 7][..], "<f4"));
    assert_eq!(r.data, data);
    npy::write_i32(&p, &[3], &[1, -2, 3]).unwrap();
    assert_eq!(npy::read(&p).unwrap().data, vec![1.0, -2.0, 3.0]);
    assert!(matches!(npy::encode_f32(&[2, 2], &[1.0; 3]), Err(Error::Shape(_))));
    assert!(npy::decode(b"NOTNUMPY").is_err());
    let mut t = npy::encode_f32(&[4], &[1.0; 4]).unwrap();
    t.truncate(t.len() - 1);
    assert!(npy::decode(&t).unwrap_err().to_string().contains("needs 16 data bytes"));
    let mut f = npy::encode_f32(&[1], &[1.0]).unwrap();
    let at = f.windows(5).position(|w| w == b"False").unwrap();
    f[at..at + 5].copy_from_slice(b"True ");
    assert!(npy::decode(&f).unwrap_err().to_string().contains("Fortran"));
    let e = npy::write_f32(Path::new("/nonexistent_dir/x.npy"), &[1], &[0.0]).unwrap_err();
    assert!(e.to_string().contains("/nonexistent_dir/x.npy"), "{e}");
}
