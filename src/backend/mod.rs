//! Backends execute graphs. `cpu` is the reference (plain Rust, f64
//! accumulation); `wgpu` is the product. Both implement the same two traits,
//! so every test and tool can run one graph on either.

pub mod counters;
pub mod cpu;
pub mod fold;
pub mod linked;
pub mod profile;
pub mod wgpu;

pub use counters::{DeviceCounters, MemoryStats};
pub use profile::{BlockTime, KernelProfile, KernelTime};

use crate::error::Result;
use crate::graph::{Graph, Op};
use crate::tensor::{DType, Tensors};
use crate::weights::WeightStore;
use crate::{bail, tensor};

pub trait Backend {
    /// Which backend this is (the reference or the device runtime): what tolerances and
    /// fallbacks are keyed by, never the display name.
    fn kind(&self) -> BackendKind;
    /// A display name (adapter and kernel variants for wgpu).
    fn name(&self) -> String;
    /// Prepares `graph` once: uploads weights, plans memory, builds pipelines.
    fn compile(&self, graph: &Graph, weights: &WeightStore) -> Result<Box<dyn Executable>>;
    /// The largest buffer one kernel can bind (bytes), if the backend has such a limit:
    /// models that tile (the VAE) size their tiles from it.
    fn max_binding_bytes(&self) -> Option<u64> {
        None
    }
    /// Compiles `producer`, whose outputs named in `linked` are read in place by the consumers
    /// that [`linked::Linked::bind`] compiles (inputs of the same names; not returned by the
    /// producer's `run`, not passed to the consumers'). The default carries them on the host;
    /// wgpu keeps them on the device.
    fn compile_producer(&self, producer: &Graph, linked: &[String], weights: &WeightStore) -> Result<linked::Linked> {
        Ok(linked::host_linked(self.compile(producer, weights)?, linked))
    }
    /// The device's running counters, where the backend keeps them (see `Executable`).
    fn device_counters(&self) -> Option<DeviceCounters> {
        None
    }
    /// The device memory the backend holds (weights, live plans' activations), where it counts it.
    fn memory_stats(&self) -> Option<MemoryStats> {
        None
    }
    /// Forgets the device copies of `weights` (call once the executables that use them are
    /// dropped), so a component needed once per instruction can give its memory back; the next
    /// compile uploads them again. Backends that keep no copies do nothing.
    fn release_weights(&self, _weights: &WeightStore) {}
    /// Device bytes of the uploaded weights whose uid `include` accepts, where the backend
    /// keeps device copies (None: it reads the host's).
    fn device_weight_bytes(&self, _include: &dyn Fn(u64) -> bool) -> Option<u64> {
        None
    }
    /// Whether the device's memory is the host's (CPU and integrated adapters, the CPU backend):
    /// then device weights and host memory compete for the same RAM.
    fn shares_host_memory(&self) -> bool {
        true
    }
    /// Makes graph runs measure their device time (`DeviceCounters::gpu_ns`) where the device
    /// can; returns whether it can. Costs a small readback per run, so it is off by default.
    fn time_device(&self, _on: bool) -> bool {
        false
    }
    /// Installs `profile` (None: removes it): while one is installed, graph runs time each
    /// dispatch and add it there (see `profile`). Returns whether this backend can.
    fn profile_kernels(&self, _profile: Option<KernelProfile>) -> bool {
        false
    }
}

pub trait Executable {
    /// Runs with the named inputs; returns the graph's named outputs.
    fn run(&mut self, inputs: &Tensors) -> Result<Tensors>;
    /// The device's running counters (dispatches, submits, bytes moved), where the backend keeps
    /// them: subtract two snapshots to measure a stretch of work.
    fn device_counters(&self) -> Option<DeviceCounters> {
        None
    }
}

/// Checks that `inputs` has every graph input with its shape and dtype, finite.
pub fn check_inputs(graph: &Graph, inputs: &Tensors) -> Result<()> {
    check_inputs_except(graph, inputs, &[])
}

/// As `check_inputs`, skipping inputs bound to device buffers at compile time.
pub fn check_inputs_except(graph: &Graph, inputs: &Tensors, bound: &[String]) -> Result<()> {
    for (name, node) in graph.inputs() {
        if bound.iter().any(|b| b == name) {
            continue;
        }
        let Some(t) = inputs.get(name) else { bail!(Input, "missing input {name} (shape {:?})", node.shape) };
        if t.shape != node.shape {
            bail!(Input, "input {name} has shape {:?}, the graph expects {:?}", t.shape, node.shape);
        }
        if t.dtype() != node.dtype {
            bail!(Input, "input {name} is {}, the graph expects {}", t.dtype().name(), node.dtype.name());
        }
        if let Some(i) = t.first_non_finite() {
            bail!(NonFinite, "input {name} has NaN/Inf at flat index {i}");
        }
    }
    Ok(())
}

/// The two backends: the CPU reference and the wgpu device runtime.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum BackendKind {
    Cpu,
    Wgpu,
}

/// What `--backend` asks for: a backend, or `auto` (wgpu where an adapter opens, else cpu).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum BackendChoice {
    #[default]
    Auto,
    Only(BackendKind),
}

impl std::str::FromStr for BackendChoice {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "auto" => Ok(BackendChoice::Auto),
            "cpu" => Ok(BackendChoice::Only(BackendKind::Cpu)),
            "wgpu" | "gpu" => Ok(BackendChoice::Only(BackendKind::Wgpu)),
            _ => Err(format!("unknown backend {s:?} (auto | wgpu | cpu)")),
        }
    }
}

/// An opened backend, and why `auto` fell back to the CPU reference if it did.
pub struct Opened {
    pub backend: Box<dyn Backend>,
    pub fallback: Option<String>,
}

/// Opens the backend `choice` names, on the adapter `device` names (index or name substring;
/// default `SGWAM_DEVICE`, else the first hardware adapter). The one way every command picks.
pub fn open(choice: BackendChoice, device: Option<&str>) -> Result<Opened> {
    let cpu = || -> Box<dyn Backend> { Box::new(cpu::CpuBackend) };
    Ok(match choice {
        BackendChoice::Only(BackendKind::Cpu) => Opened { backend: cpu(), fallback: None },
        BackendChoice::Only(BackendKind::Wgpu) => Opened { backend: Box::new(wgpu::WgpuBackend::open(device)?), fallback: None },
        BackendChoice::Auto => match wgpu::WgpuBackend::open(device) {
            Ok(b) => Opened { backend: Box::new(b), fallback: None },
            Err(e) => Opened { backend: cpu(), fallback: Some(format!("no usable GPU adapter ({e}); using the CPU reference backend")) },
        },
    })
}

/// A node whose outputs on two backends differ beyond tolerance.
#[derive(Debug)]
pub struct Divergence {
    pub node: usize,
    pub name: String,
    pub op: &'static str,
    pub stats: tensor::ErrorStats,
}

/// Debug mode: runs every node of `graph` on both backends and names the first
/// node (in execution order) whose max-norm relative error exceeds `tol`.
pub fn first_divergence(
    a: &dyn Backend,
    b: &dyn Backend,
    graph: &Graph,
    weights: &WeightStore,
    inputs: &Tensors,
    tol: f64,
) -> Result<Option<Divergence>> {
    let all = graph.with_all_outputs();
    let ra = a.compile(&all, weights)?.run(inputs)?;
    let rb = b.compile(&all, weights)?.run(inputs)?;
    for (name, id) in &all.outputs {
        let node = &all.nodes[*id];
        if node.dtype != DType::F32 || matches!(node.op, Op::Reshape) {
            continue;
        }
        let s = tensor::compare(ra[name].f32()?, rb[name].f32()?);
        if s.max_rel > tol || s.non_finite {
            return Ok(Some(Divergence { node: *id, name: node.name.clone(), op: node.op.kind(), stats: s }));
        }
    }
    Ok(None)
}
