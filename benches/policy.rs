//! The whole control step, as `sgwam run` does it: per-stage latency of a warm `Policy::infer`
//! on wgpu and on the CPU reference (same bundle, same observation, same seed), their ratio, and
//! the device work per denoising step (dispatches, submits, bytes up/down) — for `fast` mode at
//! CFG 1 and 2 and `joint` mode. Bundles: random-init `tiny` (and `small` with
//! `SGWAM_BENCH_SMALL=1`). Numbers are medians of `SGWAM_BENCH_RUNS` (default 3) warm calls.
//!
//! `cargo bench --bench policy`

use std::collections::BTreeMap;
use std::path::PathBuf;

use sgwam::backend::cpu::CpuBackend;
use sgwam::backend::wgpu::WgpuBackend;
use sgwam::backend::Backend;
use sgwam::policy::{ActionChunk, InferOptions, Observation, Policy};
use sgwam::rgb_image::RgbImage;
use sgwam::sampler::Mode;
use sgwam::tensor::Rng;

fn bundle(preset: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("sgwam-bench-policy-{preset}"));
    if !dir.join("sgwam.json").exists() {
        let specs = sgwam::policy::params::param_specs(preset).unwrap();
        let opts = sgwam::bundle::init::InitOptions { preset: preset.into(), force: true, seed: 11, ..Default::default() };
        sgwam::bundle::init::write_random_bundle(&dir, &specs, &opts).unwrap();
    }
    dir
}

fn observation(p: &Policy) -> Observation {
    let mut rng = Rng::new(3);
    let images = p
        .bundle
        .cameras()
        .iter()
        .map(|c| (c.clone(), RgbImage::new(128, 128, (0..128 * 128 * 3).map(|_| rng.below(256) as u8).collect()).unwrap()))
        .collect();
    Observation { images, state: rng.normal_vec(p.bundle.dims.state_dim, 0.5), instruction: "put the black bowl on the plate".into() }
}

/// Median per stage over `runs` warm calls (the first call compiles and is not counted).
fn measure(p: &mut Policy, obs: &Observation, o: &InferOptions, runs: usize) -> (BTreeMap<&'static str, f64>, ActionChunk) {
    let mut last = p.infer(obs, o).unwrap();
    let mut per: BTreeMap<&'static str, Vec<f64>> = BTreeMap::new();
    for _ in 0..runs {
        last = p.infer(obs, o).unwrap();
        for (k, v) in &last.timings {
            per.entry(k).or_default().push(*v);
        }
        per.entry("total").or_default().push(last.timings.iter().map(|(_, v)| v).sum());
    }
    let med = per
        .into_iter()
        .map(|(k, mut v)| {
            v.sort_by(|a, b| a.partial_cmp(b).unwrap());
            (k, v[v.len() / 2])
        })
        .collect();
    (med, last)
}

fn main() {
    // First: the CPU adapter's vector width (an environment variable the driver reads).
    sgwam::backend::wgpu::device::prefer_wide_cpu_vectors();
    let runs: usize = std::env::var("SGWAM_BENCH_RUNS").ok().and_then(|s| s.parse().ok()).unwrap_or(3);
    let mut presets = vec!["tiny"];
    if std::env::var("SGWAM_BENCH_SMALL").is_ok_and(|v| v == "1") {
        presets.push("small");
    }
    let wgpu = match WgpuBackend::open(None) {
        Ok(b) => b,
        Err(e) => {
            eprintln!("policy bench: no wgpu adapter ({e})");
            return;
        }
    };
    println!("policy bench on {} (medians of {runs} warm calls, ms)", wgpu.name());
    for preset in presets {
        let dir = bundle(preset);
        let mut gpu = Policy::load(&dir, Box::new(wgpu.clone())).unwrap();
        let mut cpu = Policy::load(&dir, Box::new(CpuBackend)).unwrap();
        let obs = observation(&gpu);
        for (tag, mode, w) in [("fast w=1", Mode::Fast, 1.0f32), ("fast w=2", Mode::Fast, 2.0), ("joint w=1", Mode::Joint, 1.0)] {
            let o = InferOptions { mode: Some(mode), guidance_scale: Some(w), seed: Some(1), ..Default::default() };
            let (g, chunk) = measure(&mut gpu, &obs, &o, runs);
            let (c, _) = measure(&mut cpu, &obs, &o, 1);
            let stages: Vec<String> =
                g.iter().map(|(k, v)| format!("{k} {v:.1} ({:.1}× cpu)", c.get(k).copied().unwrap_or(f64::NAN) / v)).collect();
            println!("{preset:<5} {tag:<9} {}", stages.join(", "));
            if let Some(s) = chunk.per_step {
                println!(
                    "{:<15} per denoising step: {} dispatches, {} submit, {} B up, {} B down; {} steps, {} passes",
                    "",
                    s.dispatches,
                    s.submits,
                    s.bytes_uploaded,
                    s.bytes_downloaded,
                    chunk.evaluations / if w == 1.0 { 1 } else { 2 },
                    chunk.action_passes
                );
            }
        }
    }
}
