//! End to end against PyTorch: one control step (planner → fusion → world-action model →
//! sampler) of the random-init tiny bundle, compared with `kernels_tests/golden/e2e/tiny`, which
//! `weights_tool/python/gen_e2e_golden.py` made by running the same bundle in transformers /
//! diffusers / sgwam_ref (docs/golden/e2e.md). The bundle is re-created here with
//! `write_random_bundle` and its weight files are checked against the golden's CRC-32s first, so a
//! drift of the Rust init is reported as such, not as a model mismatch.
//!
//! `joint` mode has its own golden, `kernels_tests/golden/e2e/tiny_joint` (`gen_e2e_golden.py
//! --mode joint`: sgwam_ref's `sample_joint`, after diffusers' `LTXImageToVideoPipeline`, and the
//! diffusers VAE decode of the final latents): the actions, the denoised video latents and the
//! decoded video are compared, with the golden's action and video noise injected.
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
use sgwam::sampler::{Mode, SamplerLoop};
use sgwam::tensor::{compare, Tensor};

const GOLDEN: &str = "kernels_tests/golden/e2e/tiny";
const GOLDEN_JOINT: &str = "kernels_tests/golden/e2e/tiny_joint";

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
/// golden's checksums and writes the golden's normalization statistics (and its
/// `manifest_overrides`, dotted paths into `sgwam.json`) into its manifest.
fn setup(golden: &str, tag: &str) -> Case {
    let root = Path::new(golden);
    let meta: Value = serde_json::from_str(&std::fs::read_to_string(root.join("golden.json")).unwrap()).unwrap();
    let gold = Golden::open(&root.join("golden.safetensors")).unwrap();
    let b = &meta["bundle"];
    let preset = b["preset"].as_str().unwrap().to_string();
    let seed = b["seed"].as_u64().unwrap();
    assert_eq!(b["dtype"], "bf16");
    let name = root.file_name().unwrap().to_str().unwrap();
    let dir = std::env::temp_dir().join(format!("sgwam-test-e2e-{name}-{tag}-{}", std::process::id()));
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
    if let Some(o) = case.meta.get("manifest_overrides").and_then(|o| o.as_object()) {
        for (path, value) in o {
            let mut node = &mut m;
            for key in path.split('.') {
                node = node.get_mut(key).unwrap_or_else(|| panic!("manifest override {path}: no key {key} in the bundle's sgwam.json"));
            }
            *node = value.clone();
        }
    }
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
    if let Some(i) = got.iter().position(|x| !x.is_finite()) {
        panic!("e2e stage {stage} on {be}: non-finite value {} at index {i}", got[i]);
    }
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
    let c = setup(GOLDEN, tag);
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

/// The whole policy on the GPU tiling, whatever the adapter picks: the norms, modulates, GLU
/// pairs, the action stream's concat and each denoising step's Euler step run inside linears
/// there (`prologue.rs`, `glu_pair.rs`, `epilogue.rs`).
#[test]
fn golden_e2e_tiny_wgpu_gpu_tiling() {
    run(Box::new(crate::harness::gpu_tiling()), "wgpu gpu tiling", 1e-3);
}

/// The golden's video noise `[V, C, F', H', W']` (as diffusers' `prepare_latents` draws it; frame
/// 0 is masked out there) → the future tokens the policy takes, `[V, N_future, C]` packed.
fn future_noise(c: &Case) -> Vec<f32> {
    let n = c.gold.f32("video_noise").unwrap();
    let [v, ch, f, h, w] = n.shape[..] else { panic!("video_noise {:?} is not [V, C, F, H, W]", n.shape) };
    let per = ch * f * h * w;
    let mut out = vec![];
    for vi in 0..v {
        let z = Tensor::new(&[1, ch, f, h, w], n.f32().unwrap()[vi * per..(vi + 1) * per].to_vec()).unwrap();
        out.extend_from_slice(&sgwam::model::ltx::pack_latents(&z).unwrap().f32().unwrap()[h * w * ch..]);
    }
    out
}

/// `joint` mode against `tiny_joint`: Z, the un-normalized actions, the denoised video latents
/// and (where the golden has them) the decoded video, at every scale of the golden; `sampler_loop`
/// picks the host loop (sampler.rs) or the device loop (model::wam::denoise).
fn run_joint(be: Box<dyn Backend>, tag: &str, sampler_loop: SamplerLoop, tol: f64) {
    let c = setup(GOLDEN_JOINT, tag);
    assert_eq!(c.meta["mode"], "joint");
    let mut p = Policy::load(&c.dir, be).unwrap();
    let obs = observation(&c);
    let noise = c.gold.f32("noise").unwrap().f32().unwrap().to_vec();
    let video_noise = future_noise(&c);
    let steps = c.meta["num_steps"].as_u64().unwrap() as usize;
    assert_eq!(p.bundle.sampler.action_shift, c.meta["action_shift"].as_f64().unwrap());
    let vsig = p
        .bundle
        .scheduler
        .sigmas(steps, c.meta["joint_latent_grid"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as usize).product())
        .unwrap();
    assert_eq!(vsig, c.gold.f32("video_sigmas").unwrap().f32().unwrap(), "the LTX video schedule differs from diffusers'");
    let scales: Vec<f32> = c.meta["guidance_scales"].as_array().unwrap().iter().map(|w| w.as_f64().unwrap() as f32).collect();
    assert!(scales.contains(&1.0) && scales.iter().any(|&w| w != 1.0), "the golden must cover CFG off and on");
    let want_z = c.gold.f32("Z").unwrap();
    let mut prev: Option<(Vec<f32>, Vec<f32>)> = None;
    let mut decoded_any = false;
    for (i, &w) in scales.iter().enumerate() {
        let decode = c.gold.has(&format!("decoded.{i}"));
        let o = InferOptions {
            mode: Some(Mode::Joint),
            num_steps: Some(steps),
            guidance_scale: Some(w),
            noise: Some(noise.clone()),
            video_noise: Some(video_noise.clone()),
            decode_video: decode,
            sampler_loop: Some(sampler_loop),
            ..Default::default()
        };
        let a = p.infer(&obs, &o).unwrap();
        let tag = format!("{tag}/{sampler_loop}");
        assert_eq!((a.mode, a.sampler_loop), (Mode::Joint, sampler_loop));
        assert_eq!(a.guidance.shape.last(), want_z.shape.last(), "e2e guidance tokens Z width");
        check(&format!("planner+heads (Z), w={w}"), &tag, a.guidance.f32().unwrap(), &want_z, tol);
        let want_a = c.gold.f32(&format!("actions.{i}")).unwrap();
        assert_eq!([a.horizon, a.action_dim], want_a.shape[..], "e2e joint action chunk shape");
        check(&format!("joint actions, w={w}"), &tag, &a.actions, &want_a, tol);
        let lat = a.video_latents.expect("joint mode returns its video latents");
        let want_lat = c.gold.f32(&format!("video_latents.{i}")).unwrap();
        assert_eq!(lat.shape, want_lat.shape, "e2e joint video latents shape");
        check(&format!("joint video latents, w={w}"), &tag, lat.f32().unwrap(), &want_lat, tol);
        if decode {
            decoded_any = true;
            let video = a.video.expect("decode_video asked for");
            let want = c.gold.f32(&format!("decoded.{i}")).unwrap();
            let (views, rest) = (want.shape[0], want.shape[1..].to_vec());
            assert_eq!(video.decoded.len(), views, "e2e decoded views");
            let per: usize = rest.iter().product();
            let mut got = vec![];
            for (d, (_, frames)) in video.decoded.iter().zip(&video.views) {
                assert_eq!(d.shape[..], [&[1][..], &rest[..]].concat()[..], "e2e decoded video shape per view");
                assert_eq!(frames.len(), rest[1], "e2e decoded frame count");
                got.extend_from_slice(d.f32().unwrap());
            }
            check(&format!("joint decoded video, w={w}"), &tag, &got, &want, tol);
            // The 8-bit frames are the decoded values clamped and rounded: within one level of the golden's.
            let wv = want.f32().unwrap();
            let (f, hh, ww) = (rest[1], rest[2], rest[3]);
            let mut worst = 0i32;
            for (vi, (_, frames)) in video.views.iter().enumerate() {
                for (fi, fr) in frames.iter().enumerate() {
                    for (px, rgb) in fr.data.chunks_exact(3).enumerate() {
                        for (ch, &g) in rgb.iter().enumerate() {
                            let x = wv[vi * per + ((ch * f + fi) * hh * ww) + px];
                            let q = ((x.clamp(-1.0, 1.0) + 1.0) * 127.5).round() as i32;
                            worst = worst.max((g as i32 - q).abs());
                        }
                    }
                }
            }
            assert!(worst <= 1, "e2e joint frames on {tag}: an 8-bit value is {worst} levels off the golden's");
        }
        if let Some((pa, pl)) = &prev {
            assert!(compare(&a.actions, pa).max_rel > 1e-3, "CFG scale {w} left the joint actions unchanged");
            assert!(compare(lat.f32().unwrap(), pl).max_rel > 1e-3, "CFG scale {w} left the video latents unchanged");
        }
        prev = Some((a.actions, lat.f32().unwrap().to_vec()));
    }
    assert!(decoded_any, "the joint golden holds no decoded video");
}

#[test]
fn golden_e2e_tiny_joint_cpu() {
    run_joint(Box::new(CpuBackend), "cpu", SamplerLoop::Host, 1e-4);
}

#[test]
fn golden_e2e_tiny_joint_wgpu() {
    let gpu = crate::harness::gpu();
    run_joint(Box::new(gpu.clone()), "wgpu", SamplerLoop::Device, 1e-3);
    run_joint(Box::new(gpu.clone()), "wgpu", SamplerLoop::Host, 1e-3);
}

#[test]
fn golden_e2e_crc32_is_zlibs() {
    // zlib.crc32(b"123456789") = 0xCBF43926 (the CRC-32/IEEE check value).
    assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
    assert_ne!(crc32(b"123456788"), 0xCBF4_3926);
}
