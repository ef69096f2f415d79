//! The conformance harness (after ggml's test-backend-ops): a case builds a
//! small graph with fresh random inputs; it runs on the CPU reference and on
//! the wgpu device under every kernel variant the device supports, with
//! activations poisoned with NaN first; the max-norm relative error must stay
//! under the tolerance written next to the case.

use std::sync::OnceLock;

use sgwam::backend::cpu::CpuBackend;
use sgwam::backend::wgpu::{Variants, WgpuBackend};
use sgwam::backend::Backend;
use sgwam::graph::{Graph, GraphBuilder};
use sgwam::tensor::Tensors;
use sgwam::tensor::{compare, DType, ErrorStats, Rng, Tensor};
use sgwam::weights::WeightStore;

/// Tolerances (max |a − b| / max |b| against the f64-accumulating CPU reference).
pub const TOL_F32: f64 = 1e-4;
/// 16-bit weights: both backends read the same rounded values, so only
/// accumulation order differs; the bound is 1e-2, we hold 1e-3.
pub const TOL_16: f64 = 1e-3;

/// What to do when no adapter opens: the one line every wgpu test fails with.
const NO_ADAPTER_FIX: &str = "run `bash .ci/run` (it installs Mesa's lavapipe where no Vulkan driver is present: \
                              apt-get install mesa-vulkan-drivers libvulkan1), or name an adapter with SGWAM_DEVICE";

/// A device of its own (the first adapter, as `sgwam run` picks it). No adapter is a failure
/// with the fix named, never a skip.
pub fn open_gpu() -> WgpuBackend {
    WgpuBackend::open(None).unwrap_or_else(|e| panic!("this test needs a wgpu adapter ({e}); {NO_ADAPTER_FIX}"))
}

/// The device every test shares (see `open_gpu`).
pub fn gpu() -> &'static WgpuBackend {
    static G: OnceLock<WgpuBackend> = OnceLock::new();
    G.get_or_init(open_gpu)
}

/// The shared device with the GPU tiling (shared-memory tiles, the modulates folded into their
/// linears), whatever the adapter picks for itself: the model goldens that run on the default
/// variants alone run on these too, so that what a GPU runs is held to the goldens on lavapipe.
pub fn gpu_tiling() -> WgpuBackend {
    let g = gpu();
    g.with_variants(Variants { tiling: sgwam::backend::wgpu::Tiling::Gpu, ..g.variants })
}

/// A CPU adapter (lavapipe), whatever adapter `gpu()` is: the CPU-adapter kernels (register
/// tiling, subgroups of 8, texture linears) and llvmpipe's loop budget are tested on one even on
/// a machine whose first adapter is a real GPU. None is a failure naming the fix.
pub fn cpu_adapter() -> &'static WgpuBackend {
    static G: OnceLock<WgpuBackend> = OnceLock::new();
    G.get_or_init(open_cpu_adapter)
}

/// A device of its own on the CPU adapter (see `cpu_adapter`), for a test whose kernel profile
/// must hold its own dispatches alone. None is a failure naming the fix.
pub fn open_cpu_adapter() -> WgpuBackend {
    let list = sgwam::backend::wgpu::device::list_adapters();
    let Some(a) = list.iter().find(|a| a.device_type == wgpu::DeviceType::Cpu) else {
        let names: Vec<_> = list.iter().map(|a| format!("{} ({:?})", a.name, a.device_type)).collect();
        panic!("this test needs a CPU adapter (lavapipe); adapters here: [{}]; {NO_ADAPTER_FIX}", names.join(", "));
    };
    WgpuBackend::open(Some(&a.index.to_string())).unwrap_or_else(|e| panic!("opening CPU adapter {}: {e}; {NO_ADAPTER_FIX}", a.name))
}

/// Asserts that every output in `want` (the CPU reference's) is matched by `got` within the
/// case's tolerance and finite; `what` names the run (adapter, variant) in the failure.
pub fn assert_outputs(case: &Case, what: &str, got: &Tensors, want: &Tensors) {
    for (k, w) in want {
        let s = compare(got[k].f32().unwrap(), w.f32().unwrap());
        assert!(!s.non_finite && s.max_rel <= case.tol, "{} [{what}] {k}: max rel {:.3e} > {:.1e}", case.name, s.max_rel, case.tol);
    }
}

/// The kernel variants every case runs under: all the device supports. With
/// `SGWAM_TEST_VARIANTS=cpu-subgroups`, only the CPU tiling with subgroups, the variants whose
/// kernels are written per subgroup width (texture linears, attention, delta rule, subgroup
/// norms): `.ci/run`'s second pass at 512-bit llvmpipe vectors checks those again without
/// compiling the width-independent ones a second time. Any other value is an error.
pub fn variants() -> Vec<Variants> {
    use sgwam::backend::wgpu::Tiling;
    let all = Variants::all_supported(gpu().gpu.features);
    match std::env::var("SGWAM_TEST_VARIANTS").as_deref() {
        Err(_) | Ok("all") => all,
        Ok("cpu-subgroups") => all.into_iter().filter(|v| v.tiling == Tiling::Cpu && v.subgroups).collect(),
        Ok(other) => panic!("SGWAM_TEST_VARIANTS={other:?}: expected `all` or `cpu-subgroups`"),
    }
}

/// Runs `case` on a CPU adapter (lavapipe) with the variants it picks for itself (lavapipe's:
/// the Cpu tiling with subgroups and textures), checks it against the CPU reference, and returns
/// those variants, the adapter's subgroup size for the broadcast kernels
/// (`AdapterSummary::broadcast_lanes`: 8, or 16 with `LP_NATIVE_VECTOR_WIDTH=512`; None where
/// the variants have no such subgroups) and the kernel entries the run dispatched, from a kernel
/// profile (one row per section, op and entry, with its dispatches). The device is this
/// function's own (a profile on the shared one would also collect other tests' dispatches), one
/// run at a time.
pub fn cpu_adapter_kernels(case: &Case) -> (Variants, Option<u32>, Vec<sgwam::backend::KernelTime>) {
    use sgwam::backend::wgpu::Tiling;
    use sgwam::backend::Executable;
    use std::sync::Mutex;
    static DEVICE: OnceLock<Mutex<WgpuBackend>> = OnceLock::new();
    let be = DEVICE.get_or_init(|| Mutex::new(open_cpu_adapter())).lock().unwrap_or_else(|e| e.into_inner());
    let v = be.variants;
    let lanes = be.gpu.adapter.broadcast_lanes().filter(|_| v.tiling == Tiling::Cpu && v.subgroups);
    let want = CpuBackend.compile(&case.graph, &case.weights).and_then(|mut e| e.run(&case.inputs)).unwrap();
    let mut exec = be.compile_exec(&case.graph, &case.weights).unwrap();
    exec.poison();
    let profile = sgwam::backend::KernelProfile::default();
    assert!(be.profile_kernels(Some(profile.clone())), "{}: the CPU adapter {} times no dispatches", case.name, be.gpu.adapter.name);
    let got = exec.run(&case.inputs);
    be.profile_kernels(None);
    assert_outputs(case, &format!("CPU adapter, {}, lanes {lanes:?}", v.describe()), &got.unwrap(), &want);
    let rows = profile.take();
    let kernels: Vec<&str> = rows.iter().map(|r| r.kernel.as_str()).collect();
    eprintln!("{} on the CPU adapter ({}, lanes {lanes:?}): {kernels:?}", case.name, v.describe());
    (v, lanes, rows)
}

/// The dispatches `case` compiles to under variant `v`, and under `v` with the linear fusions off
/// (`Variants::linear_fusions`): what a fused op saves.
pub fn fused_and_apart(case: &Case, v: Variants) -> (usize, usize) {
    let d = |v: Variants| gpu().with_variants(v).compile_exec(&case.graph, &case.weights).unwrap().stats.dispatches;
    (d(v), d(Variants { linear_fusions: false, ..v }))
}

/// The kernel entries in a profile's rows.
pub fn kernel_names(rows: &[sgwam::backend::KernelTime]) -> Vec<&str> {
    rows.iter().map(|r| r.kernel.as_str()).collect()
}

/// A case: weights and a graph built from them, plus inputs.
pub struct Case {
    pub name: String,
    pub weights: WeightStore,
    pub graph: Graph,
    pub inputs: Tensors,
    pub tol: f64,
}

impl Case {
    pub fn build(name: &str, tol: f64, weights: WeightStore, f: impl FnOnce(&mut GraphBuilder, &mut Tensors, &mut Rng)) -> Case {
        let mut rng = Rng::new(hash(name));
        let mut inputs = Tensors::new();
        let graph = {
            let mut b = GraphBuilder::new(&weights);
            f(&mut b, &mut inputs, &mut rng);
            b.finish()
        };
        Case { name: name.to_string(), weights, graph, inputs, tol }
    }

    /// The CPU reference's outputs, then every variant's (compiled, poisoned, run), each with
    /// the worst statistics over the outputs and the output with the largest max_rel.
    fn per_variant(&self) -> Vec<(Variants, ErrorStats, String)> {
        let want = CpuBackend
            .compile(&self.graph, &self.weights)
            .and_then(|mut e| e.run(&self.inputs))
            .unwrap_or_else(|e| panic!("{}: cpu: {e}", self.name));
        let mut report = vec![];
        for v in variants() {
            let be = gpu().with_variants(v);
            let mut exec =
                be.compile_exec(&self.graph, &self.weights).unwrap_or_else(|e| panic!("{} [{}]: compile: {e}", self.name, v.describe()));
            exec.poison();
            let got = sgwam::backend::Executable::run(&mut exec, &self.inputs)
                .unwrap_or_else(|e| panic!("{} [{}]: run: {e}", self.name, v.describe()));
            let mut worst = ErrorStats::default();
            let mut worst_output = String::new();
            for (k, w) in &want {
                let s = compare(got[k].f32().unwrap(), w.f32().unwrap());
                if worst_output.is_empty() || s.non_finite || s.max_rel > worst.max_rel {
                    worst_output = k.clone();
                }
                worst = ErrorStats {
                    max_rel: worst.max_rel.max(s.max_rel),
                    nmse: worst.nmse.max(s.nmse),
                    non_finite: worst.non_finite || s.non_finite,
                };
            }
            report.push((v, worst, worst_output));
        }
        assert!(!report.is_empty(), "{}: no kernel variant ran", self.name);
        report
    }

    /// Runs the case on every variant; returns the worst error per variant, and prints which
    /// variants ran (`cargo test -- --nocapture` shows it).
    pub fn check(&self) -> Vec<(String, f64)> {
        let mut report = vec![];
        for (v, s, k) in self.per_variant() {
            assert!(
                !s.non_finite && s.max_rel <= self.tol,
                "{} [{}] output {k}: max rel error {:.3e} (nmse {:.3e}) > tol {:.1e}",
                self.name,
                v.describe(),
                s.max_rel,
                s.nmse,
                self.tol
            );
            report.push((v.describe(), s.max_rel));
        }
        println!("{}: {}", self.name, report.iter().map(|(v, e)| format!("[{v}] {e:.1e}")).collect::<Vec<_>>().join(", "));
        report
    }

    /// Every variant's error against the CPU reference (the worst output's max_rel and nmse),
    /// with the output poisoned first; asserts nothing (the precision cases state their own
    /// bounds on both numbers). A non-finite result comes back as infinite errors.
    pub fn errors(&self) -> Vec<(String, ErrorStats)> {
        self.per_variant().into_iter().map(|(v, s, _)| (v.describe(), s)).collect()
    }
}

pub fn hash(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3))
}

/// A fresh random f32 input registered under `name`.
pub fn rand_input(b: &mut GraphBuilder, inputs: &mut Tensors, rng: &mut Rng, name: &str, shape: &[usize], std: f32) -> sgwam::graph::Var {
    let n: usize = shape.iter().product();
    inputs.insert(name.to_string(), Tensor::new(shape, rng.normal_vec(n, std)).unwrap());
    b.input(name, shape, DType::F32)
}

/// Random weights in a store, in the given dtype.
pub fn rand_weight(ws: &mut WeightStore, rng: &mut Rng, name: &str, shape: &[usize], dtype: DType, std: f32) {
    let n: usize = shape.iter().product();
    ws.insert_as(name, dtype, shape, &rng.normal_vec(n, std));
}
