//! SG-WAM world-action model: the wam_tiny golden (guided and unguided; joint graph, fast
//! video-KV graph, fast action step), the sampler_tiny golden (fast mode, N = 4, CFG w = 2),
//! fast-vs-joint equality on multi-view inputs, and the `sgwam-2b` graphs built shape-only.

use std::path::Path;

use sgwam::backend::cpu::CpuBackend;
use sgwam::backend::Backend;
use sgwam::graph::GraphBuilder;
use sgwam::model::ltx::VideoGrid;
use sgwam::model::wam::{self, joint, names, KvCache, VideoInputs, WamConfig, WamSpec};
use sgwam::tensor::Tensors;
use sgwam::tensor::{compare, Rng, Tensor};
use sgwam::verify;
use sgwam::weights::WeightStore;

const WAM: &str = "kernels_tests/golden/sgwam/wam_tiny";
const SAMPLER: &str = "kernels_tests/golden/sgwam/sampler_tiny";

fn check_wam(be: &dyn Backend, tol: f64) {
    let r = verify::verify("sgwam_wam", Path::new(WAM), &Path::new(WAM).join("golden.safetensors"), be, Some(tol)).unwrap();
    r.print();
    // Per pass: 2 joint outputs, 2 × 2 layers of K/V, 1 fast action step; then the policy's
    // joint step graph over the context K/V graph: 2 outputs × [guided; unguided].
    assert_eq!(r.rows.len(), 2 * (2 + 4 + 1) + 4);
    assert!(r.passed(), "wam_tiny on {}: max rel {:.3e} > {tol:.0e}", be.name(), r.max_rel());
}

#[test]
fn wam_tiny_cpu() {
    check_wam(&CpuBackend, 1e-4);
}

#[test]
fn wam_tiny_wgpu() {
    check_wam(crate::harness::gpu(), 1e-3);
}

#[test]
fn wam_tiny_wgpu_gpu_tiling() {
    check_wam(&crate::harness::gpu_tiling(), 1e-3);
}

fn check_sampler(be: &dyn Backend, tol: f64) {
    let r = verify::verify("sgwam_wam", Path::new(SAMPLER), &Path::new(SAMPLER).join("golden.safetensors"), be, Some(tol)).unwrap();
    r.print();
    assert_eq!(r.rows.len(), 6);
    assert!(r.passed(), "sampler_tiny on {}: max rel {:.3e} > {tol:.0e}", be.name(), r.max_rel());
}

// The golden's README suggests 2e-3; with torch's rope arithmetic reproduced the whole
// 4-step trajectory lands at ~6e-7 (velocities 2.5e-6), so the usual bounds hold.
#[test]
fn sampler_tiny_cpu() {
    check_sampler(&CpuBackend, 1e-4);
}

#[test]
fn sampler_tiny_wgpu() {
    check_sampler(crate::harness::gpu(), 1e-3);
}

#[test]
fn sampler_tiny_wgpu_gpu_tiling() {
    check_sampler(&crate::harness::gpu_tiling(), 1e-3);
}

fn rand(rng: &mut Rng, shape: &[usize], std: f32) -> Tensor {
    Tensor::new(shape, rng.normal_vec(shape.iter().product(), std)).unwrap()
}

/// Two views of an odd 1×3×5 grid, per-token timesteps, 7 text tokens with 2 padded, 11
/// guidance tokens: the fast path (video-KV graph, then an action step on the cache) equals the
/// joint graph's action output, and the batch-2 CFG step equals two batch-1 steps.
fn fast_equals_joint(be: &dyn Backend, tol: f64) {
    let (cfg, w) = wam::load_bundle(Path::new(WAM)).unwrap();
    let mut rng = Rng::new(0x5eed);
    let spec = WamSpec { views: 2, grid: VideoGrid::new(1, 3, 5), text_len: 7, guidance_tokens: Some(11), per_token_timestep: true };
    let t = &cfg.transformer;
    let a = &cfg.action_expert;
    let n = spec.tokens();
    let mut mask = vec![1.0; 7];
    mask[5] = 0.0;
    mask[6] = 0.0;
    let vin = VideoInputs {
        latents: rand(&mut rng, &[2, n, t.in_channels], 1.0),
        timestep: (0..2 * n).map(|i| if i % 3 == 0 { 0.0 } else { 420.0 }).collect(),
        text_embeds: rand(&mut rng, &[1, 7, t.caption_channels], 1.0),
        text_mask: mask,
        guidance: Some(rand(&mut rng, &[1, 11, cfg.dim()], 1.0)),
    };
    let state = rand(&mut rng, &[1, a.state_dim], 1.0);
    let acts = rand(&mut rng, &[1, a.action_horizon, a.action_dim], 1.0);
    let run = |g: &sgwam::graph::Graph, ins: &Tensors| be.compile(g, &w).unwrap().run(ins).unwrap();
    let mut joint_in = wam::video_inputs(&spec, &vin).unwrap();
    joint_in.extend(wam::action_inputs(&state, &acts, &[275.0]).unwrap());
    let jo = run(&wam::build_joint_graph(&cfg, &w, &spec, true).unwrap(), &joint_in);
    let mut kv = run(&wam::build_video_kv_graph(&cfg, &w, &spec).unwrap(), &wam::video_inputs(&spec, &vin).unwrap());
    let cache = KvCache::from_outputs(&mut kv, t.num_layers).unwrap();
    for i in 0..t.num_layers {
        assert_eq!(cache.k[i].shape, [1, 2 * n, cfg.dim()]);
        let s = compare(cache.k[i].f32().unwrap(), jo[&names::video_k(i)].f32().unwrap());
        assert!(s.max_rel <= 1e-6, "layer {i} K: fast {:.3e} vs joint", s.max_rel);
    }
    let mut step_in = wam::action_inputs(&state, &acts, &[275.0]).unwrap();
    cache.insert_into(&mut step_in);
    let fast = run(&wam::build_action_step_graph(&cfg, &w, &spec, 1).unwrap(), &step_in);
    let s = compare(fast[names::ACTION_VELOCITY].f32().unwrap(), jo[names::ACTION_VELOCITY].f32().unwrap());
    eprintln!("{}: fast step vs joint action output: max rel {:.3e}", be.name(), s.max_rel);
    assert!(s.max_rel <= tol, "fast step vs joint: {:.3e} > {tol:.0e}", s.max_rel);
    // Unguided cache, then the CFG batch [guided; unguided] in one step graph.
    let uspec = WamSpec { guidance_tokens: None, ..spec.clone() };
    let uvin = VideoInputs { guidance: None, ..vin.clone() };
    let mut kvu = run(&wam::build_video_kv_graph(&cfg, &w, &uspec).unwrap(), &wam::video_inputs(&uspec, &uvin).unwrap());
    let ucache = KvCache::from_outputs(&mut kvu, t.num_layers).unwrap();
    // Layer 0 K/V do not see the guidance (it enters after attn1); layer 1 does.
    assert_eq!(ucache.k[0], cache.k[0]);
    assert!(compare(ucache.k[1].f32().unwrap(), cache.k[1].f32().unwrap()).max_rel > 1e-3);
    let mut uin = wam::action_inputs(&state, &acts, &[275.0]).unwrap();
    ucache.insert_into(&mut uin);
    let slow_u = run(&wam::build_action_step_graph(&cfg, &w, &uspec, 1).unwrap(), &uin);
    let both = KvCache::stack(&[&cache, &ucache]).unwrap();
    let two = |t: &Tensor| {
        let mut s = t.shape.clone();
        s[0] = 2;
        Tensor::new(&s, t.f32().unwrap().repeat(2)).unwrap()
    };
    let mut bin = wam::action_inputs(&two(&state), &two(&acts), &[275.0, 275.0]).unwrap();
    both.insert_into(&mut bin);
    let b2 = run(&wam::build_action_step_graph(&cfg, &w, &spec, 2).unwrap(), &bin);
    let v = b2[names::ACTION_VELOCITY].f32().unwrap();
    let half = v.len() / 2;
    let sc = compare(&v[..half], fast[names::ACTION_VELOCITY].f32().unwrap());
    let su = compare(&v[half..], slow_u[names::ACTION_VELOCITY].f32().unwrap());
    assert!(sc.max_rel <= tol && su.max_rel <= tol, "batch-2 CFG step: guided {:.3e}, unguided {:.3e}", sc.max_rel, su.max_rel);
}

#[test]
fn fast_step_equals_joint_cpu() {
    fast_equals_joint(&CpuBackend, 1e-5);
}

#[test]
fn fast_step_equals_joint_wgpu() {
    fast_equals_joint(crate::harness::gpu(), 1e-4);
}

#[test]
fn wam_config_errors_name_the_field() {
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(format!("{WAM}/config.json")).unwrap()).unwrap();
    let mut bad = v.clone();
    bad["action_expert"]["num_layers"] = 3.into();
    assert!(WamConfig::from_json(&bad, "c").unwrap_err().to_string().contains("num_layers"));
    let mut bad = v.clone();
    bad["sampler"]["mode"] = "slow".into();
    assert!(WamConfig::from_json(&bad, "c").unwrap_err().to_string().contains("sampler.mode"));
    let mut bad = v;
    bad["guidance_branch"] = false.into();
    let cfg = WamConfig::from_json(&bad, "c").unwrap();
    let spec = WamSpec { views: 1, grid: VideoGrid::new(1, 2, 2), text_len: 3, guidance_tokens: Some(4), per_token_timestep: false };
    let ws = WeightStore::new();
    let mut b = GraphBuilder::recording(&ws);
    assert!(joint::build_video_kv_into(&mut b, &cfg, &spec).unwrap_err().to_string().contains("guidance_branch"));
}

/// `sgwam-2b` (28 × 2048 video + guidance, 28 × 1024 action, H × A = 36 × 7): every graph
/// builds shape-only (no weights, nothing run) with the shapes of SPEC §6–7, and the
/// parameters the graphs ask for add up to docs/sgwam_heads.md §1's counts.
#[test]
fn sgwam_2b_graphs_build_shape_only() {
    let cfg = WamConfig::sgwam_2b();
    let (d, da, l) = (2048usize, 1024usize, 28usize);
    // Two views of 256 × 256 → 8 × 8 latents; joint mode: conditioning + 1 future latent frame.
    let fast =
        WamSpec { views: 2, grid: VideoGrid::new(1, 8, 8), text_len: 128, guidance_tokens: Some(2 * 4 * 256), per_token_timestep: false };
    let jspec = WamSpec { grid: VideoGrid::new(2, 8, 8), per_token_timestep: true, ..fast.clone() };
    let ws = WeightStore::new();
    let shape_of = |g: &sgwam::graph::Graph, name: &str| g.nodes[g.outputs.iter().find(|(n, _)| n == name).unwrap().1].shape.clone();
    let input_of = |g: &sgwam::graph::Graph, name: &str| g.inputs().find(|(n, _)| *n == name).map(|(_, n)| n.shape.clone()).unwrap();

    let mut b = GraphBuilder::recording(&ws);
    joint::build_video_kv_into(&mut b, &cfg, &fast).unwrap();
    let kv_weights: Vec<(String, Vec<usize>)> = b.recorded().to_vec();
    let g = b.finish();
    assert_eq!(g.outputs.len(), 2 * l);
    assert_eq!(shape_of(&g, "video_k.27"), [1, 128, d]);
    assert_eq!(shape_of(&g, "video_v.0"), [1, 128, d]);
    assert_eq!(input_of(&g, names::VIDEO_LATENTS), [2, 64, 128]);
    assert_eq!(input_of(&g, names::TEXT_EMBEDS), [1, 128, 4096]);
    assert_eq!(input_of(&g, names::GUIDANCE), [1, 2048, d]);
    // The last block's post-attention half is not built: no ff / attn2 / attn_guid of block 27.
    assert!(!kv_weights.iter().any(|(n, _)| n.starts_with("transformer_blocks.27.ff") || n.starts_with("transformer_blocks.27.attn2")));
    assert!(!kv_weights.iter().any(|(n, _)| n == "proj_out.weight"));

    let mut b = GraphBuilder::recording(&ws);
    joint::build_action_step_into(&mut b, &cfg, &fast, 2).unwrap();
    let g = b.finish();
    assert_eq!(shape_of(&g, names::ACTION_VELOCITY), [2, 36, 7]);
    assert_eq!(input_of(&g, "video_k.13"), [2, 128, d]);
    assert_eq!(input_of(&g, names::ACTIONS), [2, 36, 7]);
    assert_eq!(input_of(&g, names::STATE), [2, 8]);

    let mut b = GraphBuilder::recording(&ws);
    joint::build_joint_into(&mut b, &cfg, &jspec, false).unwrap();
    let all: Vec<(String, Vec<usize>)> = b.recorded().to_vec();
    let g = b.finish();
    assert_eq!(shape_of(&g, names::VIDEO_SAMPLE), [2, 128, 128]);
    assert_eq!(shape_of(&g, names::ACTION_VELOCITY), [1, 36, 7]);
    assert_eq!(input_of(&g, names::VIDEO_TIMESTEP_PROJ), [2, 128, 256]);
    // The action q/k/v map D_a → D (same heads as the video expert), to_out D → D_a.
    let find = |n: &str| all.iter().find(|(m, _)| m == n).map(|(_, s)| s.clone()).unwrap();
    assert_eq!(find("action_expert.transformer_blocks.5.attn1.to_k.weight"), [d, da]);
    assert_eq!(find("action_expert.transformer_blocks.5.attn1.to_out.0.weight"), [da, d]);
    assert_eq!(find("transformer_blocks.27.attn_guid.to_v.weight"), [d, d]);
    let count = |pred: &dyn Fn(&str) -> bool| all.iter().filter(|(n, _)| pred(n)).map(|(_, s)| s.iter().product::<usize>()).sum::<usize>();
    let guid = count(&|n| n.contains(".attn_guid."));
    assert_eq!(guid, l * (4 * d * d + 6 * d)); // 470.1 M
    let act = count(&|n| n.starts_with("action_expert."));
    let (s, a, m) = (8, 7, 4);
    let per_block = 6 * da + 3 * (d * da + d) + 2 * d + (da * d + da) + (m * da * da + m * da) + (da * m * da + da);
    let expect =
        (da * s + da) + (da * a + da) + (256 * da + da + da * da + da + 6 * da * da + 6 * da) + l * per_block + 2 * da + (a * da + a);
    assert_eq!(act, expect);
    assert!((act as f64 / 1e6 - 478.0).abs() < 0.1, "action expert {act} params");
    let video = count(&|n| !n.starts_with("action_expert.") && !n.contains(".attn_guid."));
    eprintln!(
        "sgwam-2b: video {:.1} M, guidance {:.1} M, action {:.1} M; joint graph {} nodes",
        video as f64 / 1e6,
        guid as f64 / 1e6,
        act as f64 / 1e6,
        g.nodes.len()
    );
}

/// The device loops' hoisted output-head add (`output_head_of_step`): one table add for all
/// steps of a chunk, and each step's head output equals `output_head` on that step's row of the
/// embedded timesteps, bit for bit (CPU reference), for a batch of 2 (CFG) tokens too.
#[test]
fn output_head_of_step_adds_the_table_once_and_equals_the_per_step_head() {
    use sgwam::graph::Op;
    use sgwam::model::ltx::transformer::{output_head, output_head_of_step};
    use sgwam::tensor::DType;
    let (steps, t, d, out) = (3, 5, 8, 7);
    let mut rng = Rng::new(8);
    let mut draw = |len: usize| (0..len).map(|_| rng.normal()).collect::<Vec<f32>>();
    let mut ws = WeightStore::new();
    ws.insert_f32("table", &[2, d], draw(2 * d));
    ws.insert_f32("proj.weight", &[out, d], draw(out * d));
    ws.insert_f32("proj.bias", &[out], draw(out));
    let (e, x) = (draw(steps * d), draw(2 * t * d));
    let mut b = GraphBuilder::new(&ws);
    let ev = b.input("e", &[steps, 1, d], DType::F32);
    let xv = b.input("x", &[2, t, d], DType::F32);
    for step in 0..steps {
        let hoisted = output_head_of_step(&mut b, "table", ev, step, xv, "proj", out).unwrap();
        let row = b.slice(ev, 0, step, 1).unwrap();
        let plain = output_head(&mut b, "table", row, xv, "proj", out).unwrap();
        assert_eq!(b.shape(hoisted), [2, t, out]);
        assert_eq!(b.shape(hoisted), b.shape(plain));
        b.output(&format!("hoisted.{step}"), hoisted);
        b.output(&format!("plain.{step}"), plain);
    }
    assert!(output_head_of_step(&mut b, "table", ev, steps, xv, "proj", out).is_err(), "a step past the table is an error");
    let g = b.finish();
    let adds = g.nodes.iter().filter(|n| matches!(n.op, Op::Binary(_))).count();
    assert_eq!(adds, 1 + steps, "one add for the hoisted heads of all steps, one per step for the plain ones");
    let mut inputs = Tensors::new();
    inputs.insert("e".into(), Tensor::new(&[steps, 1, d], e).unwrap());
    inputs.insert("x".into(), Tensor::new(&[2, t, d], x).unwrap());
    let res = CpuBackend.compile(&g, &ws).unwrap().run(&inputs).unwrap();
    for step in 0..steps {
        let (h, p) = (res[&format!("hoisted.{step}")].f32().unwrap(), res[&format!("plain.{step}")].f32().unwrap());
        assert!(h.iter().all(|v| v.is_finite()), "step {step}: non-finite head output");
        assert_eq!(h, p, "step {step}");
    }
}

/// The device loops' hoisted AdaLN add (`ada_values_of_step`): one table add for all steps of a
/// chunk, and each step's rows equal those of `ada_values` on that step's row, bit for bit (CPU
/// reference).
#[test]
fn ada_values_of_step_adds_the_table_once_and_equals_the_per_step_rows() {
    use sgwam::graph::Op;
    use sgwam::model::ltx::timestep::{ada_values, ada_values_of_step};
    use sgwam::tensor::DType;
    let (steps, n, d) = (3, 6, 4);
    let mut rng = Rng::new(7);
    let mut draw = |len: usize| (0..len).map(|_| rng.normal()).collect::<Vec<f32>>();
    let mut ws = WeightStore::new();
    ws.insert_f32("table", &[n, d], draw(n * d));
    let temb: Vec<f32> = draw(steps * n * d);
    let mut b = GraphBuilder::new(&ws);
    let t = b.input("temb", &[steps, 1, n * d], DType::F32);
    for step in 0..steps {
        let hoisted = ada_values_of_step(&mut b, "table", t, step, n, d).unwrap();
        let row = b.slice(t, 0, step, 1).unwrap();
        let plain = ada_values(&mut b, "table", row, n, d).unwrap();
        for (j, (h, p)) in hoisted.into_iter().zip(plain).enumerate() {
            assert_eq!(b.shape(h), b.shape(p));
            b.output(&format!("hoisted.{step}.{j}"), h);
            b.output(&format!("plain.{step}.{j}"), p);
        }
    }
    assert!(ada_values_of_step(&mut b, "table", t, steps, n, d).is_err(), "a step past the table is an error");
    let g = b.finish();
    // One add for the hoisted rows of all steps, one per step for the plain ones.
    let adds = g.nodes.iter().filter(|n| matches!(n.op, Op::Binary(_))).count();
    assert_eq!(adds, 1 + steps);
    let mut inputs = Tensors::new();
    inputs.insert("temb".into(), Tensor::new(&[steps, 1, n * d], temb).unwrap());
    let out = CpuBackend.compile(&g, &ws).unwrap().run(&inputs).unwrap();
    for step in 0..steps {
        for j in 0..n {
            let (h, p) = (&out[&format!("hoisted.{step}.{j}")], &out[&format!("plain.{step}.{j}")]);
            assert_eq!(h.f32().unwrap(), p.f32().unwrap(), "step {step} row {j}");
        }
    }
}
