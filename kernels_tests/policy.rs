//! The policy end to end on random-init `tiny` (and `small`) bundles: both backends agree in
//! both modes, the same seed repeats bit for bit, CFG changes the actions in one pass per step,
//! a fast-mode step uploads only its own small inputs (the video K/V stay on the device), joint
//! mode decodes a video, and bad observations are errors that leave the loaded policy usable.

use std::path::PathBuf;

use sgwam::backend::cpu::CpuBackend;
use sgwam::bundle::Component;
use sgwam::model::qwen3_5::preprocess::RgbImage;
use sgwam::policy::{InferOptions, Observation, Policy};
use sgwam::sampler::Mode;
use sgwam::tensor::{compare, Rng};

fn bundle(preset: &str, tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("sgwam-test-{preset}-{tag}-{}", std::process::id()));
    let specs = sgwam::policy::params::param_specs(preset).unwrap();
    let opts = sgwam::bundle::init::InitOptions { preset: preset.into(), force: true, seed: 7, ..Default::default() };
    sgwam::bundle::init::write_random_bundle(&dir, &specs, &opts).unwrap();
    dir
}

fn tiny_bundle(tag: &str) -> PathBuf {
    bundle("tiny", tag)
}

fn observation(p: &Policy, seed: u64) -> Observation {
    let mut rng = Rng::new(seed);
    let images = p
        .bundle
        .cameras()
        .iter()
        .map(|c| (c.clone(), RgbImage::new(64, 96, (0..64 * 96 * 3).map(|_| (rng.below(256)) as u8).collect()).unwrap()))
        .collect();
    let s = p.bundle.dims.state_dim;
    Observation { images, state: rng.normal_vec(s, 0.5), instruction: "put the black bowl on the plate".into() }
}

#[test]
fn tiny_policy_backends_agree_and_repeat() {
    let dir = tiny_bundle("agree");
    let mut cpu = Policy::load(&dir, Box::new(CpuBackend)).unwrap();
    let mut gpu = Policy::load(&dir, Box::new(crate::harness::gpu().clone())).unwrap();
    let obs = observation(&cpu, 1);
    let o = InferOptions { seed: Some(3), ..Default::default() };
    let a = cpu.infer(&obs, &o).unwrap();
    let b = gpu.infer(&obs, &o).unwrap();
    assert_eq!(a.actions.len(), a.horizon * a.action_dim);
    assert!(a.actions.iter().all(|x| x.is_finite()));
    let s = compare(&b.actions, &a.actions);
    eprintln!("tiny policy cpu vs wgpu: max rel {:.2e}; wgpu stages {:?}", s.max_rel, b.timings);
    assert!(s.max_rel <= 1e-3, "cpu vs wgpu actions differ: {s:?}");
    // Same seed, same backend: bit-identical (and the cached text/graphs change nothing).
    assert_eq!(gpu.infer(&obs, &o).unwrap().actions, b.actions);
    assert_eq!(cpu.infer(&obs, &o).unwrap().actions, a.actions);
    // Another seed gives other actions.
    assert_ne!(gpu.infer(&obs, &InferOptions { seed: Some(4), ..Default::default() }).unwrap().actions, b.actions);
    // One action pass per step at CFG scale 1; a scale > 1 changes the actions.
    assert_eq!(b.action_passes, gpu.bundle.sampler.num_steps);
    let c = gpu.infer(&obs, &InferOptions { seed: Some(3), guidance_scale: Some(3.0), ..Default::default() }).unwrap();
    assert_eq!(c.action_passes, b.action_passes, "CFG runs both branches in one batched pass per step");
    assert!(compare(&c.actions, &b.actions).max_rel > 1e-4, "CFG scale 3 left the actions unchanged");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn tiny_joint_mode_agrees_decodes_and_batches_cfg() {
    let dir = tiny_bundle("joint");
    let mut cpu = Policy::load(&dir, Box::new(CpuBackend)).unwrap();
    let mut gpu = Policy::load(&dir, Box::new(crate::harness::gpu().clone())).unwrap();
    let obs = observation(&cpu, 5);
    let joint = |w: f32, video: bool| InferOptions {
        mode: Some(Mode::Joint),
        num_steps: Some(3),
        guidance_scale: Some(w),
        seed: Some(9),
        decode_video: video,
        foresight: true,
        ..Default::default()
    };
    let a = cpu.infer(&obs, &joint(1.0, false)).unwrap();
    let b = gpu.infer(&obs, &joint(1.0, true)).unwrap();
    assert_eq!(a.mode, Mode::Joint);
    let s = compare(&b.actions, &a.actions);
    eprintln!("tiny joint cpu vs wgpu: max rel {:.2e}; wgpu stages {:?}", s.max_rel, b.timings);
    assert!(s.max_rel <= 1e-3, "joint mode: cpu vs wgpu actions differ: {s:?}");
    assert_eq!((b.action_passes, b.evaluations), (3, 3), "scale 1: one pass, one velocity per step");
    // Joint actions differ from fast-mode actions with the same noise (the video is noisy, not t = 0).
    let f = gpu.infer(&obs, &InferOptions { mode: Some(Mode::Fast), ..joint(1.0, false) }).unwrap();
    assert!(compare(&f.actions, &b.actions).max_rel > 1e-4, "joint and fast mode gave the same actions");
    // The decoded video: 9 frames per view at the VAE's frame size; foresight maps per view and keyframe.
    let v = b.video.as_ref().expect("decode_video asked for");
    assert_eq!(v.views.len(), obs.images.len());
    for (_, frames) in &v.views {
        assert_eq!(frames.len(), sgwam::policy::JOINT_FRAMES);
        assert!(frames.windows(2).any(|p| p[0].data != p[1].data), "all decoded frames are identical");
    }
    let fs = b.foresight.as_ref().expect("foresight asked for");
    assert_eq!(fs.f_tg.shape[..3], [obs.images.len(), fs.f_tg.shape[1], fs.grid[0] * fs.grid[1]]);
    let imgs = sgwam::policy::foresight::pca_rgb(&fs.f_spa, fs.grid, 4).unwrap();
    assert_eq!(imgs.len(), fs.f_spa.shape[0] * fs.f_spa.shape[1]);
    // CFG: both branches in one pass per step, two velocity fields; the actions change.
    let c = gpu.infer(&obs, &joint(2.5, false)).unwrap();
    assert_eq!((c.action_passes, c.evaluations), (3, 6));
    assert!(compare(&c.actions, &b.actions).max_rel > 1e-4, "CFG 2.5 left the joint actions unchanged");
    let cc = cpu.infer(&obs, &joint(2.5, false)).unwrap();
    assert!(compare(&c.actions, &cc.actions).max_rel <= 1e-3, "joint CFG: cpu vs wgpu differ");
    // Bit-identical on repeat.
    assert_eq!(gpu.infer(&obs, &joint(2.5, false)).unwrap().actions, c.actions);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A fast-mode denoising step on its own device: 1 submit, the step graph's dispatches, and
/// uploads of only state + noisy actions + timestep embedding per batch row (the per-layer
/// video K/V never leave the device); a warm call creates no buffers, pipelines or bind groups.
#[test]
fn fast_mode_step_counters() {
    let dir = tiny_bundle("counters");
    let be = crate::harness::open_gpu();
    let gpu_counters = be.gpu.counters.clone();
    let mut p = Policy::load(&dir, Box::new(be)).unwrap();
    let obs = observation(&p, 6);
    for w in [1.0f32, 2.0] {
        let o = InferOptions { num_steps: Some(4), guidance_scale: Some(w), seed: Some(1), ..Default::default() };
        p.infer(&obs, &o).unwrap();
        let before = gpu_counters.snapshot();
        let c = p.infer(&obs, &o).unwrap();
        let total = gpu_counters.snapshot() - before;
        assert_eq!((total.buffers_created, total.pipelines_compiled, total.bind_groups_created), (0, 0, 0), "warm call created objects");
        let s = c.per_step.expect("wgpu counts per step");
        let bsz = if w == 1.0 { 1 } else { 2 };
        let (h, a, sd) = (c.horizon, c.action_dim, p.bundle.dims.state_dim);
        let want = (bsz * (sd + h * a + 256) * 4) as u64;
        eprintln!("fast step at w={w}: {s:?}");
        assert_eq!(s.submits, 1, "one submit per denoising step");
        assert_eq!(s.bytes_uploaded, want, "a step uploads state + actions + timestep only");
        assert_eq!(s.bytes_downloaded, (bsz * h * a * 4) as u64, "a step reads back the velocity only");
        assert!(s.dispatches > 0);
        assert_eq!(c.action_passes, 4);
    }
    // joint mode: the text and guidance K/V are made once per chunk, so a step uploads only the
    // video latents + their per-token timestep embedding + the text mask + the action-side inputs.
    for w in [1.0f32, 2.0] {
        let o = InferOptions { mode: Some(Mode::Joint), num_steps: Some(3), guidance_scale: Some(w), seed: Some(1), ..Default::default() };
        p.infer(&obs, &o).unwrap();
        let before = gpu_counters.snapshot();
        let c = p.infer(&obs, &o).unwrap();
        let total = gpu_counters.snapshot() - before;
        assert_eq!(
            (total.buffers_created, total.pipelines_compiled, total.bind_groups_created),
            (0, 0, 0),
            "warm joint call created objects"
        );
        let s = c.per_step.expect("wgpu counts per step");
        eprintln!("joint step at w={w}: {s:?}");
        let (h, a, sd) = (c.horizon, c.action_dim, p.bundle.dims.state_dim);
        // The observation's 64 × 96 frames → 2 × 3 latents per frame (×32), 2 latent frames.
        let cfgv = |c: Component, k: &str| p.bundle.config(c)[k].as_u64().unwrap() as usize;
        let (v, n) = (obs.images.len(), 2 * (64 / 32) * (96 / 32));
        let t5: sgwam::model::t5::T5Config = serde_json::from_value(p.bundle.config(Component::TextEncoder).clone()).unwrap();
        let (ch, l) = (cfgv(Component::Vae, "latent_channels"), t5.max_length);
        let want = (v * n * (ch + 256) + l + sd + h * a + 256) * 4;
        assert_eq!(s.submits, 1);
        assert_eq!(s.bytes_uploaded, want as u64, "a joint step uploads latents, timestep embeddings, mask and action inputs only");
        assert_eq!((c.action_passes, c.evaluations), (3, if w == 1.0 { 3 } else { 6 }));
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The `small` preset (planner hidden 512 × 8 layers with d 128 attention, video expert 4 × 512,
/// action expert 4 × 256): cpu and wgpu agree. This is the size at which the lavapipe loop
/// budget first bit the CPU attention kernel.
#[test]
fn small_policy_backends_agree() {
    let dir = bundle("small", "agree");
    let mut cpu = Policy::load(&dir, Box::new(CpuBackend)).unwrap();
    let mut gpu = Policy::load(&dir, Box::new(crate::harness::gpu().clone())).unwrap();
    let obs = observation(&cpu, 8);
    let o = InferOptions { num_steps: Some(2), seed: Some(2), guidance_scale: Some(1.5), ..Default::default() };
    let a = cpu.infer(&obs, &o).unwrap();
    let b = gpu.infer(&obs, &o).unwrap();
    let z = compare(b.guidance.f32().unwrap(), a.guidance.f32().unwrap());
    let s = compare(&b.actions, &a.actions);
    eprintln!("small policy cpu vs wgpu: Z max rel {:.2e}, actions {:.2e}; wgpu stages {:?}", z.max_rel, s.max_rel, b.timings);
    assert!(z.max_rel <= 1e-3, "small planner: cpu vs wgpu guidance differ: {z:?}");
    assert!(s.max_rel <= 1e-3, "small policy: cpu vs wgpu actions differ: {s:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_observations_are_errors_and_the_policy_survives() {
    let dir = tiny_bundle("bad");
    let mut p = Policy::load(&dir, Box::new(crate::harness::gpu().clone())).unwrap();
    let o = InferOptions::default();
    let good = observation(&p, 2);
    let mut cases: Vec<(Observation, &str)> = vec![];
    let mut x = observation(&p, 2);
    x.images[0].0 = "nope".into();
    cases.push((x, "unknown camera view"));
    let mut x = observation(&p, 2);
    x.images.push(x.images[0].clone());
    cases.push((x, "images"));
    let mut x = observation(&p, 2);
    x.state.push(0.0);
    cases.push((x, "state has"));
    let mut x = observation(&p, 2);
    x.state[1] = f32::NAN;
    cases.push((x, "state value 1"));
    let mut x = observation(&p, 2);
    x.instruction = "  ".into();
    cases.push((x, "empty instruction"));
    for (obs, want) in cases {
        let e = p.infer(&obs, &o).unwrap_err().to_string();
        assert!(e.contains(want), "expected {want:?} in {e:?}");
    }
    let e = p.infer(&good, &InferOptions { mode: Some(Mode::Fast), decode_video: true, ..Default::default() }).unwrap_err().to_string();
    assert!(e.contains("joint"), "{e}");
    let e = p.infer(&good, &InferOptions { noise: Some(vec![0.5; 3]), ..Default::default() }).unwrap_err().to_string();
    assert!(e.contains("noise has 3 values"), "{e}");
    let e = p.infer(&good, &InferOptions { guidance_scale: Some(f32::NAN), ..Default::default() }).unwrap_err().to_string();
    assert!(e.contains("guidance scale"), "{e}");
    assert!(p.infer(&good, &o).is_ok(), "the policy must stay usable after bad input");
    // A bundle with a corrupted weight file is refused at load, naming the file.
    let bad = std::env::temp_dir().join(format!("sgwam-test-tiny-corrupt-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&bad);
    std::fs::create_dir_all(&bad).unwrap();
    for e in walk(&dir) {
        let rel = e.strip_prefix(&dir).unwrap();
        let to = bad.join(rel);
        std::fs::create_dir_all(to.parent().unwrap()).unwrap();
        std::fs::copy(&e, &to).unwrap();
    }
    let vae =
        walk(&bad).into_iter().find(|p| p.to_string_lossy().contains("vae") && p.extension().is_some_and(|x| x == "safetensors")).unwrap();
    let bytes = std::fs::read(&vae).unwrap();
    std::fs::write(&vae, &bytes[..bytes.len() / 2]).unwrap();
    let e = Policy::load(&bad, Box::new(CpuBackend)).err().expect("truncated weights must fail").to_string();
    assert!(e.contains("vae"), "{e}");
    let _ = std::fs::remove_dir_all(&bad);
    let _ = std::fs::remove_dir_all(&dir);
}

fn walk(d: &std::path::Path) -> Vec<PathBuf> {
    let mut out = vec![];
    for e in std::fs::read_dir(d).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}
