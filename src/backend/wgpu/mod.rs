//! The wgpu backend: WGSL compute kernels (`shaders/`), one pipeline per
//! (kernel, specialization), weights uploaded once and cached, activations in
//! a lifetime-planned pool, one submit per graph run.

pub mod counters;
pub mod device;
pub mod epilogue;
pub mod exec;
pub mod glu_pair;
pub mod kernels;
pub mod pipelines;
pub mod plan;
pub mod pool;
pub mod prologue;
pub mod upload;
pub mod variants;
pub mod views;

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

pub use device::Gpu;
pub use exec::{CompileOptions, PlanStats, WgpuExec};
pub use variants::{Tiling, Variants};

use crate::backend::linked::{Binder, Linked};
use crate::backend::{Backend, BackendKind, Executable};
use crate::error::{Error, Result};
use crate::graph::Graph;
use crate::weights::{Weight, WeightStore};
use upload::{GpuWeight, Layout};

/// A device plus the caches compiled graphs share. Cheap to clone.
#[derive(Clone)]
pub struct WgpuBackend {
    pub gpu: Arc<Gpu>,
    pub variants: Variants,
    pipelines: Arc<pipelines::PipelineCache>,
    pool: Arc<pool::Pool>,
    weights: Arc<Mutex<WeightCache>>,
}

/// Uploaded weights by (content id, device layout), shared by every executable of a backend.
type WeightCache = HashMap<(u64, Layout), Arc<GpuWeight>>;

impl WgpuBackend {
    /// Opens a device (see `Gpu::open`) with its default kernel variants.
    pub fn open(selector: Option<&str>) -> Result<Self> {
        let gpu = Gpu::open(selector)?;
        let variants = gpu.variants;
        Ok(Self::with_gpu(gpu, variants))
    }

    pub fn with_gpu(gpu: Arc<Gpu>, variants: Variants) -> Self {
        let pool = Arc::new(pool::Pool::new(gpu.counters.clone()));
        WgpuBackend { gpu, variants, pipelines: Default::default(), pool, weights: Default::default() }
    }

    /// The same device and caches with other kernel variants.
    pub fn with_variants(&self, variants: Variants) -> Self {
        WgpuBackend { variants, ..self.clone() }
    }

    /// The device copy of a weight in a layout, uploaded on first use.
    fn weight(&self, name: &str, w: &Weight, layout: Layout) -> Result<Arc<GpuWeight>> {
        if let Some(g) = self.weights.lock().unwrap().get(&(w.uid, layout)) {
            return Ok(g.clone());
        }
        let g = Arc::new(match layout {
            Layout::Linear => upload::upload_linear(&self.gpu, name, w)?,
            Layout::LinearTex => upload::upload_linear_tex(&self.gpu, name, w)?,
            Layout::Table => upload::upload_table(&self.gpu, name, w)?,
            Layout::Widened => upload::upload_widened(&self.gpu, name, w)?,
        });
        w.release_host_pages();
        self.weights.lock().unwrap().insert((w.uid, layout), g.clone());
        Ok(g)
    }

    /// Forgets cached device weights (e.g. after a bundle is unloaded).
    pub fn clear_weights(&self) {
        self.weights.lock().unwrap().clear();
    }

    pub fn compile_exec(&self, graph: &Graph, weights: &WeightStore) -> Result<WgpuExec> {
        self.compile_with(graph, weights, &CompileOptions::default())
    }

    /// Compiles with inputs bound to device buffers and outputs kept on the device. Pipelines
    /// compiled on the way are written to the on-disk pipeline cache, where there is one.
    pub fn compile_with(&self, graph: &Graph, weights: &WeightStore, opts: &CompileOptions) -> Result<WgpuExec> {
        let before = self.gpu.counters.snapshot().pipelines_compiled;
        let exec = WgpuExec::compile_with(self, graph, weights, opts)?;
        if let Some(cache) = self.gpu.pipeline_cache.as_ref().filter(|_| self.gpu.counters.snapshot().pipelines_compiled > before) {
            // Best effort: a cache that cannot be written only costs the next process time.
            let _ = cache.persist();
        }
        Ok(exec)
    }
}

impl Backend for WgpuBackend {
    fn kind(&self) -> BackendKind {
        BackendKind::Wgpu
    }
    fn name(&self) -> String {
        format!("wgpu ({}, {:?}; {})", self.gpu.adapter.name, self.gpu.adapter.backend, self.variants.describe())
    }
    fn compile(&self, graph: &Graph, weights: &WeightStore) -> Result<Box<dyn Executable>> {
        Ok(Box::new(self.compile_exec(graph, weights)?))
    }
    fn max_binding_bytes(&self) -> Option<u64> {
        Some(self.gpu.max_binding())
    }
    /// The linked values stay in the producer's device buffers, bound as the consumers' inputs.
    fn compile_producer(&self, producer: &Graph, linked: &[String], weights: &WeightStore) -> Result<Linked> {
        let p = self.compile_with(producer, weights, &CompileOptions { device_outputs: linked.to_vec(), ..Default::default() })?;
        let mut bound = vec![];
        for name in linked {
            let buf = p.output_buffer(name).ok_or_else(|| Error::Input(format!("linked graphs: the producer has no output {name}")))?;
            bound.push((name.clone(), buf));
        }
        let be = self.clone();
        let binder: Binder = Box::new(move |_: &dyn Backend, g: &Graph, w: &WeightStore| -> Result<Box<dyn Executable>> {
            Ok(Box::new(be.compile_with(g, w, &CompileOptions { bound_inputs: bound.clone(), ..Default::default() })?))
        });
        Ok(Linked::new(Box::new(p), binder))
    }
    fn device_counters(&self) -> Option<crate::backend::DeviceCounters> {
        Some(self.gpu.counters.snapshot())
    }
    fn memory_stats(&self) -> Option<crate::backend::MemoryStats> {
        use std::sync::atomic::Ordering::Relaxed;
        let c = &self.gpu.counters;
        Some(crate::backend::MemoryStats {
            weight_bytes: self.weights.lock().unwrap().values().map(|w| w.bytes()).sum(),
            activation_bytes: c.activation_bytes.load(Relaxed),
            peak_activation_bytes: c.peak_activation_bytes.load(Relaxed),
            largest_plan_bytes: c.largest_plan_bytes.load(Relaxed),
        })
    }
    fn release_weights(&self, weights: &WeightStore) {
        let uids: std::collections::HashSet<u64> = weights.iter().map(|(_, w)| w.uid).collect();
        self.weights.lock().unwrap().retain(|(uid, _), _| !uids.contains(uid));
    }
    fn device_weight_bytes(&self, include: &dyn Fn(u64) -> bool) -> Option<u64> {
        Some(self.weights.lock().unwrap().iter().filter(|((uid, _), _)| include(*uid)).map(|(_, w)| w.bytes()).sum())
    }
    fn shares_host_memory(&self) -> bool {
        matches!(self.gpu.adapter.device_type, wgpu::DeviceType::Cpu | wgpu::DeviceType::IntegratedGpu)
    }
    fn time_device(&self, on: bool) -> bool {
        let can = self.gpu.features.contains(wgpu::Features::TIMESTAMP_QUERY);
        self.gpu.counters.timing.store(on && can, std::sync::atomic::Ordering::Relaxed);
        can
    }
    fn profile_kernels(&self, profile: Option<crate::backend::KernelProfile>) -> bool {
        let can = self.gpu.features.contains(wgpu::Features::TIMESTAMP_QUERY);
        *self.gpu.counters.profile.lock().unwrap() = profile.filter(|_| can);
        can
    }
}
