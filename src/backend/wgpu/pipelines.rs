//! Compute pipelines, compiled once per key. A key is a small struct: the
//! entry point (which names its shader family and parameter struct), whether
//! the subgroup reduction is used, and pipeline-overridable constants (never
//! shapes pasted into text).
//! Where the adapter has `PIPELINE_CACHE`, the driver's compiled code also goes through the
//! on-disk pipeline cache (`device::DiskPipelineCache`), so the next process compiles faster.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use super::counters::Counters;
use super::device::Gpu;
use super::kernels::params::{KernelParams, ParamsLayout};
use super::kernels::{attention, conv1d, conv3d, copy, deltanet, elementwise, linear, norm, rope, sampler};
use crate::error::Result;

/// One WGSL file per kernel family (`shaders/`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Family {
    Linear,
    /// Register-blocked linear for CPU adapters (vec4 bindings).
    LinearCpu,
    Attention,
    /// `Attention` plus the CPU-adapter kernel reading K and V from storage textures.
    AttentionTex,
    Norm,
    /// `Norm` plus the subgroup-per-row RMSNorm of CPU adapters with subgroups of 8.
    NormSg,
    Elementwise,
    Rope,
    Copy,
    Conv1d,
    DeltaNet,
    /// `DeltaNet` plus the CPU adapters' delta rule reading q and k from a texture.
    DeltaNetTex,
    /// `DeltaNetTex` plus the delta rule of CPU adapters with subgroups of 8 (generated).
    DeltaNetSg,
    Conv3d,
    /// `Conv3d` plus the CPU adapters' im2col into a texture for the texture linears.
    Conv3dTex,
    Space,
    /// CPU-adapter linear sharing x through subgroup broadcasts (needs `Features::SUBGROUP`).
    LinearCpuSg,
    /// `LinearCpuSg`'s scheme with x and the weights in storage textures (subgroups of 8 or 16).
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
            Family::AttentionTex => concat!(
                include_str!("../../../shaders/attention.wgsl"),
                include_str!("../../../shaders/attention_tex.wgsl"),
                include_str!("../../../shaders/attention_tex_sg8.wgsl")
            ),
            Family::Norm => include_str!("../../../shaders/norm.wgsl"),
            Family::NormSg => concat!(include_str!("../../../shaders/norm.wgsl"), include_str!("../../../shaders/norm_sg.wgsl")),
            Family::Elementwise => include_str!("../../../shaders/elementwise.wgsl"),
            Family::Rope => include_str!("../../../shaders/rope.wgsl"),
            Family::Copy => include_str!("../../../shaders/copy.wgsl"),
            Family::Conv1d => include_str!("../../../shaders/conv1d.wgsl"),
            Family::DeltaNet => include_str!("../../../shaders/deltanet.wgsl"),
            Family::DeltaNetTex => {
                concat!(include_str!("../../../shaders/deltanet.wgsl"), include_str!("../../../shaders/deltanet_tex.wgsl"))
            }
            Family::DeltaNetSg => concat!(
                include_str!("../../../shaders/deltanet.wgsl"),
                include_str!("../../../shaders/deltanet_tex.wgsl"),
                include_str!("../../../shaders/deltanet_sg.wgsl")
            ),
            Family::Conv3d => include_str!("../../../shaders/conv3d.wgsl"),
            Family::Conv3dTex => concat!(include_str!("../../../shaders/conv3d.wgsl"), include_str!("../../../shaders/conv3d_tex.wgsl")),
            Family::Space => include_str!("../../../shaders/space.wgsl"),
            Family::LinearCpuSg => include_str!("../../../shaders/linear_cpu_sg.wgsl"),
            Family::LinearCpuTex => include_str!("../../../shaders/linear_cpu_tex.wgsl"),
            Family::Sampler => include_str!("../../../shaders/sampler.wgsl"),
        }
    }
    /// Families that apply activations (`shaders/activation.wgsl`): the unary kernels, and the
    /// fused epilogues of the linears, the norms and the attentions.
    fn applies_activations(self) -> bool {
        matches!(
            self,
            Family::Elementwise
                | Family::Attention
                | Family::AttentionTex
                | Family::Linear
                | Family::LinearCpu
                | Family::LinearCpuSg
                | Family::LinearCpuTex
                | Family::Norm
                | Family::NormSg
        )
    }
    /// Families whose kernels read `LinearParams` (`shaders/linear_params.wgsl`).
    fn reads_linear_params(self) -> bool {
        matches!(self, Family::Linear | Family::LinearCpu | Family::LinearCpuSg)
    }
    /// Families that read packed linear weights (`shaders/weights.wgsl`).
    fn reads_packed_weights(self) -> bool {
        matches!(self, Family::Linear | Family::Conv3d | Family::Conv3dTex)
    }
    #[cfg(test)]
    /// The family whose source this one appends to (its entry points are that family's too).
    pub(crate) fn extends(self) -> Option<Family> {
        match self {
            Family::AttentionTex => Some(Family::Attention),
            Family::DeltaNetTex => Some(Family::DeltaNet),
            Family::DeltaNetSg => Some(Family::DeltaNetTex),
            Family::Conv3dTex => Some(Family::Conv3d),
            Family::NormSg => Some(Family::Norm),
            _ => None,
        }
    }
    /// Families whose kernels reduce across a workgroup.
    fn reduces(self) -> bool {
        matches!(self, Family::Attention | Family::AttentionTex | Family::Norm | Family::NormSg)
    }
}

const COMMON: &str = include_str!("../../../shaders/common.wgsl");
const ACTIVATION: &str = include_str!("../../../shaders/activation.wgsl");
const LINEAR_PARAMS: &str = include_str!("../../../shaders/linear_params.wgsl");
const WEIGHTS: &str = include_str!("../../../shaders/weights.wgsl");
const REDUCE_SHARED: &str = include_str!("../../../shaders/reduce_shared.wgsl");
const REDUCE_SUBGROUP: &str = include_str!("../../../shaders/reduce_subgroup.wgsl");

/// Declares `Entry`: every kernel entry point, with its family, its name in the
/// WGSL and the parameter struct it reads (checked against the WGSL by `kernels::layout_tests`).
macro_rules! entries {
    ($($(#[$meta:meta])* $variant:ident = $family:ident $name:literal $params:ty;)*) => {
        /// A kernel entry point (one `@compute fn` of a family's shader).
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
        pub enum Entry {
            $($(#[$meta])* $variant),*
        }

        impl Entry {
            pub const ALL: &[Entry] = &[$(Entry::$variant),*];
            pub fn family(self) -> Family {
                match self {
                    $(Entry::$variant => Family::$family),*
                }
            }
            /// The entry point's name in the WGSL.
            pub fn name(self) -> &'static str {
                match self {
                    $(Entry::$variant => $name),*
                }
            }
            /// The parameter struct the entry reads at binding 0.
            pub fn params(self) -> &'static ParamsLayout {
                match self {
                    $(Entry::$variant => <$params as KernelParams>::LAYOUT),*
                }
            }
        }
    };
}

impl std::fmt::Display for Entry {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

entries! {
    LinearNaive = Linear "linear_naive" linear::LinearParams;
    LinearTiled = Linear "linear_tiled" linear::LinearParams;
    /// A GLU's gate and up linears over one x as one dispatch (`glu_pair.rs`).
    LinearTiledPair = Linear "linear_tiled_pair" linear::LinearParams;
    MatmulNaive = Linear "matmul_naive" linear::MatmulParams;
    LinearRbF32 = LinearCpu "linear_rb_f32" linear::LinearParams;
    LinearRbH16 = LinearCpu "linear_rb_h16" linear::LinearParams;
    LinearSgF32R1 = LinearCpuSg "linear_sg_f32_r1" linear::LinearParams;
    LinearSgF32R4 = LinearCpuSg "linear_sg_f32_r4" linear::LinearParams;
    LinearSgF32R16 = LinearCpuSg "linear_sg_f32_r16" linear::LinearParams;
    LinearSgF32R32 = LinearCpuSg "linear_sg_f32_r32" linear::LinearParams;
    LinearSgH16R1 = LinearCpuSg "linear_sg_h16_r1" linear::LinearParams;
    LinearSgH16R4 = LinearCpuSg "linear_sg_h16_r4" linear::LinearParams;
    LinearSgH16R16 = LinearCpuSg "linear_sg_h16_r16" linear::LinearParams;
    /// x into the texture that the texture linears read.
    PackX = LinearCpuTex "pack_x" linear::LinearTexParams;
    PackX4 = LinearCpuTex "pack_x4" linear::LinearTexParams;
    LinearTexF32R1 = LinearCpuTex "linear_tex_f32_r1" linear::LinearTexParams;
    LinearTexF32R4 = LinearCpuTex "linear_tex_f32_r4" linear::LinearTexParams;
    LinearTexF32R16 = LinearCpuTex "linear_tex_f32_r16" linear::LinearTexParams;
    LinearTexF32R24 = LinearCpuTex "linear_tex_f32_r24" linear::LinearTexParams;
    LinearTexH16R1 = LinearCpuTex "linear_tex_h16_r1" linear::LinearTexParams;
    LinearTexH16R2 = LinearCpuTex "linear_tex_h16_r2" linear::LinearTexParams;
    LinearTexH16R4 = LinearCpuTex "linear_tex_h16_r4" linear::LinearTexParams;
    LinearTexH16R8 = LinearCpuTex "linear_tex_h16_r8" linear::LinearTexParams;
    LinearTexH16R12 = LinearCpuTex "linear_tex_h16_r12" linear::LinearTexParams;
    LinearTexH16R15 = LinearCpuTex "linear_tex_h16_r15" linear::LinearTexParams;
    LinearTexH16R16 = LinearCpuTex "linear_tex_h16_r16" linear::LinearTexParams;
    AttnWg = Attention "attn_wg" attention::AttentionParams;
    /// Flash attention for GPUs: 64 queries a workgroup, K/V tiles in workgroup memory.
    AttnFlash = Attention "attn_flash" attention::AttentionParams;
    AttnRow = Attention "attn_row" attention::AttentionParams;
    AttnRow4 = Attention "attn_row4" attention::AttentionParams;
    /// Attention for CPU adapters, K/V from textures, a workgroup one subgroup of `LANES` = 8 or 16
    /// (the name predates 16).
    AttnTexSg8 = AttentionTex "attn_tex_sg8" attention::AttentionParams;
    RmsWg = Norm "rms_wg" norm::RmsNormParams;
    RmsRow = Norm "rms_row" norm::RmsNormParams;
    /// RMSNorm, a subgroup per row, x and w from copied textures or (`ROW_TEX` = 0) their buffers.
    RmsSg4 = NormSg "rms_sg4" norm::RmsNormParams;
    /// AdaLN modulate, a subgroup per row, x from a copied texture or (`ROW_TEX` = 0) its buffer.
    ModulateSg4 = NormSg "modulate_sg4" norm::ModulateParams;
    /// LayerNorm with x, w and b read from textures.
    LnSg4Tex = NormSg "ln_sg4_tex" norm::LayerNormParams;
    LnWg = Norm "ln_wg" norm::LayerNormParams;
    LnRow = Norm "ln_row" norm::LayerNormParams;
    SoftmaxWg = Norm "softmax_wg" norm::SoftmaxParams;
    SoftmaxRow = Norm "softmax_row" norm::SoftmaxParams;
    ModulateWg = Norm "modulate_wg" norm::ModulateParams;
    ModulateRow = Norm "modulate_row" norm::ModulateParams;
    Unary = Elementwise "unary" elementwise::UnaryParams;
    Glu = Elementwise "glu" elementwise::UnaryParams;
    Affine = Elementwise "affine" elementwise::AffineParams;
    Binary = Elementwise "binary" elementwise::BinaryParams;
    GatedResidual = Elementwise "gated_residual" elementwise::GatedResidualParams;
    Rope = Rope "rope" rope::RopeParams;
    /// rope in vec4s, token rows on the grid, head_dim / 4 a pipeline constant.
    RopeRows4 = Rope "rope_rows4" rope::RopeParams;
    CopyStrided = Copy "copy_strided" copy::StridedCopyParams;
    /// copy_strided over vec4s (innermost axis contiguous, strides and offsets % 4 == 0).
    CopyStrided4 = Copy "copy_strided4" copy::StridedCopyParams;
    /// copy_strided4 of rank ≤ 3 with the outer two axes on the grid's z and y.
    CopyRows4 = Copy "copy_rows4" copy::StridedCopyParams;
    /// A concat of up to 4 parts as one dispatch (vec4s, parts side by side in each row).
    ConcatRows4 = Copy "concat_rows4" copy::ConcatParams;
    Gather = Copy "gather" copy::GatherParams;
    Conv1dCausal = Conv1d "conv1d_causal" conv1d::CausalConv1dParams;
    Conv1dCausal4 = Conv1d "conv1d_causal4" conv1d::CausalConv1dParams;
    /// conv1d_causal4 for 4 taps with x and w read from textures (filled by device copies).
    Conv1dCausal4Tex = Conv1d "conv1d_causal4_tex" conv1d::CausalConv1dParams;
    GdrChunk = DeltaNet "gdr_chunk" deltanet::GatedDeltaParams;
    GdrSeq = DeltaNet "gdr_seq" deltanet::GatedDeltaParams;
    GdrSeq4 = DeltaNet "gdr_seq4" deltanet::GatedDeltaParams;
    GdrTex4 = DeltaNetTex "gdr_tex4" deltanet::GatedDeltaParams;
    GdrSg8 = DeltaNetSg "gdr_sg8" deltanet::GatedDeltaParams;
    ConvNaive = Conv3d "conv_naive" conv3d::Conv3dParams;
    ConvRb1 = Conv3d "conv_rb1" conv3d::Conv3dParams;
    ConvRb2 = Conv3d "conv_rb2" conv3d::Conv3dParams;
    ConvRb4 = Conv3d "conv_rb4" conv3d::Conv3dParams;
    ConvRb8 = Conv3d "conv_rb8" conv3d::Conv3dParams;
    ConvTiled = Conv3d "conv_tiled" conv3d::Conv3dParams;
    ConvIm2col = Conv3dTex "conv_im2col" conv3d::Conv3dParams;
    ConvIm2colTex = Conv3dTex "conv_im2col_tex" conv3d::Conv3dParams;
    SpaceToDepth = Space "s2d" conv3d::SpaceToDepthParams;
    DepthToSpace = Space "d2s" conv3d::DepthToSpaceParams;
    EulerStep = Sampler "euler_step" sampler::EulerStepParams;
    TimestepSinusoid = Sampler "timestep_sinusoid" sampler::TimestepSinusoidParams;
    /// The two above, 4 values an invocation (n % 4 == 0, h % 4 == 0).
    EulerStep4 = Sampler "euler_step4" sampler::EulerStepParams;
    TimestepSinusoid4 = Sampler "timestep_sinusoid4" sampler::TimestepSinusoidParams;
}

#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct KernelKey {
    pub entry: Entry,
    pub subgroups: bool,
    /// Override constants (name, value).
    pub consts: Vec<(&'static str, u32)>,
}

impl KernelKey {
    pub fn new(entry: Entry) -> Self {
        KernelKey { entry, subgroups: false, consts: vec![] }
    }
    pub fn family(&self) -> Family {
        self.entry.family()
    }
    pub fn with(mut self, name: &'static str, v: u32) -> Self {
        self.consts.push((name, v));
        self
    }
    /// `with` where v is not 0: for constants whose 0 default means "off", so that a kernel
    /// without the feature keeps the plain pipeline (the fused epilogues).
    pub fn with_set(self, name: &'static str, v: u32) -> Self {
        if v == 0 {
            self
        } else {
            self.with(name, v)
        }
    }
    /// `with` for each of `consts`.
    pub fn with_all(mut self, consts: &[(&'static str, u32)]) -> Self {
        self.consts.extend_from_slice(consts);
        self
    }
    pub fn subgroups(mut self, on: bool) -> Self {
        self.subgroups = on && self.family().reduces();
        self
    }
}

/// The full WGSL text of a family: common prelude, the linears' parameter
/// struct where it reads it, the packed-weight readers
/// where it reads linear weights, the reduction strategy
/// (shared-memory tree or subgroup ops) where it reduces, then the kernels.
/// Subgroup builtins must be entry-point arguments, so `SG_ARGS`/`SG_INIT`
/// markers in entry points expand to them only in the subgroup build.
pub fn module_source(family: Family, subgroups: bool) -> String {
    // Naga takes subgroup builtins without `enable subgroups;` (it rejects the
    // directive) once the device has `Features::SUBGROUP`.
    let mut s = String::new();
    s.push_str(COMMON);
    if family.applies_activations() {
        s.push_str(ACTIVATION);
    }
    if family.reads_linear_params() {
        s.push_str(LINEAR_PARAMS);
    }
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
        let family = key.family();
        let t0 = std::time::Instant::now();
        let module = {
            let mut mods = self.modules.lock().unwrap();
            match mods.get(&(family, key.subgroups)) {
                Some(m) => m.clone(),
                None => {
                    let src = module_source(family, key.subgroups);
                    let m = gpu.scoped(&format!("compiling shaders/{:?}.wgsl", family), || {
                        gpu.device.create_shader_module(wgpu::ShaderModuleDescriptor {
                            label: Some(key.entry.name()),
                            source: wgpu::ShaderSource::Wgsl(src.into()),
                        })
                    })?;
                    mods.insert((family, key.subgroups), m.clone());
                    m
                }
            }
        };
        let consts: Vec<(&str, f64)> = key.consts.iter().map(|(n, v)| (*n, *v as f64)).collect();
        let p = gpu.scoped(&format!("building pipeline {:?}", key), || {
            gpu.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(key.entry.name()),
                layout: None,
                module: &module,
                entry_point: Some(key.entry.name()),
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
