//! The policy end to end on random-init `tiny` (and `small`) bundles: both backends agree in
//! both modes, the same seed repeats bit for bit, CFG changes the actions in one pass per step,
//! the denoising loop runs on the device in one submission per chunk and equals the host sampler,
//! joint mode decodes a video, and bad observations are errors that leave the loaded policy usable.

use std::path::PathBuf;

use sgwam::backend::cpu::CpuBackend;
use sgwam::bundle::Component;
use sgwam::policy::{InferOptions, Observation, Policy};
use sgwam::rgb_image::RgbImage;
use sgwam::sampler::{Mode, SamplerLoop};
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

/// The device-resident denoising loop on its own device: in both modes a warm call creates no
/// buffer, texture, pipeline or bind group; the denoising stage is the video (or context K/V)
/// pass plus ONE loop submission whatever the step count, uploading the chunk's inputs once and
/// reading back only the final chunk; per step nothing moves but the loop's dispatches.
#[test]
fn device_loop_counters() {
    let dir = tiny_bundle("counters");
    let be = crate::harness::open_gpu();
    let gpu_counters = be.gpu.counters.clone();
    let mut p = Policy::load(&dir, Box::new(be)).unwrap();
    let obs = observation(&p, 6);
    let sd = p.bundle.dims.state_dim;
    for mode in [Mode::Fast, Mode::Joint] {
        for w in [1.0f32, 2.0] {
            let (mut chunk_submits, mut uploads) = (vec![], vec![]);
            for steps in [4usize, 16] {
                let o =
                    InferOptions { mode: Some(mode), num_steps: Some(steps), guidance_scale: Some(w), seed: Some(1), ..Default::default() };
                p.infer(&obs, &o).unwrap();
                let before = gpu_counters.snapshot();
                let c = p.infer(&obs, &o).unwrap();
                let total = gpu_counters.snapshot() - before;
                assert_eq!(total.creations(), 0, "{mode} w={w} N={steps}: a warm call created objects: {total:?}");
                assert_eq!(c.sampler_loop, SamplerLoop::Device, "wgpu runs the loop on the device by default");
                let (s, d, chunk) = (c.per_step.unwrap(), c.denoise.unwrap(), c.per_chunk.unwrap());
                eprintln!("{mode} w={w} N={steps}: per step {s:?}\n  denoising {d:?}\n  chunk {chunk:?}");
                assert_eq!(chunk, total, "the chunk's counters are the call's");
                assert_eq!((s.submits, s.bytes_uploaded, s.bytes_downloaded), (0, 0, 0), "nothing moves per step");
                assert!(s.dispatches > 0);
                assert_eq!(d.submits, 2, "the video (context) pass and one loop submission");
                let (ha, g) = (c.horizon * c.action_dim, if w == 1.0 { 1 } else { 2 });
                let down = match mode {
                    Mode::Fast => ha * 4,
                    // The loop reads back the future latents (on the bundle's vae_frame grid) and the actions.
                    Mode::Joint => {
                        let lat = |k: &str| p.bundle.config(Component::Vae)[k].as_u64().unwrap() as usize;
                        let f = p.bundle.vae_frame;
                        (obs.images.len() * (f.height / 32) * (f.width / 32) * lat("latent_channels") + ha) * 4
                    }
                };
                assert_eq!(d.bytes_downloaded, down as u64, "{mode}: one readback of the final chunk");
                assert_eq!((c.action_passes, c.evaluations), (steps, g * steps));
                chunk_submits.push(chunk.submits);
                uploads.push(d.bytes_uploaded);
            }
            assert_eq!(chunk_submits[0], chunk_submits[1], "{mode} w={w}: submits per chunk depend on the step count");
            // 12 more steps upload 12 more σ values per stream (one table each), nothing else.
            let tables = if mode == Mode::Fast { 1 } else { 2 };
            assert_eq!(uploads[1] - uploads[0], 12 * 4 * tables, "{mode} w={w}: the denoising upload grows with the step count");
        }
    }
    // The host loop on the same device still does one submit per step, uploading only the step's
    // own inputs (the video K/V stay on the device).
    let o = InferOptions { num_steps: Some(4), seed: Some(1), sampler_loop: Some(SamplerLoop::Host), ..Default::default() };
    p.infer(&obs, &o).unwrap();
    let before = gpu_counters.snapshot();
    let c = p.infer(&obs, &o).unwrap();
    assert_eq!((gpu_counters.snapshot() - before).creations(), 0, "warm host-loop call created objects");
    let s = c.per_step.unwrap();
    assert_eq!(s.submits, 1);
    assert_eq!(s.bytes_uploaded, ((sd + c.horizon * c.action_dim + 256) * 4) as u64);
    assert_eq!(s.bytes_downloaded, (c.horizon * c.action_dim * 4) as u64);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The device loop equals the host sampler (`sampler.rs` driving the step graph): same seed and
/// noise, both modes, CFG off and on, on the device (f32, ≤ 1e-5 max-norm relative on the final
/// chunk) and on the CPU reference (exactly: the same f32 ops in the same order).
#[test]
fn device_loop_equals_host_sampler() {
    let dir = tiny_bundle("loop");
    let mut gpu = Policy::load(&dir, Box::new(crate::harness::gpu().clone())).unwrap();
    let mut cpu = Policy::load(&dir, Box::new(CpuBackend)).unwrap();
    let obs = observation(&gpu, 12);
    for mode in [Mode::Fast, Mode::Joint] {
        for w in [1.0f32, 2.5] {
            let o = |l: SamplerLoop| InferOptions {
                mode: Some(mode),
                num_steps: Some(if mode == Mode::Fast { 6 } else { 3 }),
                guidance_scale: Some(w),
                seed: Some(21),
                sampler_loop: Some(l),
                ..Default::default()
            };
            let host = gpu.infer(&obs, &o(SamplerLoop::Host)).unwrap();
            let dev = gpu.infer(&obs, &o(SamplerLoop::Device)).unwrap();
            assert_eq!((host.sampler_loop, dev.sampler_loop), (SamplerLoop::Host, SamplerLoop::Device));
            let s = compare(&dev.actions, &host.actions);
            let hc = cpu.infer(&obs, &o(SamplerLoop::Host)).unwrap();
            let dc = cpu.infer(&obs, &o(SamplerLoop::Device)).unwrap();
            let sc = compare(&dc.actions, &hc.actions);
            eprintln!("{mode} w={w}: device loop vs host loop: wgpu max rel {:.2e}, cpu {:.2e}", s.max_rel, sc.max_rel);
            assert_eq!(dev.actions.len(), host.actions.len());
            assert!(!s.non_finite && s.max_rel <= 1e-5, "{mode} w={w}: wgpu device loop vs host sampler: {s:?}");
            assert_eq!(dc.actions, hc.actions, "{mode} w={w}: on the CPU reference the device loop is the host sampler's bits");
            assert_eq!((dev.action_passes, dev.evaluations), (host.action_passes, host.evaluations));
            assert!(compare(&dev.actions, &hc.actions).max_rel <= 1e-3, "{mode} w={w}: wgpu device loop vs the cpu reference");
        }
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
    let e = p.infer(&good, &InferOptions { mode: Some(Mode::Fast), video_noise: Some(vec![0.5; 3]), ..Default::default() });
    assert!(e.unwrap_err().to_string().contains("video_noise needs joint mode"));
    let joint = InferOptions { mode: Some(Mode::Joint), num_steps: Some(2), ..Default::default() };
    let e = p.infer(&good, &InferOptions { video_noise: Some(vec![0.5; 3]), ..joint.clone() }).unwrap_err().to_string();
    assert!(e.contains("video_noise has 3 values"), "{e}");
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

/// The text encoder evicted after use (`TextEncoderResidency::Evict`) gives its device weights
/// back, changes no action bit, and comes back for a new instruction; the memory table accounts
/// for every component.
#[test]
fn evicted_text_encoder_frees_its_device_weights_and_changes_nothing() {
    use sgwam::policy::TextEncoderResidency;
    let dir = tiny_bundle("evict");
    let gpu = crate::harness::gpu().clone();
    let mut keep = Policy::load(&dir, Box::new(gpu.clone())).unwrap().with_text_encoder_residency(TextEncoderResidency::Keep);
    let mut evict = Policy::load(&dir, Box::new(gpu.clone())).unwrap().with_text_encoder_residency(TextEncoderResidency::Evict);
    assert!(evict.evicts_text_encoder() && !keep.evicts_text_encoder());
    let obs = observation(&keep, 5);
    let o = InferOptions { seed: Some(2), ..Default::default() };
    let a = keep.infer(&obs, &o).unwrap();
    // The stage hook announces each stage as it starts, in the order the chunk times them.
    let started = std::sync::Arc::new(std::sync::Mutex::new(Vec::<String>::new()));
    let log = started.clone();
    evict.on_stage(move |s| log.lock().unwrap().push(s.to_string()));
    let b = evict.infer(&obs, &o).unwrap();
    let timed: Vec<String> = b.timings.iter().map(|(k, _)| k.to_string()).collect();
    assert_eq!(*started.lock().unwrap(), timed, "the stage hook and the stage timings disagree");
    assert_eq!(a.actions, b.actions, "evicting the text encoder after use changed the actions");
    let text_bytes = |p: &Policy| p.memory_report().iter().find(|m| m.component == "text_encoder").unwrap().device_bytes;
    assert!(text_bytes(&keep).unwrap() > 0, "the kept text encoder holds no device weights");
    assert_eq!(text_bytes(&evict), Some(0), "the evicted text encoder still holds device weights");
    for m in evict.memory_report() {
        assert!(m.disk_bytes > 0, "{}: no bytes on disk", m.component);
        if m.component != "text_encoder" {
            assert!(m.device_bytes.unwrap() > 0 && m.peak_activation_bytes > 0, "{m:?}: nothing on the device after a run");
        }
    }
    // A new instruction compiles the encoder again; the result equals the kept encoder's.
    let obs2 = Observation { instruction: "open the top drawer".into(), ..obs };
    assert_eq!(keep.infer(&obs2, &o).unwrap().actions, evict.infer(&obs2, &o).unwrap().actions);
    // The CPU reference reads host weights: no device column.
    let cpu = Policy::load(&dir, Box::new(CpuBackend)).unwrap();
    assert!(cpu.memory_report().iter().all(|m| m.device_bytes.is_none()));
}

/// Every device weight is in one component's row: the rows sum to what the device holds, the
/// joined [q | k | v] weights of the DiT and the action expert (`WeightStore::rows_of`) in the
/// world-action model's. On a device of the test's own, so no other test's weights count.
#[test]
fn memory_rows_sum_to_the_device_weights() {
    use sgwam::backend::Backend;
    let dir = tiny_bundle("memory-sum");
    let be = crate::harness::open_cpu_adapter();
    let mut p = Policy::load(&dir, Box::new(be.clone())).unwrap();
    p.infer(&observation(&p, 3), &InferOptions { seed: Some(1), ..Default::default() }).unwrap();
    let rows: u64 = p.memory_report().iter().map(|m| m.device_bytes.unwrap()).sum();
    let all = be.device_weight_bytes(&|_| true).unwrap();
    assert!(all > 0);
    assert_eq!(rows, all, "the memory table's rows ({rows} B) against the device's weights ({all} B)");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `sgwam info --memory` loads the bundle on the device, runs one inference and prints every
/// component's bytes on disk, on the device and its peak activations, as the bundle's own sizes.
#[test]
fn info_memory_reports_every_component() {
    let dir = tiny_bundle("info");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_sgwam")).args(["info", dir.to_str().unwrap(), "--memory"]).output().unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{out}\n{}", String::from_utf8_lossy(&o.stderr));
    let b = sgwam::bundle::Bundle::open(&dir).unwrap();
    for (name, c) in
        [("planner", Component::Planner), ("text_encoder", Component::TextEncoder), ("vae", Component::Vae), ("wam", Component::Wam)]
    {
        let row =
            out.lines().rev().find(|l| l.split_whitespace().next() == Some(name)).unwrap_or_else(|| panic!("no {name} row in\n{out}"));
        let cols: Vec<f64> = row.split_whitespace().skip(1).map(|v| v.parse().unwrap()).collect();
        assert_eq!(cols.len(), 3, "{row}");
        let disk = b.store(c).nbytes() as f64 / 1048576.0;
        assert!((cols[0] - disk).abs() <= 0.05, "{name}: disk {} MiB vs the bundle's {disk:.2}", cols[0]);
        assert!(cols[1] > 0.0 && cols[2] > 0.0, "{name}: device and activation bytes are measured: {row}");
    }
    assert!(out.contains("peak RSS"), "{out}");
    let _ = std::fs::remove_dir_all(&dir);
}
