//! Sampler: schedules against diffusers' goldens, the Euler/CFG driver against the
//! `sampler_tiny` golden trajectory, pass counting, errors, the noise source, and the sampler's
//! device kernels (Euler step with CFG, timestep sinusoid) against the CPU reference and the
//! host sampler.

use std::path::Path;

use sgwam::backend::cpu::CpuBackend;
use sgwam::backend::Backend;
use sgwam::error::Error;
use sgwam::golden::Golden;
use sgwam::graph::{GraphBuilder, Var};
use sgwam::model::ltx::timestep::{sinusoid, sinusoid_freqs, SINUSOID_DIM, TIMESTEP_SCALE};
use sgwam::sampler::euler_step;
use sgwam::sampler::{
    action_sigmas, cfg_combine, linspace, portable_ln, sample, sample_batched, sample_streams, FlowMatchConfig, Guided, Noise,
    SampleOptions, Stream,
};
use sgwam::tensor::{DType, Rng, Tensor, Tensors};
use sgwam::weights::WeightStore;

use crate::harness::{rand_input, Case};

fn golden_dir() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/kernels_tests/golden"))
}

fn schedule_json() -> serde_json::Value {
    let p = golden_dir().join("schedule/ltx_sigmas.json");
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn floats(v: &serde_json::Value) -> Vec<f32> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()
}

fn max_abs(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (*x as f64 - *y as f64).abs()).fold(0.0, f64::max)
}

#[test]
fn ltx_sigmas_match_diffusers() {
    let g = schedule_json();
    let cfg = FlowMatchConfig::from_json(&g["scheduler_config"], "golden scheduler_config").unwrap();
    assert_eq!(cfg, FlowMatchConfig::ltx_video(), "the golden config is LTX-Video 0.9.1's");
    let cases = g["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 30);
    let mut worst = 0f64;
    for c in cases {
        let n = c["num_steps"].as_u64().unwrap() as usize;
        let tok = c["num_tokens"].as_u64().unwrap() as usize;
        let mu = c["mu"].as_f64().unwrap();
        assert!((cfg.mu(tok) - mu).abs() <= 1e-12 * mu.abs().max(1.0), "mu({tok}) = {} vs {mu}", cfg.mu(tok));
        let s = cfg.sigmas(n, tok).unwrap();
        let want = floats(&c["sigmas"]);
        let e = max_abs(&s, &want);
        worst = worst.max(e);
        // the golden is f32 arithmetic restated from diffusers; we do the same ops in the same order
        assert!(e <= 2.5e-7, "N={n} tokens={tok}: sigmas {s:?} vs {want:?} (max abs {e:.2e})");
        assert_eq!(s.len(), n + 1);
        assert_eq!(*s.last().unwrap(), 0.0);
        assert!((s[n - 1] - 0.1).abs() < 1e-6, "terminal stretch puts the last non-zero sigma at 0.1");
        let t = cfg.timesteps(&s);
        let tw = floats(&c["timesteps"]);
        assert!(max_abs(&t, &tw) <= 2.5e-4, "timesteps {t:?} vs {tw:?}");
    }
    eprintln!("LTX schedule: worst |Δσ| over 30 cases = {worst:.2e}");
}

#[test]
fn ltx_example_from_the_doc() {
    // docs/golden/schedule.md: N = 10, N_tok = 704 (2 × 16 × 22)
    let s = FlowMatchConfig::ltx_video().sigmas(10, 2 * 16 * 22).unwrap();
    let want = [1.0, 0.94802, 0.88941, 0.82280, 0.74643, 0.65800, 0.55440, 0.43135, 0.28283, 0.1, 0.0];
    for (a, b) in s.iter().zip(want) {
        assert!((*a as f64 - b).abs() < 6e-6, "{s:?}");
    }
}

#[test]
fn ltx_schedule_errors_and_defaults() {
    let c = FlowMatchConfig::ltx_video();
    assert!(matches!(c.sigmas(1, 100), Err(Error::Input(_))), "N = 1 with a terminal stretch is NaN in diffusers: an error here");
    assert!(matches!(c.sigmas(0, 100), Err(Error::Input(_))));
    // diffusers class defaults for missing keys
    let d = FlowMatchConfig::from_json(&serde_json::json!({}), "empty").unwrap();
    assert_eq!(d, FlowMatchConfig::default());
    assert_eq!(d.base_shift, 0.5);
    assert_eq!(d.max_shift, 1.15);
    // unshifted: plain linspace (0.9.5+ conversions)
    let plain = d.sigmas(4, 999).unwrap();
    assert_eq!(plain, vec![1.0, 0.75, 0.5, 0.25, 0.0]);
    for (k, v) in [("use_karras_sigmas", true), ("invert_sigmas", true), ("stochastic_sampling", true)] {
        let e = FlowMatchConfig::from_json(&serde_json::json!({ k: v }), "cfg").unwrap_err();
        assert!(matches!(e, Error::Unsupported(_)) && e.to_string().contains(k), "{e}");
    }
    let e = FlowMatchConfig::from_json(&serde_json::json!({"base_shift": "x"}), "sched.json").unwrap_err();
    assert!(e.to_string().contains("sched.json") && e.to_string().contains("base_shift"), "{e}");
    let e = FlowMatchConfig::from_json(&serde_json::json!({"time_shift_type": "cubic"}), "s").unwrap_err();
    assert!(e.to_string().contains("time_shift_type"), "{e}");
    // linear time shift follows mu/(mu + 1/s - 1)
    let lin = FlowMatchConfig::from_json(
        &serde_json::json!({"use_dynamic_shifting": true, "time_shift_type": "linear", "base_shift": 0.95, "max_shift": 2.05,
                            "base_image_seq_len": 1024, "max_image_seq_len": 4096}),
        "lin",
    )
    .unwrap();
    let s = lin.sigmas(4, 1024).unwrap();
    let mu = 0.95f32;
    assert_eq!(s[1], mu / (mu + (1.0 / 0.75f32 - 1.0)));
}

#[test]
fn action_schedule_matches_goldens() {
    // SPEC §8 static shift (f64), against diffusers' static-shift schedules (f32 arithmetic)
    let g = schedule_json();
    for c in g["static_shift_cases"].as_array().unwrap() {
        let n = c["num_steps"].as_u64().unwrap() as usize;
        let shift = c["shift"].as_f64().unwrap();
        let s = action_sigmas(n, shift).unwrap();
        let e = max_abs(&s, &floats(&c["sigmas"]));
        assert!(e <= 2e-7, "N={n}: {s:?} vs {:?}", c["sigmas"]);
    }
    // docs/sgwam_heads.md §9: N = 4, s = 5
    let s = action_sigmas(4, 5.0).unwrap();
    let want = [1.0f32, 0.9375, 0.833_333_3, 0.625, 0.0];
    assert!(max_abs(&s, &want) < 1e-7, "{s:?}");
    // sampler_tiny golden sigmas (torch f64 schedule cast to f32): bit-exact
    let gold = Golden::open(&golden_dir().join("sgwam/sampler_tiny/golden.safetensors")).unwrap();
    assert_eq!(s, gold.f32("sigmas").unwrap().into_f32().unwrap());
    // default 10 steps
    let s10 = action_sigmas(10, 5.0).unwrap();
    assert_eq!(s10.len(), 11);
    assert!(s10.windows(2).all(|w| w[0] > w[1]), "{s10:?}");
    assert_eq!(action_sigmas(3, 1.0).unwrap(), vec![1.0, (2.0f64 / 3.0) as f32, (1.0f64 / 3.0) as f32, 0.0]);
    assert!(action_sigmas(0, 5.0).is_err());
    assert!(action_sigmas(4, 0.0).is_err());
    assert!(action_sigmas(4, f64::NAN).is_err());
}

#[test]
fn linspace_is_numpys() {
    assert_eq!(linspace(1.0, 0.1, 10).last().copied(), Some(0.1));
    assert_eq!(linspace(1.0, 0.5, 1), vec![1.0]);
    assert!(linspace(0.0, 1.0, 0).is_empty());
    let v = linspace(1.0, 1.0 / 7.0, 7);
    for (i, x) in v.iter().enumerate().take(6) {
        assert_eq!(*x, i as f64 * ((1.0 / 7.0 - 1.0) / 6.0) + 1.0);
    }
}

/// The Euler + CFG driver fed the golden's recorded velocities must retrace the golden
/// trajectory of `sampler_tiny` (N = 4, s = 5, w = 2, fast mode).
#[test]
fn driver_reproduces_sampler_tiny_trajectory() {
    let g = Golden::open(&golden_dir().join("sgwam/sampler_tiny/golden.safetensors")).unwrap();
    let noise = g.f32("noise").unwrap().into_f32().unwrap();
    let traj = g.f32("trajectory").unwrap();
    let vc = g.f32("velocity_guided").unwrap();
    let vu = g.f32("velocity_unguided").unwrap();
    let vel = g.f32("velocity").unwrap();
    let n = 8 * 7;
    let step = |t: &sgwam::tensor::Tensor, i: usize| t.f32().unwrap()[i * n..(i + 1) * n].to_vec();
    let sigmas = action_sigmas(4, 5.0).unwrap();
    let mut seen_taus = vec![];
    let mut worst_in = 0f64;
    let out = sample(noise.clone(), &sigmas, SampleOptions { guidance_scale: 2.0, record: true }, |i, tau, x, guided| {
        worst_in = worst_in.max(max_abs(x, &step(&traj, i)));
        if guided {
            seen_taus.push(tau);
        }
        Ok(if guided { step(&vc, i) } else { step(&vu, i) })
    })
    .unwrap();
    assert_eq!(seen_taus, sigmas[..4].to_vec());
    assert_eq!(out.passes, vec![2; 4], "w = 2: a guided and an unguided pass per step");
    assert_eq!(out.evaluations, vec![2; 4]);
    let want = g.f32("actions").unwrap().into_f32().unwrap();
    let e = max_abs(&out.x, &want);
    assert!(e <= 1e-6, "final actions differ from the golden by {e:.2e}");
    assert!(worst_in <= 1e-6, "the states handed to the model drift from the golden trajectory by {worst_in:.2e}");
    assert_eq!(out.trajectory.len(), 5);
    for i in 0..5 {
        assert!(max_abs(&out.trajectory[i], &step(&traj, i)) <= 1e-6, "trajectory[{i}]");
    }
    for i in 0..4 {
        assert!(max_abs(&out.velocity[i], &step(&vel, i)) <= 1e-6, "combined velocity at step {i}");
    }
    // the batched form gives the same bits with one model call per step
    let out_b = sample_batched(noise, &sigmas, SampleOptions { guidance_scale: 2.0, record: true }, |i, _tau, _x, want_u| {
        assert!(want_u);
        Ok(Guided { cond: step(&vc, i), uncond: Some(step(&vu, i)) })
    })
    .unwrap();
    assert_eq!(out_b.x, out.x);
    assert_eq!(out_b.passes, vec![1; 4]);
    assert_eq!(out_b.evaluations, vec![2; 4]);
    eprintln!("sampler_tiny: final |Δ| = {e:.2e}");
}

/// For one data point y the exact flow-matching velocity is (x − y)/τ; Euler then lands on y.
#[test]
fn euler_follows_the_straight_path() {
    let mut rng = Rng::new(11);
    let y: Vec<f32> = rng.normal_vec(37, 1.5);
    let x0 = Noise::new(5).normal_vec(37);
    for shift in [1.0, 5.0] {
        let sig = action_sigmas(10, shift).unwrap();
        let out = sample(x0.clone(), &sig, SampleOptions::default(), |_, tau, x, guided| {
            assert!(guided, "scale 1 never asks for the unguided branch");
            Ok(x.iter().zip(&y).map(|(a, b)| (a - b) / tau).collect())
        })
        .unwrap();
        assert_eq!(out.passes, vec![1; 10]);
        assert_eq!(out.evaluations, vec![1; 10]);
        assert!(out.trajectory.is_empty(), "not recorded unless asked");
        let e = max_abs(&out.x, &y);
        assert!(e < 1e-5, "shift {shift}: ended {e:.2e} from the data point");
    }
}

#[test]
fn pass_counting_and_cfg() {
    let sig = action_sigmas(6, 5.0).unwrap();
    let x0 = vec![0.5f32; 5];
    for (w, passes) in [(1.0f32, 1usize), (2.0, 2), (0.0, 2), (3.5, 2)] {
        let mut calls = vec![0usize; 6];
        let out = sample(x0.clone(), &sig, SampleOptions { guidance_scale: w, record: false }, |i, _, x, guided| {
            calls[i] += 1;
            Ok(x.iter().map(|v| if guided { v + 1.0 } else { v - 1.0 }).collect())
        })
        .unwrap();
        assert_eq!(calls, vec![passes; 6], "w = {w}");
        assert_eq!(out.passes, vec![passes; 6]);
    }
    // batched: w = 1 asks for no unguided velocity, w ≠ 1 asks for it in the same call
    for w in [1.0f32, 2.0] {
        let mut asked = vec![];
        let out = sample_batched(x0.clone(), &sig, SampleOptions { guidance_scale: w, record: false }, |_, _, x, want_u| {
            asked.push(want_u);
            Ok(Guided { cond: x.to_vec(), uncond: want_u.then(|| vec![0.0; x.len()]) })
        })
        .unwrap();
        assert_eq!(asked, vec![w != 1.0; 6]);
        assert_eq!(out.passes, vec![1; 6]);
        assert_eq!(out.evaluations, vec![if w == 1.0 { 1 } else { 2 }; 6]);
    }
    // the combination itself
    let c = [1.0f32, -2.0, 3.0];
    let u = [0.5f32, 0.5, -1.0];
    assert_eq!(cfg_combine(&c, &u, 1.0).unwrap(), c.to_vec());
    assert_eq!(cfg_combine(&c, &u, 0.0).unwrap(), u.to_vec());
    assert_eq!(cfg_combine(&c, &u, 2.0).unwrap(), vec![1.5, -4.5, 7.0]);
    assert!(matches!(cfg_combine(&c, &u[..2], 2.0), Err(Error::Shape(_))));
}

#[test]
fn joint_streams_use_their_own_schedules() {
    let act = action_sigmas(5, 5.0).unwrap();
    let vid = FlowMatchConfig::ltx_video().sigmas(5, 2 * 3 * 4).unwrap();
    let streams = vec![
        Stream { name: "video".into(), x: vec![1.0; 6], sigmas: vid.clone() },
        Stream { name: "actions".into(), x: vec![2.0; 3], sigmas: act.clone() },
    ];
    let mut taus = vec![];
    let out = sample_streams(streams, SampleOptions { guidance_scale: 1.5, record: true }, |i, t, xs, guided| {
        if guided {
            taus.push((i, t.to_vec()));
        }
        // frozen first video token: zero velocity keeps it exactly
        let mut v0 = vec![if guided { 1.0 } else { 0.0 }; xs[0].len()];
        v0[0] = 0.0;
        Ok(vec![v0, vec![if guided { -1.0 } else { 1.0 }; xs[1].len()]])
    })
    .unwrap();
    for (i, t) in &taus {
        assert_eq!(t, &vec![vid[*i], act[*i]]);
    }
    assert_eq!(out.x[0][0], 1.0, "a zero velocity leaves a conditioning token untouched");
    // v = u + 1.5 (c − u): video 1.5, actions 1 + 1.5·(−2) = −2; x_N = x_0 + (0 − 1)·v
    assert!((out.x[0][1] - (1.0 - 1.5)).abs() < 1e-6, "{:?}", out.x[0]);
    assert!((out.x[1][0] - (2.0 + 2.0)).abs() < 1e-6, "{:?}", out.x[1]);
    assert_eq!(out.passes, vec![2; 5]);
    assert_eq!(out.trajectory.len(), 6);
    assert_eq!(out.velocity_unguided.len(), 5);
}

#[test]
fn driver_errors_are_errors() {
    let sig = action_sigmas(3, 5.0).unwrap();
    let o = SampleOptions::default();
    let e = sample(vec![0.0; 4], &sig, o, |_, _, _, _| Ok(vec![0.0; 3])).unwrap_err();
    assert!(matches!(e, Error::Shape(_)) && e.to_string().contains("step 0"), "{e}");
    let e = sample(vec![0.0; 4], &sig, o, |i, _, _, _| Ok(vec![if i == 1 { f32::NAN } else { 0.0 }; 4])).unwrap_err();
    assert!(matches!(e, Error::NonFinite(_)) && e.to_string().contains("step 1"), "{e}");
    let e = sample(vec![0.0; 4], &[1.0], o, |_, _, _, _| Ok(vec![0.0; 4])).unwrap_err();
    assert!(matches!(e, Error::Input(_)), "{e}");
    let e = sample(vec![f32::INFINITY; 4], &sig, o, |_, _, _, _| Ok(vec![0.0; 4])).unwrap_err();
    assert!(matches!(e, Error::NonFinite(_)), "{e}");
    let e =
        sample(vec![0.0; 4], &sig, SampleOptions { guidance_scale: f32::NAN, record: false }, |_, _, _, _| Ok(vec![0.0; 4])).unwrap_err();
    assert!(matches!(e, Error::Input(_)), "{e}");
    let e = sample_batched(vec![0.0; 4], &sig, SampleOptions { guidance_scale: 2.0, record: false }, |_, _, x, _| {
        Ok(Guided { cond: x.to_vec(), uncond: None })
    })
    .unwrap_err();
    assert!(e.to_string().contains("unguided"), "{e}");
    let e = sample(vec![0.0; 4], &sig, o, |_, _, _, _| Err(Error::Device("lost".into()))).unwrap_err();
    assert!(matches!(e, Error::Device(_)), "the model's error comes through: {e}");
    let streams = vec![
        Stream { name: "a".into(), x: vec![0.0], sigmas: sig.clone() },
        Stream { name: "b".into(), x: vec![0.0], sigmas: action_sigmas(4, 5.0).unwrap() },
    ];
    let e = sample_streams(streams, o, |_, _, xs, _| Ok(xs.to_vec())).unwrap_err();
    assert!(e.to_string().contains("same steps"), "{e}");
}

#[test]
fn noise_is_reproducible_and_gaussian() {
    let a = Noise::new(42).normal_vec(1000);
    let b = Noise::new(42).normal_vec(1000);
    assert_eq!(a.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), b.iter().map(|x| x.to_bits()).collect::<Vec<_>>());
    assert_ne!(a, Noise::new(43).normal_vec(1000));
    assert_ne!(Noise::stream(42, 0).normal_vec(8), Noise::stream(42, 1).normal_vec(8));
    assert_eq!(Noise::stream(7, 3).normal_vec(8), Noise::stream(7, 3).normal_vec(8));
    // Pinned bits for seed 0: the noise is part of the reproducibility contract (docs/bundle.md).
    let first: Vec<u32> = Noise::new(0).normal_vec(4).iter().map(|x| x.to_bits()).collect();
    assert_eq!(first, PINNED_SEED0, "Noise::new(0) changed: seeded runs are no longer reproducible");
    let n = 400_000;
    let v = Noise::new(1).normal_vec(n);
    let mean = v.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
    let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n as f64;
    let kurt = v.iter().map(|&x| (x as f64 - mean).powi(4)).sum::<f64>() / n as f64 / (var * var);
    let tail = v.iter().filter(|x| x.abs() > 3.0).count() as f64 / n as f64;
    assert!(mean.abs() < 0.006, "mean {mean}");
    assert!((var - 1.0).abs() < 0.01, "var {var}");
    assert!((kurt - 3.0).abs() < 0.05, "kurtosis {kurt}");
    assert!((tail - 0.0027).abs() < 0.0006, "P(|z| > 3) = {tail}");
}

const PINNED_SEED0: [u32; 4] = [3178615149, 3201598484, 3204712894, 3212403149];

#[test]
fn portable_ln_is_accurate() {
    let mut rng = Rng::new(3);
    let mut worst = 0f64;
    for i in 0..200_000 {
        let x = match i % 4 {
            0 => ((rng.next_u64() >> 11) as f64 + 1.0) / (1u64 << 53) as f64,
            1 => f64::from_bits(rng.next_u64() >> 2) + 1e-300,
            2 => 1.0 + (rng.uniform() as f64 - 0.5) * 1e-6,
            _ => f64::from_bits((rng.next_u64() % 0x000f_ffff_ffff_ffff) + 1), // subnormal
        };
        if !(x > 0.0 && x.is_finite()) {
            continue;
        }
        let (a, b) = (portable_ln(x), x.ln());
        let err = if b == 0.0 { a.abs() } else { ((a - b) / b).abs() };
        worst = worst.max(err);
    }
    assert!(worst < 1e-14, "portable ln relative error {worst:e}");
    assert_eq!(portable_ln(1.0), 0.0);
    assert!(portable_ln(0.0).is_nan() && portable_ln(-1.0).is_nan() && portable_ln(f64::INFINITY).is_nan());
}

// ---- the sampler's device kernels -------------------------------------------------

/// The σ tables the kernel cases step through: the action schedule, LTX's resolution-shifted one
/// and a random decreasing table (never all one value).
fn sigma_tables(rng: &mut Rng) -> Vec<(&'static str, Vec<f32>)> {
    let mut random: Vec<f32> = (0..7).map(|_| rng.uniform()).collect();
    random.sort_by(|a, b| b.partial_cmp(a).unwrap());
    random.push(0.0);
    vec![
        ("action N=10 s=5", action_sigmas(10, 5.0).unwrap()),
        ("ltx N=6 704 tokens", FlowMatchConfig::ltx_video().sigmas(6, 704).unwrap()),
        ("random N=7", random),
    ]
}

fn sigma_input(b: &mut GraphBuilder, ins: &mut Tensors, sig: &[f32]) -> Var {
    ins.insert("sigmas".into(), Tensor::new(&[sig.len()], sig.to_vec()).unwrap());
    b.input("sigmas", &[sig.len()], DType::F32)
}

/// The Euler step with the CFG combine fused, every step of each table, on every kernel
/// variant against the CPU reference: the shapes of the device loops (fast-mode actions
/// [1, H, A] with a [2, H, A] velocity, joint mode's future latents [V, N_f, C] with [2V, N_f, C])
/// and sizes off the 256-wide workgroup. Random state and velocities; f32 throughout, so the
/// tolerance is a few ulp (FMA contraction on the device): 1e-6 max-norm relative.
#[test]
fn euler_step_kernel_conforms() {
    let mut rng = Rng::new(17);
    for (tag, sig) in sigma_tables(&mut rng) {
        for &(shape, cfg) in &[(&[1usize, 8, 7][..], false), (&[1, 8, 7], true), (&[2, 12, 16], true), (&[3, 301], false), (&[1, 1], true)]
        {
            let name = format!("euler_step {tag} {shape:?} cfg{cfg}");
            let steps = sig.len() - 1;
            let r = Case::build(&name, 1e-6, WeightStore::new(), |b, ins, rng| {
                let s = sigma_input(b, ins, &sig);
                let x = rand_input(b, ins, rng, "x", shape, 1.0);
                let g = if cfg { 2 } else { 1 };
                let mut vs = shape.to_vec();
                vs[0] *= g;
                let v = rand_input(b, ins, rng, "v", &vs, 2.0);
                let w = cfg.then(|| {
                    ins.insert("w".into(), Tensor::new(&[1], vec![1.0 + 3.0 * rng.uniform()]).unwrap());
                    b.input("w", &[1], DType::F32)
                });
                for step in 0..steps {
                    let y = b.euler_step(x, v, s, w, step).unwrap();
                    b.output(&format!("x{step}"), y);
                }
            })
            .check();
            assert!(!r.is_empty());
        }
    }
}

/// The Euler step reads its velocity in place where it is a slice along axis 1 of a computed
/// value (`backend/wgpu/views.rs`): the action head's rows 1..1+H of [G, 1+H, A] in fast mode,
/// and joint mode's future latents, tokens n0.. of [G·V, N, C]. Scalar kernel where the offset or
/// a run is off 4 (A = 7), vec4 kernel where all are multiples of 4; with and without CFG; every
/// variant against the CPU reference at 1e-6 max-norm relative, as above. The slice runs no
/// dispatch, except where it is also a graph output.
#[test]
fn euler_step_reads_a_sliced_velocity_in_place() {
    let sig = action_sigmas(4, 5.0).unwrap();
    // (x's shape [R, L, C], u's axis-1 length, the slice's start along it, cfg, v also an output)
    let cases: &[([usize; 3], usize, usize, bool, bool)] = &[
        ([1, 8, 7], 9, 1, false, false),
        ([1, 8, 7], 9, 1, true, false),
        ([1, 16, 4], 17, 1, true, false),
        ([2, 8, 16], 12, 4, true, false),
        ([1, 8, 7], 9, 1, true, true),
    ];
    for &(xs, len, start, cfg, v_out) in cases {
        let name = format!("euler_step sliced v {xs:?} from {len} at {start} cfg{cfg} v_out{v_out}");
        let g = if cfg { 2 } else { 1 };
        let us = [g * xs[0], len, xs[2]];
        let case = Case::build(&name, 1e-6, WeightStore::new(), |b, ins, rng| {
            let s = sigma_input(b, ins, &sig);
            let x = rand_input(b, ins, rng, "x", &xs, 1.0);
            let a = rand_input(b, ins, rng, "a", &us, 1.0);
            let c = rand_input(b, ins, rng, "c", &us, 1.0);
            let u = b.add(a, c).unwrap();
            let v = b.slice(u, 1, start, xs[1]).unwrap();
            if v_out {
                b.output("v", v);
            }
            let w = cfg.then(|| {
                ins.insert("w".into(), Tensor::new(&[1], vec![1.0 + 3.0 * rng.uniform()]).unwrap());
                b.input("w", &[1], DType::F32)
            });
            for step in [0, 3] {
                let y = b.euler_step(x, v, s, w, step).unwrap();
                b.output(&format!("x{step}"), y);
            }
        });
        assert!(!case.check().is_empty());
        // The add and two steps; the slice too where it is an output. Without device copies, so
        // that every copy would be a dispatch.
        let gpu = crate::harness::gpu();
        let v = sgwam::backend::wgpu::Variants { copies: false, ..gpu.variants };
        let exec = gpu.with_variants(v).compile_exec(&case.graph, &case.weights).unwrap();
        assert_eq!(exec.stats.dispatches, 3 + usize::from(v_out), "{name}: dispatches");
    }
}

/// The timestep sinusoid from the σ table, every step of each table, on every variant against
/// the CPU reference (f64 cosine / sine of the f32 argument): one row per batch (fast mode's
/// action timestep), and joint mode's per-token layout with a clean conditioning frame at t = 0.
/// Arguments reach 1000 rad; tolerance 1e-6 absolute (the values are in [−1, 1]).
#[test]
fn timestep_sinusoid_kernel_conforms() {
    let mut rng = Rng::new(19);
    for (tag, sig) in sigma_tables(&mut rng) {
        for &(rows, tokens, clean) in &[(1usize, 1usize, 0usize), (2, 1, 0), (2, 12, 6), (3, 5, 5)] {
            let name = format!("timestep_sinusoid {tag} rows{rows} tokens{tokens} clean{clean}");
            Case::build(&name, 1e-6, WeightStore::new(), |b, ins, _| {
                let s = sigma_input(b, ins, &sig);
                let f = sgwam::model::ltx::timestep::sinusoid_freqs_constant(b).unwrap();
                for step in 0..sig.len() - 1 {
                    let y = b.timestep_sinusoid(s, f, step, TIMESTEP_SCALE, [rows, tokens], clean).unwrap();
                    b.output(&format!("t{step}"), y);
                }
            })
            .check();
        }
        // 6 frequencies (h % 4 != 0: the one-pair-an-invocation kernel; 128 takes the 4-pair one).
        let name = format!("timestep_sinusoid {tag} h6");
        Case::build(&name, 1e-6, WeightStore::new(), |b, ins, rng| {
            let s = sigma_input(b, ins, &sig);
            let f = b.constant("f", &[6], (0..6).map(|_| rng.uniform()).collect()).unwrap();
            for step in 0..sig.len() - 1 {
                let y = b.timestep_sinusoid(s, f, step, TIMESTEP_SCALE, [2, 3], 1).unwrap();
                b.output(&format!("t{step}"), y);
            }
        })
        .check();
        // Every step of the table in one op (row b = step first + b), from step 0 and from 1.
        for first in [0, 1] {
            let steps = sig.len() - 1 - first;
            let name = format!("timestep_sinusoid_steps {tag} first{first} steps{steps}");
            Case::build(&name, 1e-6, WeightStore::new(), |b, ins, _| {
                let s = sigma_input(b, ins, &sig);
                let f = sgwam::model::ltx::timestep::sinusoid_freqs_constant(b).unwrap();
                let y = b.timestep_sinusoid_steps(s, f, first, steps, TIMESTEP_SCALE).unwrap();
                b.output("t", y);
                // Row by row, the same values as the single-step op.
                for i in 0..steps {
                    let one = b.timestep_sinusoid(s, f, first + i, TIMESTEP_SCALE, [1, 1], 0).unwrap();
                    b.output(&format!("t{i}"), one);
                }
            })
            .check();
        }
    }
}

/// On the CPU reference the two sampler ops give exactly the host sampler's bits
/// (`cfg_combine` then `euler_step`; `timestep::sinusoid` of τ·1000), so the device loop and the
/// host loop agree exactly there.
#[test]
fn sampler_ops_on_the_cpu_are_the_host_sampler_bit_for_bit() {
    let mut rng = Rng::new(23);
    let sig = action_sigmas(10, 5.0).unwrap();
    let (n, w) = (56usize, 2.5f32);
    let (x0, vc, vu) = (rng.normal_vec(n, 1.0), rng.normal_vec(n, 2.0), rng.normal_vec(n, 2.0));
    let ws = WeightStore::new();
    let mut b = GraphBuilder::new(&ws);
    let s = b.input("sigmas", &[sig.len()], DType::F32);
    let x = b.input("x", &[1, n], DType::F32);
    let v = b.input("v", &[2, n], DType::F32);
    let vg = b.input("vc", &[1, n], DType::F32);
    let wv = b.input("w", &[1], DType::F32);
    let f = sgwam::model::ltx::timestep::sinusoid_freqs_constant(&mut b).unwrap();
    for step in 0..10 {
        let y = b.euler_step(x, v, s, Some(wv), step).unwrap();
        b.output(&format!("x{step}"), y);
        let g = b.euler_step(x, vg, s, None, step).unwrap();
        b.output(&format!("g{step}"), g);
        let t = b.timestep_sinusoid(s, f, step, TIMESTEP_SCALE, [2, 3], 1).unwrap();
        b.output(&format!("t{step}"), t);
    }
    let all = b.timestep_sinusoid_steps(s, f, 0, 10, TIMESTEP_SCALE).unwrap();
    b.output("t_steps", all);
    let g = b.finish();
    let mut ins = Tensors::new();
    ins.insert("sigmas".into(), Tensor::new(&[11], sig.clone()).unwrap());
    ins.insert("x".into(), Tensor::new(&[1, n], x0.clone()).unwrap());
    ins.insert("v".into(), Tensor::new(&[2, n], [vc.clone(), vu.clone()].concat()).unwrap());
    ins.insert("vc".into(), Tensor::new(&[1, n], vc.clone()).unwrap());
    ins.insert("w".into(), Tensor::new(&[1], vec![w]).unwrap());
    let out = CpuBackend.compile(&g, &ws).unwrap().run(&ins).unwrap();
    assert_eq!(sinusoid_freqs().len(), SINUSOID_DIM / 2);
    for step in 0..10 {
        let mut want = x0.clone();
        euler_step(&mut want, &cfg_combine(&vc, &vu, w).unwrap(), sig[step], sig[step + 1]).unwrap();
        assert_eq!(out[&format!("x{step}")].f32().unwrap(), want.as_slice(), "CFG Euler step {step}");
        let mut want = x0.clone();
        euler_step(&mut want, &vc, sig[step], sig[step + 1]).unwrap();
        assert_eq!(out[&format!("g{step}")].f32().unwrap(), want.as_slice(), "guided Euler step {step}");
        let t = sig[step] * TIMESTEP_SCALE;
        let want = sinusoid(&[0.0, t, t, 0.0, t, t]);
        assert_eq!(out[&format!("t{step}")].f32().unwrap(), want.as_slice(), "sinusoid of step {step}");
        assert_eq!(out[&format!("t{step}")].shape, [2, 3, SINUSOID_DIM]);
    }
    // Every step in one op: row i is the host sinusoid of σ[i]·1000.
    let all: Vec<f32> = (0..10).flat_map(|i| sinusoid(&[sig[i] * TIMESTEP_SCALE])).collect();
    assert_eq!(out["t_steps"].f32().unwrap(), all.as_slice(), "sinusoids of all steps");
    assert_eq!(out["t_steps"].shape, [10, 1, SINUSOID_DIM]);
}

/// The builder refuses what the kernels cannot run, naming the node.
#[test]
fn sampler_op_shapes_are_checked() {
    let ws = WeightStore::new();
    let mut b = GraphBuilder::new(&ws);
    let s = b.input("sigmas", &[5], DType::F32);
    let x = b.input("x", &[1, 8, 7], DType::F32);
    let v1 = b.input("v1", &[1, 8, 7], DType::F32);
    let v2 = b.input("v2", &[2, 8, 7], DType::F32);
    let w = b.input("w", &[1], DType::F32);
    let f = b.input("f", &[128], DType::F32);
    assert!(b.euler_step(x, v1, s, None, 3).is_ok());
    let e = b.euler_step(x, v1, s, Some(w), 0).unwrap_err().to_string();
    assert!(e.contains("euler_step") && e.contains("velocity"), "{e}");
    assert!(b.euler_step(x, v2, s, Some(w), 0).is_ok());
    let e = b.euler_step(x, v1, s, None, 4).unwrap_err().to_string();
    assert!(e.contains("σ table"), "{e}");
    let e = b.euler_step(x, v2, s, Some(v1), 0).unwrap_err().to_string();
    assert!(e.contains("guidance scale"), "{e}");
    let e = b.timestep_sinusoid(s, f, 5, 1000.0, [1, 1], 0).unwrap_err().to_string();
    assert!(e.contains("past the σ table"), "{e}");
    let e = b.timestep_sinusoid(s, f, 0, 1000.0, [1, 4], 5).unwrap_err().to_string();
    assert!(e.contains("clean"), "{e}");
    let t = b.timestep_sinusoid(s, f, 4, 1000.0, [2, 3], 1).unwrap();
    assert_eq!(b.shape(t), [2, 3, 256]);
    // Every step at once: the σ table [5] has steps 0..5.
    let all = b.timestep_sinusoid_steps(s, f, 0, 5, 1000.0).unwrap();
    assert_eq!(b.shape(all), [5, 1, 256]);
    let e = b.timestep_sinusoid_steps(s, f, 1, 5, 1000.0).unwrap_err().to_string();
    assert!(e.contains("past the σ table"), "{e}");
    let e = b.timestep_sinusoid_steps(s, f, 0, 0, 1000.0).unwrap_err().to_string();
    assert!(e.contains("past the σ table"), "{e}");
}
