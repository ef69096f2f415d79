//! End to end against PyTorch: one control step (planner → fusion → world-action model →
//! sampler) of the random-init tiny bundle, compared with `kernels_tests/golden/e2e/tiny`, which
//! `weights_tool/python/gen_e2e_golden.py` made by running the same bundle in transformers /
//! diffusers / sgwam_ref (docs/golden/e2e.md). The bundle is re-created here with
//! `write_random_bundle` and its weight files are checked against the golden's CRC-32s first, so a
//! drift of the Rust init is reported as such, not as a model mismatch.
//!
//! Tolerances (max-norm relative error): cpu 1e-4, wgpu 1e-3 for every stage.

use std::path::{Path, PathBuf};

use serde_json::Value;
use sgwam::backend::cpu::CpuBackend;
use sgwam::backend::Backend;
use sgwam::bundle::Component;
use sgwam::golden::Golden;
use sgwam::model::config::parse;
use sgwam::model::ltx_vae::{LtxVae, LtxVaeConfig};
use sgwam::model::t5::{T5Config, T5Tokenizer};
use sgwam::policy::text_encoder::TextEncoder;
use sgwam::policy::{InferOptions, Observation, Policy};
use sgwam::rgb_image::RgbImage;
use sgwam::tensor::{compare, Tensor};

const GOLDEN: &str = "kernels_tests/golden/e2e/tiny";

/// CRC-32 (IEEE, as zlib.crc32).
pub(crate) fn crc32(bytes: &[u8]) -> u32 {
    let mut table = [0u32; 256];
    for (i, t) in table.iter_mut().enumerate() {
        let mut c = i as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
        }
        *t = c;
    }
    let mut c = !0u32;
    for &b in bytes {
        c = table[((c ^ b as u32) & 0xFF) as usize] ^ (c >> 8);
    }
    !c
}

struct Case {
    meta: Value,
    gold: Golden,
    dir: PathBuf,
}

impl Drop for Case {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Writes the golden's bundle (preset, seed) into a temp dir, checks its weight files against the
/// golden's checksums and writes the golden's normalization statistics into its manifest.
fn setup(tag: &str) -> Case {
    let root = Path::new(GOLDEN);
    let meta: Value = serde_json::from_str(&std::fs::read_to_string(root.join("golden.json")).unwrap()).unwrap();
    let gold = Golden::open(&root.join("golden.safetensors")).unwrap();
    let b = &meta["bundle"];
    let preset = b["preset"].as_str().unwrap().to_string();
    let seed = b["seed"].as_u64().unwrap();
    assert_eq!(b["dtype"], "bf16");
    let dir = std::env::temp_dir().join(format!("sgwam-test-e2e-{tag}-{}", std::process::id()));
    let specs = sgwam::policy::params::param_specs(&preset).unwrap();
    let cameras: Vec<String> = meta["cameras"].as_array().unwrap().iter().map(|c| c.as_str().unwrap().to_string()).collect();
    let opts = sgwam::bundle::init::InitOptions { preset: preset.clone(), force: true, seed, cameras, ..Default::default() };
    sgwam::bundle::init::write_random_bundle(&dir, &specs, &opts).unwrap();
    let case = Case { meta, gold, dir };
    for (rel, want) in case.meta["bundle"]["weights"].as_object().unwrap() {
        let bytes = std::fs::read(case.dir.join(rel)).unwrap();
        let (crc, len) = (crc32(&bytes), bytes.len() as u64);
        assert!(
            crc as u64 == want["crc32"].as_u64().unwrap() && len == want["bytes"].as_u64().unwrap(),
            "the Rust random init drifted: {rel} of `init --preset {preset} --seed {seed}` has crc32 {crc:#010x} ({len} bytes), \
             the golden was made from crc32 {:#010x} ({} bytes). If the init change is intended, regenerate the golden \
             (docs/golden/e2e.md)",
            want["crc32"].as_u64().unwrap(),
            want["bytes"]
        );
    }
    let mpath = case.dir.join("sgwam.json");
    let mut m: Value = serde_json::from_str(&std::fs::read_to_string(&mpath).unwrap()).unwrap();
    m["normalization"] = case.meta["normalization"].clone();
    // The golden's VAE frames are its 256×256 camera images, unresized (the tiny preset's own
    // vae_frame is smaller).
    let side = &case.meta["image_size"];
    m["vae_frame"] = serde_json::json!({"height": side[0], "width": side[1], "resample": "lanczos", "resize_mode": "default"});
    std::fs::write(&mpath, serde_json::to_string_pretty(&m).unwrap()).unwrap();
    case
}

fn observation(c: &Case) -> Observation {
    let images = c.meta["cameras"]
        .as_array()
        .unwrap()
        .iter()
        .enumerate()
        .map(|(v, cam)| {
            let (shape, px) = c.gold.ints(&format!("image.{v}")).unwrap();
            (cam.as_str().unwrap().to_string(), RgbImage::new(shape[0], shape[1], px.iter().map(|&x| x as u8).collect()).unwrap())
        })
        .collect();
    Observation {
        images,
        state: c.gold.f32("state").unwrap().f32().unwrap().to_vec(),
        instruction: c.meta["instruction"].as_str().unwrap().to_string(),
    }
}

fn check(stage: &str, be: &str, got: &[f32], want: &Tensor, tol: f64) -> f64 {
    let w = want.f32().unwrap();
    assert_eq!(got.len(), w.len(), "e2e {stage} on {be}: {} values, the golden has {} ({:?})", got.len(), w.len(), want.shape);
    let s = compare(got, w);
    eprintln!("e2e {stage:<28} {be:<6} max rel {:.3e} (nmse {:.1e})", s.max_rel, s.nmse);
    assert!(s.max_rel <= tol, "e2e stage {stage} on {be}: max rel {:.3e} > {tol:.0e} against PyTorch ({s:?})", s.max_rel);
    s.max_rel
}

/// The text encoder and VAE stages on their own (the policy does not expose them), built from the
/// bundle exactly as `Policy::load` / `infer` build them: when the actions disagree, these name the stage.
fn check_text_and_vae(c: &Case, p: &Policy, be: &dyn Backend, tag: &str, tol: f64) {
    let bundle = &p.bundle;
    let cfg: T5Config = parse(bundle.config(Component::TextEncoder), "t5").unwrap();
    let tok = T5Tokenizer::from_file(&bundle.tokenizer_path(Component::TextEncoder).unwrap(), &cfg).unwrap();
    let mut t5 = TextEncoder::from_parts(cfg, bundle.store(Component::TextEncoder).clone(), tok).unwrap();
    let (text, mask) = t5.encode(be, c.meta["instruction"].as_str().unwrap()).unwrap();
    assert_eq!(mask.f32().unwrap(), c.gold.f32("text_mask").unwrap().f32().unwrap(), "e2e text mask on {tag} differs from T5 tokenization");
    check("text (T5 states)", tag, text.f32().unwrap(), &c.gold.f32("text_states").unwrap(), tol);

    let vcfg: LtxVaeConfig = parse(bundle.config(Component::Vae), "vae").unwrap();
    let vae = LtxVae::from_store(vcfg, bundle.store(Component::Vae).clone()).unwrap();
    let obs = observation(c);
    let mut packed = vec![];
    for (_, im) in &obs.images {
        let (h, w) = (im.h, im.w);
        let mut frame = vec![0f32; 3 * h * w];
        for (i, px) in im.data.chunks_exact(3).enumerate() {
            for ch in 0..3 {
                frame[ch * h * w + i] = px[ch] as f32 / 127.5 - 1.0;
            }
        }
        let z = vae.normalize(&sgwam::policy::vae::encode(&vae, be, &Tensor::new(&[1, 3, 1, h, w], frame).unwrap()).unwrap()).unwrap();
        packed.extend_from_slice(sgwam::model::ltx::pack_latents(&z).unwrap().f32().unwrap());
    }
    check("vae (packed latents)", tag, &packed, &c.gold.f32("vae_latents").unwrap(), tol);
}

fn run(be: Box<dyn Backend>, tag: &str, tol: f64) {
    let c = setup(tag);
    let mut p = Policy::load(&c.dir, be).unwrap();
    let obs = observation(&c);
    let noise = c.gold.f32("noise").unwrap().f32().unwrap().to_vec();
    let steps = c.meta["num_steps"].as_u64().unwrap() as usize;
    assert_eq!(p.bundle.sampler.action_shift, c.meta["action_shift"].as_f64().unwrap());
    let scales: Vec<f32> = c.meta["guidance_scales"].as_array().unwrap().iter().map(|w| w.as_f64().unwrap() as f32).collect();
    assert!(scales.contains(&1.0) && scales.iter().any(|&w| w != 1.0), "the golden must cover CFG off and on");
    let want_z = c.gold.f32("Z").unwrap();
    let mut prev: Option<Vec<f32>> = None;
    for (i, &w) in scales.iter().enumerate() {
        let o =
            InferOptions { num_steps: Some(steps), guidance_scale: Some(w), noise: Some(noise.clone()), seed: None, ..Default::default() };
        let a = p.infer(&obs, &o).unwrap();
        assert_eq!(a.guidance.shape.last(), want_z.shape.last(), "e2e guidance tokens Z width");
        check(&format!("planner+heads (Z), w={w}"), tag, a.guidance.f32().unwrap(), &want_z, tol);
        check(&format!("actions (un-normalized), w={w}"), tag, &a.actions, &c.gold.f32(&format!("actions.{i}")).unwrap(), tol);
        if let Some(prev) = &prev {
            assert!(compare(&a.actions, prev).max_rel > 1e-3, "CFG scale {w} left the actions unchanged");
        }
        prev = Some(a.actions);
    }
    check_text_and_vae(&c, &p, p_backend(tag), tag, tol);
}

fn p_backend(tag: &str) -> &'static dyn Backend {
    if tag == "cpu" {
        &CpuBackend
    } else {
        crate::harness::gpu()
    }
}

#[test]
fn golden_e2e_tiny_cpu() {
    run(Box::new(CpuBackend), "cpu", 1e-4);
}

#[test]
fn golden_e2e_tiny_wgpu() {
    run(Box::new(crate::harness::gpu().clone()), "wgpu", 1e-3);
}

#[test]
fn golden_e2e_crc32_is_zlibs() {
    // zlib.crc32(b"123456789") = 0xCBF43926 (the CRC-32/IEEE check value).
    assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
    assert_ne!(crc32(b"123456788"), 0xCBF4_3926);
}
