//! The policy end to end on a random-init tiny bundle: both backends agree, the
//! same seed repeats bit for bit, CFG changes the actions, and bad observations
//! are errors that leave the loaded policy usable.

use std::path::PathBuf;

use sgwam::backend::cpu::CpuBackend;
use sgwam::model::qwen3_5::preprocess::RgbImage;
use sgwam::policy::{InferOptions, Observation, Policy};
use sgwam::tensor::{compare, Rng};

fn tiny_bundle(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("sgwam-test-tiny-{tag}-{}", std::process::id()));
    let specs = sgwam::bundle::presets::param_specs("tiny").unwrap();
    let opts = sgwam::bundle::init::InitOptions { preset: "tiny".into(), force: true, seed: 7, ..Default::default() };
    sgwam::bundle::init::write_random_bundle(&dir, &specs, &opts).unwrap();
    dir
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
    let vae = walk(&bad).into_iter().find(|p| p.to_string_lossy().contains("vae") && p.extension().is_some_and(|x| x == "safetensors")).unwrap();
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
