//! Engine behaviour beyond single ops: warm runs create nothing, memory is
//! reused, big weights split across bindings, the debug comparison names the
//! diverging node, and bad input is an error, never a panic.

use crate::harness::*;
use sgwam::backend::cpu::CpuBackend;
use sgwam::backend::{first_divergence, Backend, BackendKind, Executable};
use sgwam::graph::*;
use sgwam::tensor::Tensors;
use sgwam::tensor::{compare, DType, Rng, Tensor};
use sgwam::weights::WeightStore;

fn own_device() -> sgwam::backend::wgpu::WgpuBackend {
    open_gpu()
}

/// A small pre-norm MLP block: the shape of real model code.
fn block(ws: &WeightStore, d: usize, ff: usize) -> Graph {
    let mut b = GraphBuilder::new(ws);
    let x = b.input("x", &[1, 9, d], DType::F32);
    let w = b.weight("norm.weight", &[d]).unwrap();
    let h = b.rms_norm(x, Some(w), d, 1e-6, true).unwrap();
    let g = b.linear(h, "mlp.gate_proj", ff, false).unwrap();
    let u = b.linear(h, "mlp.up_proj", ff, false).unwrap();
    let a = b.glu(g, u, Unary::Silu).unwrap();
    let y = b.linear_res(a, "mlp.down_proj", d, false, Some(x)).unwrap();
    let z = b.unary(y, Unary::GeluTanh);
    b.output("y", y);
    b.output("z", z);
    b.finish()
}

fn block_weights(d: usize, ff: usize) -> WeightStore {
    let mut ws = WeightStore::new();
    let mut rng = Rng::new(11);
    rand_weight(&mut ws, &mut rng, "norm.weight", &[d], DType::F32, 0.3);
    rand_weight(&mut ws, &mut rng, "mlp.gate_proj.weight", &[ff, d], DType::BF16, 0.1);
    rand_weight(&mut ws, &mut rng, "mlp.up_proj.weight", &[ff, d], DType::BF16, 0.1);
    rand_weight(&mut ws, &mut rng, "mlp.down_proj.weight", &[d, ff], DType::BF16, 0.1);
    ws
}

fn x_input(d: usize, seed: u64) -> Tensors {
    let mut rng = Rng::new(seed);
    let mut t = Tensors::new();
    t.insert("x".into(), Tensor::new(&[1, 9, d], rng.normal_vec(9 * d, 1.0)).unwrap());
    t
}

#[test]
fn warm_run_creates_nothing_and_counts_one_submit() {
    let ws = block_weights(64, 160);
    let g = block(&ws, 64, 160);
    // A device of its own: counters are per device and other tests run in parallel.
    let be = &own_device();
    let mut exec = be.compile_exec(&g, &ws).unwrap();
    let before = exec.counters();
    let a = exec.run(&x_input(64, 1)).unwrap();
    let mid = exec.counters();
    let b2 = exec.run(&x_input(64, 2)).unwrap();
    let after = exec.counters();
    let warm = after - mid;
    let first = mid - before;
    eprintln!("first run: {first:?}\nwarm run: {warm:?}\nplan: {:?}", exec.stats);
    assert_eq!(warm.creations(), 0, "a warm run created buffers/pipelines/bind groups: {warm:?}");
    assert_eq!(first.creations(), 0, "compile must create everything up front: {first:?}");
    assert_eq!(warm.submits, 1);
    assert_eq!(warm.dispatches as usize, exec.stats.dispatches);
    assert_eq!(warm.bytes_uploaded, 9 * 64 * 4, "a run uploads only its inputs");
    assert_ne!(a["y"], b2["y"], "different inputs give different outputs");
    // And the results are right.
    let want = CpuBackend.compile(&g, &ws).unwrap().run(&x_input(64, 2)).unwrap();
    assert!(compare(b2["y"].f32().unwrap(), want["y"].f32().unwrap()).max_rel < TOL_16);
}

#[test]
fn memory_plan_reuses_buffers() {
    // A chain of 40 elementwise ops needs a handful of buffers, not 40.
    let ws = WeightStore::new();
    let mut b = GraphBuilder::new(&ws);
    let mut x = b.input("x", &[1000], DType::F32);
    for i in 0..40 {
        x = if i % 2 == 0 { b.unary(x, Unary::Silu) } else { b.affine(x, 0.9, 0.1) };
    }
    b.output("y", x);
    let g = b.finish();
    let plan = sgwam::backend::wgpu::plan::plan(&g);
    assert!(plan.slot_bytes.len() <= 3, "{} slots for a chain", plan.slot_bytes.len());
    let mut exec = gpu().compile_exec(&g, &ws).unwrap();
    exec.poison();
    let mut rng = Rng::new(5);
    let mut ins = Tensors::new();
    ins.insert("x".into(), Tensor::new(&[1000], rng.normal_vec(1000, 1.0)).unwrap());
    let got = exec.run(&ins).unwrap();
    let want = CpuBackend.compile(&g, &ws).unwrap().run(&ins).unwrap();
    assert!(compare(got["y"].f32().unwrap(), want["y"].f32().unwrap()).max_rel < TOL_F32);
}

#[test]
fn weight_over_the_binding_limit_is_split() {
    // 300 MiB of f32 weight: N = 9600 rows × K = 8192 (lavapipe binds 128 MiB).
    let (n, k, m) = (9600usize, 8192usize, 3usize);
    let mut ws = WeightStore::new();
    let mut rng = Rng::new(21);
    let w: Vec<f32> = (0..n * k).map(|_| rng.normal() * 0.01).collect();
    ws.insert_f32("big.weight", &[n, k], w);
    assert!(ws.get("big.weight").unwrap().nbytes() as u64 > gpu().gpu.max_binding(), "test needs a weight over the binding limit");
    let mut b = GraphBuilder::new(&ws);
    let x = b.input("x", &[m, k], DType::F32);
    let y = b.linear(x, "big", n, false).unwrap();
    b.output("y", y);
    let g = b.finish();
    let mut ins = Tensors::new();
    ins.insert("x".into(), Tensor::new(&[m, k], rng.normal_vec(m * k, 1.0)).unwrap());
    let want = CpuBackend.compile(&g, &ws).unwrap().run(&ins).unwrap();
    // The buffer kernels split the weight into binding-sized column chunks; the texture linears
    // (CPU adapters) hold it in textures, which the binding limit does not bound.
    let buffers = gpu().with_variants(sgwam::backend::wgpu::Variants { textures: false, ..gpu().variants });
    for be in [&buffers, gpu()] {
        let mut exec = be.compile_exec(&g, &ws).unwrap();
        if !be.variants.textures {
            assert!(exec.stats.dispatches >= 3, "expected one dispatch per chunk, got {}", exec.stats.dispatches);
        }
        exec.poison();
        let got = exec.run(&ins).unwrap();
        let s = compare(got["y"].f32().unwrap(), want["y"].f32().unwrap());
        eprintln!("300 MiB linear [{}]: {} dispatches, max rel {:.2e}", be.variants.describe(), exec.stats.dispatches, s.max_rel);
        assert!(s.max_rel < TOL_F32, "{s:?}");
    }
}

#[test]
fn debug_mode_names_the_first_diverging_node() {
    let ws = block_weights(32, 48);
    let g = block(&ws, 32, 48);
    let ins = x_input(32, 3);
    // Same backends agree.
    assert!(first_divergence(&CpuBackend, gpu(), &g, &ws, &ins, 1e-3).unwrap().is_none());
    // A backend that differs at one node is caught there: a store whose down_proj differs.
    let mut ws2 = ws.clone();
    let mut rng = Rng::new(99);
    rand_weight(&mut ws2, &mut rng, "mlp.down_proj.weight", &[32, 48], DType::BF16, 0.1);
    struct Skewed<'a>(&'a WeightStore);
    impl Backend for Skewed<'_> {
        fn kind(&self) -> BackendKind {
            BackendKind::Cpu
        }
        fn name(&self) -> String {
            "cpu with other down_proj".into()
        }
        fn compile(&self, g: &Graph, _: &WeightStore) -> sgwam::Result<Box<dyn Executable>> {
            CpuBackend.compile(g, self.0)
        }
    }
    let d = first_divergence(&Skewed(&ws2), gpu(), &g, &ws, &ins, 1e-3).unwrap().expect("diverges");
    assert_eq!(d.op, "linear");
    assert!(d.name.contains("linear"), "{d:?}");
    assert_eq!(g.nodes[g.nodes[d.node].inputs[1]].name, "mlp.down_proj.weight", "{d:?}");
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let ws = block_weights(16, 24);
    let g = block(&ws, 16, 24);
    let backends: Vec<Box<dyn Backend>> = vec![Box::new(CpuBackend), Box::new(gpu().clone())];
    for be in &backends {
        let mut exec = be.compile(&g, &ws).unwrap();
        let mut bad = Tensors::new();
        bad.insert("x".into(), Tensor::new(&[1, 8, 16], vec![0.5; 128]).unwrap());
        let e = exec.run(&bad).unwrap_err().to_string();
        assert!(e.contains("input x") && e.contains("[1, 8, 16]"), "{e}");
        let mut nan = x_input(16, 1);
        if let sgwam::tensor::Data::F32(v) = &mut nan.get_mut("x").unwrap().data {
            v[7] = f32::NAN;
        }
        let e = exec.run(&nan).unwrap_err().to_string();
        assert!(e.contains("NaN") && e.contains("index 7"), "{e}");
        let e = exec.run(&Tensors::new()).unwrap_err().to_string();
        assert!(e.contains("missing input x"), "{e}");
        // The executable still works after errors.
        assert!(exec.run(&x_input(16, 2)).is_ok());
    }
    // Building against a store that lacks a tensor, or has it in the wrong shape.
    let mut ws2 = WeightStore::new();
    let mut rng = Rng::new(1);
    rand_weight(&mut ws2, &mut rng, "mlp.gate_proj.weight", &[24, 15], DType::F32, 0.1);
    let mut b = GraphBuilder::new(&ws2);
    let x = b.input("x", &[1, 16], DType::F32);
    let e = b.linear(x, "mlp.gate_proj", 24, false).unwrap_err().to_string();
    assert!(e.contains("mlp.gate_proj.weight") && e.contains("[24, 15]") && e.contains("[24, 16]"), "{e}");
    let e = b.linear(x, "mlp.up_proj", 24, false).unwrap_err().to_string();
    assert!(e.contains("missing tensor mlp.up_proj.weight"), "{e}");
}

#[test]
fn out_of_range_ids_and_oversize_activations_are_errors() {
    let mut ws = WeightStore::new();
    let mut rng = Rng::new(2);
    rand_weight(&mut ws, &mut rng, "emb", &[10, 4], DType::BF16, 1.0);
    let mut b = GraphBuilder::new(&ws);
    let t = b.weight_packed("emb", &[10, 4]).unwrap();
    let i = b.input("ids", &[3], DType::I32);
    let y = b.gather(t, i).unwrap();
    b.output("y", y);
    let g = b.finish();
    let mut ins = Tensors::new();
    ins.insert("ids".into(), Tensor::new_i32(&[3], vec![1, 10, 2]).unwrap());
    for be in [Box::new(CpuBackend) as Box<dyn Backend>, Box::new(gpu().clone())] {
        let e = be.compile(&g, &ws).unwrap().run(&ins).unwrap_err().to_string();
        assert!(e.contains("id 10") && e.contains("10 rows"), "{e}");
    }
    // An activation larger than one storage binding is refused at compile time, naming the node.
    let limit = gpu().gpu.max_binding() as usize;
    let n = limit / 4 + 1024;
    let ws = WeightStore::new();
    let mut b = GraphBuilder::new(&ws);
    let x = b.input("huge", &[n], DType::F32);
    let y = b.unary(x, Unary::Relu);
    b.output("y", y);
    let e = gpu().compile_exec(&b.finish(), &ws).err().expect("must refuse").to_string();
    assert!(e.contains("binding limit") && e.contains("huge"), "{e}");
}

#[test]
fn device_outputs_feed_another_graph_without_transfer() {
    // Graph A makes a K/V-like tensor and keeps it on the device; graph B reads
    // it in place every step: the step uploads only its own small input.
    let ws = WeightStore::new();
    let mut a = GraphBuilder::new(&ws);
    let bld;
    let x = a.input("x", &[1, 20, 32], DType::F32);
    let kv = a.unary(x, Unary::Silu);
    a.output("kv", kv);
    let ga = a.finish();
    {
        let mut b = GraphBuilder::new(&ws);
        let q = b.input("q", &[1, 3, 32], DType::F32);
        let k = b.input("kv", &[1, 20, 32], DType::F32);
        let cfg =
            AttnCfg { n_heads: 2, n_kv_heads: 2, head_dim: 16, scale: 0.25, causal: false, mask: MaskKind::None, two_segments: false };
        let o = b.attention(q, k, k, None, None, cfg).unwrap();
        b.output("o", o);
        bld = Some(b.finish());
    }
    let gb = bld.unwrap();
    let be = &own_device();
    let opts_a = sgwam::backend::wgpu::CompileOptions { device_outputs: vec!["kv".into()], ..Default::default() };
    let mut ea = be.compile_with(&ga, &ws, &opts_a).unwrap();
    let mut rng = Rng::new(8);
    let mut ins = Tensors::new();
    ins.insert("x".into(), Tensor::new(&[1, 20, 32], rng.normal_vec(640, 1.0)).unwrap());
    assert!(ea.run(&ins).unwrap().is_empty(), "device outputs are not read back");
    let opts_b =
        sgwam::backend::wgpu::CompileOptions { bound_inputs: vec![("kv".into(), ea.output_buffer("kv").unwrap())], ..Default::default() };
    let mut eb = be.compile_with(&gb, &ws, &opts_b).unwrap();
    let mut qin = Tensors::new();
    qin.insert("q".into(), Tensor::new(&[1, 3, 32], rng.normal_vec(96, 1.0)).unwrap());
    let c0 = eb.counters();
    let got = eb.run(&qin).unwrap();
    let d = eb.counters() - c0;
    assert_eq!(d.bytes_uploaded, 96 * 4, "only q is uploaded per step");
    // Reference: both graphs on the CPU with the K/V passed through the host.
    let kvh = CpuBackend.compile(&ga, &ws).unwrap().run(&ins).unwrap();
    let mut all = qin.clone();
    all.insert("kv".into(), kvh["kv"].clone());
    let want = CpuBackend.compile(&gb, &ws).unwrap().run(&all).unwrap();
    assert!(compare(got["o"].f32().unwrap(), want["o"].f32().unwrap()).max_rel < TOL_F32);
}

#[test]
fn profiled_run_times_every_dispatch_and_changes_no_output() {
    let ws = block_weights(64, 160);
    let g = block(&ws, 64, 160);
    let be = &own_device();
    let profile = sgwam::backend::KernelProfile::default();
    let mut exec = be.compile_exec(&g, &ws).unwrap();
    if !be.profile_kernels(Some(profile.clone())) {
        // Without TIMESTAMP_QUERY the profile is refused: runs stay one submission, untimed.
        let before = exec.counters();
        exec.run(&x_input(64, 3)).unwrap();
        assert_eq!((exec.counters() - before).submits, 1);
        assert!(profile.take().is_empty());
        return;
    }
    be.profile_kernels(None);
    let plain = exec.run(&x_input(64, 3)).unwrap();
    be.profile_kernels(Some(profile.clone()));
    profile.set_section("block");
    let before = exec.counters();
    let profiled = exec.run(&x_input(64, 3)).unwrap();
    let used = exec.counters() - before;
    be.profile_kernels(None);
    let rows = profile.take();
    eprintln!("{}", sgwam::backend::profile::format_profile(&rows, 1));
    for name in ["y", "z"] {
        assert_eq!(plain[name], profiled[name], "profiling changed output {name}");
    }
    let timed: u64 = rows.iter().map(|r| r.dispatches).sum();
    assert_eq!(timed as usize, exec.stats.dispatches, "every dispatch is timed once");
    assert_eq!(used.dispatches, timed);
    assert!(rows.iter().all(|r| r.section == "block"));
    assert!(rows.iter().any(|r| r.op == "linear") && rows.iter().any(|r| r.op == "rms_norm"), "rows name their ops: {rows:?}");
    assert!(rows.iter().map(|r| r.ns).sum::<u64>() > 0, "the timestamps measured something");
    // Off again: the next run is one submission.
    let before = exec.counters();
    exec.run(&x_input(64, 4)).unwrap();
    assert_eq!((exec.counters() - before).submits, 1);
}
