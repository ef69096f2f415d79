//! Compute pipelines, compiled once per key. A key is a small struct: the
//! shader family, the entry point, whether the subgroup reduction is used,
//! and pipeline-overridable constants (never shapes pasted into text).
//! Where the adapter has `PIPELINE_CACHE`, the driver's compiled code also goes through the
//! on-disk pipeline cache (`device::DiskPipelineCache`), so the next process compiles faster.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use super::counters::Counters;
use super::device::Gpu;
use crate::error::Result;

/// One WGSL file per kernel family (`shaders/`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Family {
    Linear,
    /// Register-blocked linear for CPU adapters (vec4 bindings).
    LinearCpu,
    Attention,
    Norm,
    Elementwise,
    Rope,
    Copy,
    Conv1d,
    DeltaNet,
    Conv3d,
    Space,
    /// CPU-adapter linear sharing x through subgroup broadcasts (needs `Features::SUBGROUP`).
    LinearCpuSg,
    /// `LinearCpuSg`'s scheme with x and the weights in storage textures (subgroups of 8).
    LinearCpuTex,
    /// The flow-matching sampler: Euler step with the CFG combine, timestep sinusoid.
    Sampler,
}

impl Family {
    fn source(self) -> &'static str {
        match self {
            Family::Linear => include_str!("../../../shaders/linear.wgsl"),
            Family::LinearCpu => include_str!("../../../shaders/linear_cpu.wgsl"),
            Family::Attention => include_str!("../../../shaders/attention.wgsl"),
            Family::Norm => include_str!("../../../shaders/norm.wgsl"),
            Family::Elementwise => include_str!("../../../shaders/elementwise.wgsl"),
            Family::Rope => include_str!("../../../shaders/rope.wgsl"),
            Family::Copy => include_str!("../../../shaders/copy.wgsl"),
            Family::Conv1d => include_str!("../../../shaders/conv1d.wgsl"),
            Family::DeltaNet => include_str!("../../../shaders/deltanet.wgsl"),
            Family::Conv3d => include_str!("../../../shaders/conv3d.wgsl"),
            Family::Space => include_str!("../../../shaders/space.wgsl"),
            Family::LinearCpuSg => include_str!("../../../shaders/linear_cpu_sg.wgsl"),
            Family::LinearCpuTex => include_str!("../../../shaders/linear_cpu_tex.wgsl"),
            Family::Sampler => include_str!("../../../shaders/sampler.wgsl"),
        }
    }
    /// Families that read packed linear weights (`shaders/weights.wgsl`).
    fn reads_packed_weights(self) -> bool {
        matches!(self, Family::Linear | Family::Conv3d)
    }
    /// Families whose kernels reduce across a workgroup.
    fn reduces(self) -> bool {
        matches!(self, Family::Attention | Family::Norm)
    }
}

const COMMON: &str = include_str!("../../../shaders/common.wgsl");
const WEIGHTS: &str = include_str!("../../../shaders/weights.wgsl");
const REDUCE_SHARED: &str = include_str!("../../../shaders/reduce_shared.wgsl");
const REDUCE_SUBGROUP: &str = include_str!("../../../shaders/reduce_subgroup.wgsl");

#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct KernelKey {
    pub family: Family,
    pub entry: &'static str,
    pub subgroups: bool,
    /// Override constants (name, value).
    pub consts: Vec<(&'static str, u32)>,
}

impl KernelKey {
    pub fn new(family: Family, entry: &'static str) -> Self {
        KernelKey { family, entry, subgroups: false, consts: vec![] }
    }
    pub fn with(mut self, name: &'static str, v: u32) -> Self {
        self.consts.push((name, v));
        self
    }
    pub fn subgroups(mut self, on: bool) -> Self {
        self.subgroups = on && self.family.reduces();
        self
    }
}

/// The full WGSL text of a family: common prelude, the packed-weight readers
/// where it reads linear weights, the reduction strategy
/// (shared-memory tree or subgroup ops) where it reduces, then the kernels.
/// Subgroup builtins must be entry-point arguments, so `SG_ARGS`/`SG_INIT`
/// markers in entry points expand to them only in the subgroup build.
pub fn module_source(family: Family, subgroups: bool) -> String {
    // Naga takes subgroup builtins without `enable subgroups;` (it rejects the
    // directive) once the device has `Features::SUBGROUP`.
    let mut s = String::new();
    s.push_str(COMMON);
    if family.reads_packed_weights() {
        s.push_str(WEIGHTS);
    }
    if family.reduces() {
        s.push_str(if subgroups { REDUCE_SUBGROUP } else { REDUCE_SHARED });
    }
    let body = family.source();
    if subgroups {
        s.push_str(
            &body
                .replace("/*SG_ARGS*/", ", @builtin(subgroup_invocation_id) sg_id: u32, @builtin(subgroup_size) sg_size: u32")
                .replace("/*SG_INIT*/", "SG_ID = sg_id; SG_SIZE = sg_size;"),
        );
    } else {
        s.push_str(body);
    }
    s
}

#[derive(Default)]
pub struct PipelineCache {
    modules: Mutex<HashMap<(Family, bool), wgpu::ShaderModule>>,
    pipelines: Mutex<HashMap<KernelKey, Arc<wgpu::ComputePipeline>>>,
}

impl PipelineCache {
    pub fn get(&self, gpu: &Gpu, key: &KernelKey) -> Result<Arc<wgpu::ComputePipeline>> {
        if let Some(p) = self.pipelines.lock().unwrap().get(key) {
            return Ok(p.clone());
        }
        let t0 = std::time::Instant::now();
        let module = {
            let mut mods = self.modules.lock().unwrap();
            match mods.get(&(key.family, key.subgroups)) {
                Some(m) => m.clone(),
                None => {
                    let src = module_source(key.family, key.subgroups);
                    let m = gpu.scoped(&format!("compiling shaders/{:?}.wgsl", key.family), || {
                        gpu.device.create_shader_module(wgpu::ShaderModuleDescriptor {
                            label: Some(key.entry),
                            source: wgpu::ShaderSource::Wgsl(src.into()),
                        })
                    })?;
                    mods.insert((key.family, key.subgroups), m.clone());
                    m
                }
            }
        };
        let consts: Vec<(&str, f64)> = key.consts.iter().map(|(n, v)| (*n, *v as f64)).collect();
        let p = gpu.scoped(&format!("building pipeline {:?}", key), || {
            gpu.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(key.entry),
                layout: None,
                module: &module,
                entry_point: Some(key.entry),
                compilation_options: wgpu::PipelineCompilationOptions { constants: &consts, zero_initialize_workgroup_memory: false },
                cache: gpu.pipeline_cache.as_ref().map(|c| &c.cache),
            })
        })?;
        Counters::add(&gpu.counters.pipelines_compiled, 1);
        Counters::add(&gpu.counters.pipeline_compile_ns, t0.elapsed().as_nanos() as u64);
        let p = Arc::new(p);
        self.pipelines.lock().unwrap().insert(key.clone(), p.clone());
        Ok(p)
    }
}
