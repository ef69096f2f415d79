//! A compiled graph on a device: record once, replay. Compile uploads
//! weights, plans memory, lowers nodes to dispatches and builds every bind
//! group; a run writes the inputs, encodes the recorded commands (dispatches in
//! compute passes, split only where a buffer-to-texture copy runs), submits once
//! and reads the outputs back.

use std::sync::Arc;

use super::counters::Counters;
use super::epilogue::Epilogues;
use super::glu_pair::GluPairs;
use super::kernels::{self, Loc, LowerCx};
use super::plan::{self, MemoryPlan};
use super::pool;
use super::prologue::Prologues;
use super::upload::{self, GpuWeight, Layout};
use super::views::Views;
use super::WgpuBackend;
use crate::backend::DeviceCounters;
use crate::backend::{check_inputs_except, Executable};
use crate::bail;
use crate::error::{Error, Result};
use crate::graph::{Graph, Op};
use crate::tensor::Tensors;
use crate::tensor::{DType, Tensor};
use crate::weights::WeightStore;

struct Recorded {
    step: Step,
    /// The graph op it lowers and its kernel entry, for the kernel profile.
    op: &'static str,
    kernel: &'static str,
    /// The node's scoped name, for the profile's per-block table.
    node: Arc<str>,
}

/// A recorded command: a dispatch with its bind group, or a buffer-to-texture or buffer-to-buffer
/// copy (outside any compute pass).
enum Step {
    Dispatch { pipeline: Arc<wgpu::ComputePipeline>, bind_group: wgpu::BindGroup, groups: [u32; 3] },
    Copy(kernels::TextureCopy),
    Blocks(kernels::BlockCopy),
}

impl Step {
    /// Encodes a copy (`Step::Copy`, `Step::Blocks`); dispatches go through `dispatch`.
    fn copy(&self, enc: &mut wgpu::CommandEncoder) {
        // `bytes_per_row`-apart rows of a buffer from `offset`.
        let rows = |buffer, offset, bytes_per_row| wgpu::TexelCopyBufferInfo {
            buffer,
            layout: wgpu::TexelCopyBufferLayout { offset, bytes_per_row: Some(bytes_per_row), rows_per_image: None },
        };
        let extent = |width, height| wgpu::Extent3d { width, height, depth_or_array_layers: 1 };
        match self {
            Step::Copy(c) => {
                enc.copy_buffer_to_texture(rows(&c.src, c.offset, c.pitch), c.texture.as_image_copy(), extent(c.width, c.rows))
            }
            Step::Blocks(c) => match &c.bounce {
                None => enc.copy_buffer_to_buffer(&c.src, c.src_offset, &c.dst, c.dst_offset, c.row_bytes as u64),
                Some(t) => {
                    let size = extent(c.row_bytes / 16, c.rows);
                    enc.copy_buffer_to_texture(rows(&c.src, c.src_offset, c.src_pitch), t.as_image_copy(), size);
                    enc.copy_texture_to_buffer(t.as_image_copy(), rows(&c.dst, c.dst_offset, c.dst_pitch), size);
                }
            },
            Step::Dispatch { .. } => {}
        }
    }
    fn dispatch(&self, pass: &mut wgpu::ComputePass) {
        if let Step::Dispatch { pipeline, bind_group, groups } = self {
            pass.set_pipeline(pipeline);
            pass.set_bind_group(0, bind_group, &[]);
            pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
        }
    }
    fn is_copy(&self) -> bool {
        matches!(self, Step::Copy(_) | Step::Blocks(_))
    }
}

/// Dispatches timed per submission while profiling: two timestamps each, within wgpu's
/// 4096-query limit of a query set.
const PROFILE_BATCH: usize = 2048;

struct Output {
    name: String,
    shape: Vec<usize>,
    dtype: DType,
    src: wgpu::Buffer,
    staging: wgpu::Buffer,
    bytes: u64,
}

/// How a graph is bound to device memory beyond its own plan.
#[derive(Clone, Default)]
pub struct CompileOptions {
    /// Inputs read from device buffers owned elsewhere (e.g. another graph's
    /// cached K/V): not uploaded per run, not part of the run's inputs.
    pub bound_inputs: Vec<(String, wgpu::Buffer)>,
    /// Outputs left on the device, not read back (see `WgpuExec::output_buffer`).
    pub device_outputs: Vec<String>,
}

/// What a compiled plan holds, for reports and benches.
#[derive(Clone, Debug, serde::Serialize)]
pub struct PlanStats {
    /// Commands a run records: kernel dispatches and the `copies` among them.
    pub dispatches: usize,
    /// Device copies (buffer to texture, `kernels::Command::Copy`, and strided block copies,
    /// `kernels::Command::Blocks`), each also counted in `dispatches`.
    pub copies: usize,
    pub activation_slots: usize,
    /// Activation slots at their peak plus the x textures of the texture linears.
    pub peak_activation_bytes: u64,
    pub weight_bytes: u64,
    pub variants: String,
}

pub struct WgpuExec {
    backend: WgpuBackend,
    /// Input specs (shapes, dtypes) are checked against the graph on every run.
    graph: Graph,
    bound: Vec<String>,
    device_outputs: Vec<(String, wgpu::Buffer)>,
    inputs: Vec<(String, wgpu::Buffer)>,
    /// (input name, table rows) for ids that feed a gather: checked on the host.
    id_limits: Vec<(String, usize)>,
    recorded: Vec<Recorded>,
    outputs: Vec<Output>,
    slots: Vec<wgpu::Buffer>,
    _weights: Vec<Arc<GpuWeight>>,
    _keep: Vec<wgpu::Buffer>,
    _textures: Vec<wgpu::Texture>,
    /// Where the adapter has timestamp queries: the pass's start and end, resolved and read back
    /// when `Counters::timing` is on.
    timestamps: Option<Timestamps>,
    pub stats: PlanStats,
}

/// Where each node's value lives, and the uploaded weights the executable holds.
type Placed = (Vec<Option<Loc>>, Vec<Arc<GpuWeight>>);
/// Outputs left on the device for a consumer (`CompileOptions::device_outputs`), by name.
type DeviceOutputs = Vec<(String, wgpu::Buffer)>;

struct Timestamps {
    queries: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    staging: wgpu::Buffer,
}

impl Drop for WgpuExec {
    fn drop(&mut self) {
        for b in self.slots.drain(..) {
            self.backend.pool.release(b);
        }
        self.backend.gpu.counters.plan_alive(self.stats.peak_activation_bytes, false);
    }
}

impl WgpuExec {
    pub fn compile(be: &WgpuBackend, g: &Graph, weights: &WeightStore) -> Result<WgpuExec> {
        Self::compile_with(be, g, weights, &CompileOptions::default())
    }

    /// Compile in stages: fold constants, drop values no output reads, bind outside inputs, plan activation memory, place every node (weights
    /// uploaded in the layout their consumers need), lower nodes to dispatches, record their
    /// parameters and bind groups, and set up the input and output buffers.
    pub fn compile_with(be: &WgpuBackend, g: &Graph, weights: &WeightStore, opts: &CompileOptions) -> Result<WgpuExec> {
        // Values of weights and constants alone are computed once, here (`backend::fold`).
        let folded = crate::backend::fold::fold_constants(g, weights, crate::backend::fold::MAX_FOLDED_BYTES)?;
        let g = folded.as_ref().unwrap_or(g);
        // Values no output reads run nothing and take no memory (folding drops them already).
        let pruned = g.without_dead_nodes();
        let g = pruned.as_ref().unwrap_or(g);
        let gpu = &be.gpu;
        let external = external_inputs(g, opts)?;
        let lanes = be.gpu.adapter.broadcast_lanes();
        let views = Views::find_with(g, |c, _, rows| match &g.nodes[c].op {
            Op::RmsNorm { group, .. } => LowerCx::norm_reads_views(be.variants, *group, g.nodes[c].shape.iter().product()),
            Op::Attention(cfg) => LowerCx::attention_reads_kv_views(be.variants, lanes, cfg.head_dim, rows),
            Op::CausalConv1d { .. } => {
                LowerCx::conv1d_reads_views(be.variants, *g.nodes[c].shape.last().unwrap_or(&1), g.nodes[c].shape.iter().product())
            }
            _ => true,
        });
        let epilogues = Epilogues::find_for(g, |i| views.is_elided(i), be.variants.fuses_linears());
        let prologues = Prologues::find(g, be.variants.fuses_linears(), |i| views.is_elided(i));
        let stored = |w: usize| stored_dtype(g, weights, w);
        let pairs = GluPairs::find(g, &epilogues, be.variants.fuses_linears(), |a, b| stored(a).is_some() && stored(a) == stored(b));
        let alias_of: Vec<Option<usize>> = views
            .alias_of()
            .into_iter()
            .enumerate()
            .map(|(i, v)| v.or(epilogues.folded_into(i)).or(prologues.alias_of(i)).or(pairs.inside(i)))
            .collect();
        let fused = plan::Fused { late_reads: prologues.late_reads(), grown: epilogues.grown(g) };
        let mp: MemoryPlan = plan::plan_except(g, &external, &alias_of, &fused);
        check_slot_sizes(g, &mp, gpu.max_binding())?;
        let slots: Vec<wgpu::Buffer> = mp.slot_bytes.iter().map(|&b| be.pool.acquire(&gpu.device, b)).collect();
        let mut keep = vec![];
        let dummy = pool::create(&gpu.device, &gpu.counters, 16, pool::USAGE, "sgwam.dummy");
        keep.push(dummy.clone());
        let (locs, held) = place_nodes(be, g, weights, opts, &external, &alias_of, &mp, &slots, &mut keep)?;
        // Lowering.
        let mut cx = LowerCx {
            gpu,
            variants: be.variants,
            max_groups: gpu.limits.max_compute_workgroups_per_dimension,
            loop_budget: gpu.loop_budget(),
            dummy: &dummy,
            graph: g,
            views: &views,
            epilogues: &epilogues,
            prologues: &prologues,
            pairs: &pairs,
            current: 0,
            locs: &locs,
            out: vec![],
            x_textures: Default::default(),
            packed_textures: Default::default(),
            input_textures: Default::default(),
            setup: vec![],
            scratch: vec![],
        };
        let mut ops = vec![];
        for (i, node) in g.nodes.iter().enumerate() {
            // Aliases (elided slices, folded ops) run nothing of their own.
            if node.op.is_leaf() || matches!(node.op, Op::Reshape) || alias_of[i].is_some() {
                continue;
            }
            let shapes: Vec<&[usize]> = node.inputs.iter().map(|&j| g.nodes[j].shape.as_slice()).collect();
            let ins: Vec<&Loc> = node.inputs.iter().map(|&j| locs[j].as_ref().expect("inputs placed")).collect();
            let out = locs[i].as_ref().expect("computed values have a slot").buf().clone();
            cx.current = i;
            kernels::lower(&mut cx, node, &shapes, &ins, &out)?;
            let name: Arc<str> = node.name.as_str().into();
            ops.resize(cx.out.len(), (node.op.kind(), name));
        }
        let dispatches = cx.out;
        keep.extend(cx.scratch);
        if !cx.setup.is_empty() {
            let mut enc = gpu.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("sgwam.setup") });
            for c in cx.setup {
                Step::Copy(c).copy(&mut enc);
            }
            gpu.queue.submit([enc.finish()]);
        }
        let textures: Vec<wgpu::Texture> = cx
            .x_textures
            .into_values()
            .map(|t| t.texture)
            .chain(cx.packed_textures.into_values().chain(cx.input_textures.into_values()).map(|(t, _)| t))
            .collect();
        let texture_bytes: u64 = textures.iter().map(pool::texture_bytes).sum();
        let recorded = record(be, dispatches, &ops, &mut keep)?;
        let inputs = g
            .nodes
            .iter()
            .enumerate()
            .filter_map(|(i, node)| match &node.op {
                Op::Input { name } if !external.contains(&i) => Some((name.clone(), locs[i].as_ref().unwrap().buf().clone())),
                _ => None,
            })
            .collect();
        let (outputs, device_outputs) = outputs_of(be, g, &locs, opts)?;
        let timestamps = gpu.features.contains(wgpu::Features::TIMESTAMP_QUERY).then(|| {
            let usage = wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC;
            Timestamps {
                queries: gpu.device.create_query_set(&wgpu::QuerySetDescriptor {
                    label: Some("sgwam.timestamps"),
                    ty: wgpu::QueryType::Timestamp,
                    count: 2,
                }),
                resolve: pool::create(&gpu.device, &gpu.counters, 16, usage, "sgwam.timestamps.resolve"),
                staging: pool::create(
                    &gpu.device,
                    &gpu.counters,
                    16,
                    wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    "sgwam.timestamps.staging",
                ),
            }
        });
        gpu.check_fault("compiling a graph")?;
        let stats = PlanStats {
            dispatches: recorded.len(),
            copies: recorded.iter().filter(|r| r.step.is_copy()).count(),
            activation_slots: slots.len(),
            peak_activation_bytes: mp.peak_bytes() + texture_bytes,
            weight_bytes: held.iter().map(|w| w.bytes()).sum(),
            variants: be.variants.describe(),
        };
        Ok(WgpuExec {
            backend: be.clone(),
            graph: g.clone(),
            bound: opts.bound_inputs.iter().map(|(n, _)| n.clone()).collect(),
            device_outputs,
            inputs,
            id_limits: id_limits(g),
            recorded,
            outputs,
            slots,
            _weights: held,
            _keep: keep,
            _textures: textures,
            timestamps,
            stats,
        })
        .inspect(|e| gpu.counters.plan_alive(e.stats.peak_activation_bytes, true))
    }

    /// Fills every activation buffer with NaN, so a kernel that skips an
    /// element cannot pass a test by reading a stale value.
    pub fn poison(&self) {
        let gpu = &self.backend.gpu;
        for b in &self.slots {
            let words = vec![0x7fc0_0000u32; (b.size() / 4) as usize];
            gpu.queue.write_buffer(b, 0, bytemuck::cast_slice(&words));
        }
    }

    /// The device buffer of an output kept on the device (`CompileOptions::device_outputs`),
    /// valid until this executable runs again. Bind it as another graph's input.
    pub fn output_buffer(&self, name: &str) -> Option<wgpu::Buffer> {
        self.device_outputs.iter().find(|(n, _)| n == name).map(|(_, b)| b.clone())
    }

    pub fn counters(&self) -> DeviceCounters {
        self.backend.gpu.counters.snapshot()
    }
}

impl Executable for WgpuExec {
    fn device_counters(&self) -> Option<DeviceCounters> {
        Some(self.counters())
    }
    fn run(&mut self, inputs: &Tensors) -> Result<Tensors> {
        let gpu = self.backend.gpu.clone();
        // Shapes, dtypes, finiteness: the same checks as the CPU backend.
        check_inputs_except(&self.graph, inputs, &self.bound)?;
        for (name, rows) in &self.id_limits {
            let ids = inputs[name].i32()?;
            if let Some(&bad) = ids.iter().find(|&&t| t < 0 || t as usize >= *rows) {
                bail!(Input, "input {name}: id {bad} out of range for a table of {rows} rows");
            }
        }
        for (name, buf) in &self.inputs {
            let bytes = inputs[name].bytes();
            if !bytes.is_empty() {
                gpu.queue.write_buffer(buf, 0, bytes);
            }
            Counters::add(&gpu.counters.bytes_uploaded, bytes.len() as u64);
        }
        if let Some(profile) = gpu.counters.profile() {
            self.run_profiled(&profile)?;
        } else {
            self.submit_pass()?;
        }
        self.read_outputs()
    }
}

impl WgpuExec {
    /// Encodes the recorded commands (`encode_passes`), copies the outputs to their staging
    /// buffers, submits once and waits.
    fn submit_pass(&mut self) -> Result<()> {
        let gpu = self.backend.gpu.clone();
        let mut enc = gpu.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("sgwam.run") });
        let timed = self.timestamps.as_ref().filter(|_| gpu.counters.timing());
        {
            let timestamp_writes = timed.map(|t| wgpu::ComputePassTimestampWrites {
                query_set: &t.queries,
                beginning_of_pass_write_index: Some(0),
                end_of_pass_write_index: Some(1),
            });
            encode_passes(&mut enc, &self.recorded, timestamp_writes);
        }
        for o in &self.outputs {
            enc.copy_buffer_to_buffer(&o.src, 0, &o.staging, 0, o.bytes.next_multiple_of(4));
        }
        if let Some(t) = timed {
            enc.resolve_query_set(&t.queries, 0..2, &t.resolve, 0);
            enc.copy_buffer_to_buffer(&t.resolve, 0, &t.staging, 0, 16);
        }
        gpu.queue.submit([enc.finish()]);
        Counters::add(&gpu.counters.dispatches, self.recorded.len() as u64);
        Counters::add(&gpu.counters.submits, 1);
        for o in &self.outputs {
            o.staging.slice(..).map_async(wgpu::MapMode::Read, |_| {});
        }
        if let Some(t) = timed {
            t.staging.slice(..).map_async(wgpu::MapMode::Read, |_| {});
        }
        gpu.device
            .poll(wgpu::PollType::Wait { submission_index: None, timeout: None })
            .map_err(|e| Error::Device(format!("waiting for the graph run: {e}")))?;
        gpu.check_fault("running a graph")?;
        if let Some(t) = timed {
            let ticks: [u64; 2] = {
                let view = t.staging.get_mapped_range(..).map_err(|e| Error::Device(format!("reading the timestamps: {e:?}")))?;
                bytemuck::pod_read_unaligned(&view[..16])
            };
            t.staging.unmap();
            let ns = ticks[1].saturating_sub(ticks[0]) as f64 * gpu.queue.get_timestamp_period() as f64;
            Counters::add(&gpu.counters.gpu_ns, ns as u64);
        }
        Ok(())
    }

    /// As `submit_pass`, but each dispatch in a pass of its own with timestamps at both ends,
    /// submitted `PROFILE_BATCH` at a time; each one's time goes to `profile`.
    fn run_profiled(&mut self, profile: &crate::backend::KernelProfile) -> Result<()> {
        let gpu = self.backend.gpu.clone();
        let n = self.recorded.len().clamp(1, PROFILE_BATCH);
        let queries = gpu.device.create_query_set(&wgpu::QuerySetDescriptor {
            label: Some("sgwam.profile"),
            ty: wgpu::QueryType::Timestamp,
            count: 2 * n as u32,
        });
        let bytes = 16 * n as u64;
        let resolve = gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("sgwam.profile.resolve"),
            size: bytes,
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let staging = gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("sgwam.profile.staging"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let period = gpu.queue.get_timestamp_period() as f64;
        let batches: Vec<&[Recorded]> = if self.recorded.is_empty() { vec![&[]] } else { self.recorded.chunks(PROFILE_BATCH).collect() };
        let last = batches.len() - 1;
        for (b, batch) in batches.into_iter().enumerate() {
            let mut enc = gpu.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("sgwam.profile") });
            for (j, r) in batch.iter().enumerate() {
                // A copy gets an empty pass on each side: its time is the gap between them.
                if r.step.is_copy() {
                    let ts = |w: u32| wgpu::ComputePassTimestampWrites {
                        query_set: &queries,
                        beginning_of_pass_write_index: Some(w),
                        end_of_pass_write_index: None,
                    };
                    drop(enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: Some(r.kernel),
                        timestamp_writes: Some(ts(2 * j as u32)),
                    }));
                    r.step.copy(&mut enc);
                    drop(enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: Some(r.kernel),
                        timestamp_writes: Some(ts(2 * j as u32 + 1)),
                    }));
                    continue;
                }
                let timestamp_writes = Some(wgpu::ComputePassTimestampWrites {
                    query_set: &queries,
                    beginning_of_pass_write_index: Some(2 * j as u32),
                    end_of_pass_write_index: Some(2 * j as u32 + 1),
                });
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some(r.kernel), timestamp_writes });
                r.step.dispatch(&mut pass);
            }
            if b == last {
                for o in &self.outputs {
                    enc.copy_buffer_to_buffer(&o.src, 0, &o.staging, 0, o.bytes.next_multiple_of(4));
                }
            }
            let used = 2 * batch.len() as u32;
            if used > 0 {
                enc.resolve_query_set(&queries, 0..used, &resolve, 0);
                enc.copy_buffer_to_buffer(&resolve, 0, &staging, 0, 8 * used as u64);
            }
            gpu.queue.submit([enc.finish()]);
            Counters::add(&gpu.counters.dispatches, batch.len() as u64);
            Counters::add(&gpu.counters.submits, 1);
            if b == last {
                for o in &self.outputs {
                    o.staging.slice(..).map_async(wgpu::MapMode::Read, |_| {});
                }
            }
            if used > 0 {
                staging.slice(..8 * used as u64).map_async(wgpu::MapMode::Read, |_| {});
            }
            gpu.device
                .poll(wgpu::PollType::Wait { submission_index: None, timeout: None })
                .map_err(|e| Error::Device(format!("waiting for a profiled graph run: {e}")))?;
            gpu.check_fault("running a profiled graph")?;
            if used > 0 {
                let ticks: Vec<u64> = {
                    let view = staging
                        .get_mapped_range(..8 * used as u64)
                        .map_err(|e| Error::Device(format!("reading the profile timestamps: {e:?}")))?;
                    bytemuck::pod_collect_to_vec(&view[..])
                };
                staging.unmap();
                let mut sum = 0u64;
                for (j, r) in batch.iter().enumerate() {
                    let ns = (ticks[2 * j + 1].saturating_sub(ticks[2 * j]) as f64 * period) as u64;
                    profile.add(r.op, r.kernel, &r.node, ns);
                    sum += ns;
                }
                if gpu.counters.timing() {
                    Counters::add(&gpu.counters.gpu_ns, sum);
                }
            }
        }
        Ok(())
    }

    /// The outputs from their mapped staging buffers (after `submit_pass` or `run_profiled`).
    fn read_outputs(&mut self) -> Result<Tensors> {
        let gpu = self.backend.gpu.clone();
        let mut outs = Tensors::new();
        for o in &self.outputs {
            let t = {
                let view = o.staging.get_mapped_range(..).map_err(|e| Error::Device(format!("reading output {}: {e:?}", o.name)))?;
                let bytes = &view[..o.bytes as usize];
                match o.dtype {
                    DType::I32 => Tensor::new_i32(&o.shape, bytemuck::pod_collect_to_vec(bytes))?,
                    _ => Tensor::new(&o.shape, bytemuck::pod_collect_to_vec(bytes))?,
                }
            };
            o.staging.unmap();
            Counters::add(&gpu.counters.bytes_downloaded, o.bytes);
            outs.insert(o.name.clone(), t);
        }
        Ok(outs)
    }
}

/// The graph nodes of inputs bound to outside buffers (`CompileOptions::bound_inputs`): they get
/// no slot of their own. Each must be an input of the graph with a buffer large enough.
fn external_inputs(g: &Graph, opts: &CompileOptions) -> Result<Vec<usize>> {
    let mut external = vec![];
    for (name, buf) in &opts.bound_inputs {
        let Some((i, node)) = g.nodes.iter().enumerate().find(|(_, n)| matches!(&n.op, Op::Input { name: m } if m == name)) else {
            bail!(Input, "bound input {name} is not an input of this graph");
        };
        let need = (node.shape.iter().product::<usize>() * 4) as u64;
        if buf.size() < need {
            bail!(Input, "bound input {name} needs {need} bytes, its buffer has {}", buf.size());
        }
        external.push(i);
    }
    Ok(external)
}

/// Every activation slot must fit one storage binding; the error names the node.
fn check_slot_sizes(g: &Graph, mp: &MemoryPlan, max_binding: u64) -> Result<()> {
    for (i, node) in g.nodes.iter().enumerate() {
        if let Some(s) = mp.slot_of[i] {
            if mp.slot_bytes[s] > max_binding {
                bail!(
                    Device,
                    "{}: an activation of {:?} ({} bytes) exceeds the device's storage binding limit of {max_binding} bytes; tile this op",
                    node.name,
                    node.shape,
                    mp.slot_bytes[s]
                );
            }
        }
    }
    Ok(())
}

/// The dtype weight node `w` is stored in (its parts' where it stacks several, which agree), if
/// the store has it.
fn stored_dtype(g: &Graph, weights: &WeightStore, w: usize) -> Option<DType> {
    let Op::Weight { name, parts, .. } = &g.nodes[w].op else { return None };
    weights.get(parts.first().unwrap_or(name)).ok().map(|t| t.dtype)
}

/// Where every node's value lives: weights on the device in the layout their consumers read
/// (uploaded once per process), constants uploaded, bound inputs in their outside buffers,
/// reshapes aliasing their input, everything else in its planned slot. Returns the locations
/// and the weights held.
#[allow(clippy::too_many_arguments)]
fn place_nodes(
    be: &WgpuBackend,
    g: &Graph,
    weights: &WeightStore,
    opts: &CompileOptions,
    external: &[usize],
    alias_of: &[Option<usize>],
    mp: &MemoryPlan,
    slots: &[wgpu::Buffer],
    keep: &mut Vec<wgpu::Buffer>,
) -> Result<Placed> {
    let gpu = &be.gpu;
    let mut locs: Vec<Option<Loc>> = vec![None; g.nodes.len()];
    let mut held = vec![];
    for (i, node) in g.nodes.iter().enumerate() {
        locs[i] = match &node.op {
            Op::Weight { name, for_linear, parts } => {
                let w = &weights.resolve(name, parts)?;
                let layout = if *for_linear && kernels::linear::takes_textures(gpu, be.variants, g, i) {
                    Layout::LinearTex
                } else if *for_linear {
                    Layout::Linear
                } else if node.dtype == DType::F32 && w.dtype != DType::F32 {
                    Layout::Widened
                } else if w.shape.len() == 2 && w.dtype != DType::F32 {
                    Layout::Table
                } else {
                    Layout::Widened
                };
                let gw = be.weight(name, w, layout)?;
                held.push(gw.clone());
                Some(Loc::Weight(gw))
            }
            Op::Constant { data } => {
                let b = upload::upload_f32(gpu, data, &node.name)?;
                keep.push(b.clone());
                Some(Loc::Buf(b))
            }
            Op::Input { name } if external.contains(&i) => {
                opts.bound_inputs.iter().find(|(n, _)| n == name).map(|(_, b)| Loc::Buf(b.clone()))
            }
            // An elided slice reads its root in place (`views.rs`); a folded activation is its
            // linear's output (`epilogue.rs`); a folded modulate reads as its x (`prologue.rs`).
            _ if alias_of[i].is_some() => locs[alias_of[i].unwrap()].clone(),
            // A reshape aliases its input, weights and constants included.
            Op::Reshape => locs[node.inputs[0]].clone(),
            _ => mp.slot_of[i].map(|s| Loc::Buf(slots[s].clone())),
        };
    }
    Ok((locs, held))
}

/// Encodes the recorded commands: runs of dispatches in compute passes, with the copies between
/// them; the first pass writes the start timestamp and the last the end one.
fn encode_passes(enc: &mut wgpu::CommandEncoder, recorded: &[Recorded], timestamps: Option<wgpu::ComputePassTimestampWrites>) {
    let runs: Vec<&[Recorded]> = recorded.split(|r| r.step.is_copy()).collect();
    let last = runs.len() - 1;
    let mut copies = recorded.iter().filter(|r| r.step.is_copy());
    for (i, run) in runs.iter().enumerate() {
        if i > 0 {
            copies.next().expect("one copy between runs").step.copy(enc);
        }
        // Empty runs (copies back to back) need no pass, except to carry a timestamp.
        let ts = timestamps.as_ref().filter(|_| i == 0 || i == last).map(|t| wgpu::ComputePassTimestampWrites {
            query_set: t.query_set,
            beginning_of_pass_write_index: if i == 0 { t.beginning_of_pass_write_index } else { None },
            end_of_pass_write_index: if i == last { t.end_of_pass_write_index } else { None },
        });
        if run.is_empty() && ts.is_none() {
            continue;
        }
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("sgwam.graph"), timestamp_writes: ts });
        for r in *run {
            r.step.dispatch(&mut pass);
        }
    }
}

/// Records the commands: for each dispatch one 256-byte parameter block in one uniform buffer
/// (written once), the pipeline, and a bind group; copies as they are.
fn record(
    be: &WgpuBackend,
    commands: Vec<kernels::Command>,
    ops: &[(&'static str, Arc<str>)],
    keep: &mut Vec<wgpu::Buffer>,
) -> Result<Vec<Recorded>> {
    let gpu = &be.gpu;
    let align = (gpu.limits.min_uniform_buffer_offset_alignment as u64).max(256);
    let n_dispatch = commands.iter().filter(|c| matches!(c, kernels::Command::Dispatch(_))).count();
    let params_buf = pool::create(
        &gpu.device,
        &gpu.counters,
        (n_dispatch as u64).max(1) * align,
        wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        "sgwam.params",
    );
    let mut pbytes = vec![0u8; n_dispatch * align as usize];
    let dispatches = commands.iter().filter_map(|c| if let kernels::Command::Dispatch(d) = c { Some(d) } else { None });
    for (i, d) in dispatches.enumerate() {
        let o = i * align as usize;
        pbytes[o..o + 256].copy_from_slice(bytemuck::cast_slice(&d.params.words));
    }
    if !pbytes.is_empty() {
        gpu.queue.write_buffer(&params_buf, 0, &pbytes);
        Counters::add(&gpu.counters.bytes_uploaded, pbytes.len() as u64);
    }
    keep.push(params_buf.clone());
    let mut recorded = Vec::with_capacity(commands.len());
    let mut block = 0u64;
    for (i, c) in commands.into_iter().enumerate() {
        let (op, node) = ops[i].clone();
        let d = match c {
            kernels::Command::Copy(copy) => {
                recorded.push(Recorded { step: Step::Copy(copy), op, kernel: "copy_to_texture", node });
                continue;
            }
            kernels::Command::Blocks(copy) => {
                recorded.push(Recorded { step: Step::Blocks(copy), op, kernel: "copy_blocks", node });
                continue;
            }
            kernels::Command::Dispatch(d) => d,
        };
        let pipeline = be.pipelines.get(gpu, &d.key)?;
        let layout = pipeline.get_bind_group_layout(0);
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: &params_buf,
                offset: block * align,
                size: std::num::NonZeroU64::new(256),
            }),
        }];
        block += 1;
        for (b, buf) in &d.binds {
            entries.push(wgpu::BindGroupEntry { binding: *b, resource: buf.as_entire_binding() });
        }
        for (b, view) in &d.textures {
            entries.push(wgpu::BindGroupEntry { binding: *b, resource: wgpu::BindingResource::TextureView(view) });
        }
        let bind_group = gpu.scoped(&format!("binding {}", d.key.entry), || {
            gpu.device.create_bind_group(&wgpu::BindGroupDescriptor { label: Some(d.key.entry.name()), layout: &layout, entries: &entries })
        })?;
        Counters::add(&gpu.counters.bind_groups_created, 1);
        recorded.push(Recorded { step: Step::Dispatch { pipeline, bind_group, groups: d.groups }, op, kernel: d.key.entry.name(), node });
    }
    Ok(recorded)
}

/// (input name, table rows) for ids that feed a gather: checked on the host before a run.
fn id_limits(g: &Graph) -> Vec<(String, usize)> {
    let mut out = vec![];
    for node in &g.nodes {
        if let Op::Gather = node.op {
            if let Op::Input { name } = &g.nodes[node.inputs[1]].op {
                out.push((name.clone(), g.nodes[node.inputs[0]].shape[0]));
            }
        }
    }
    out
}

/// The outputs read back (each with its staging buffer) and those left on the device.
fn outputs_of(be: &WgpuBackend, g: &Graph, locs: &[Option<Loc>], opts: &CompileOptions) -> Result<(Vec<Output>, DeviceOutputs)> {
    let gpu = &be.gpu;
    let mut outputs = vec![];
    let mut device_outputs = vec![];
    for (name, id) in &g.outputs {
        let node = &g.nodes[*id];
        let on_device = opts.device_outputs.contains(name);
        let src = match locs[*id].as_ref() {
            Some(Loc::Buf(b)) => b.clone(),
            _ if on_device => bail!(Unsupported, "device output {name} must be a computed value"),
            _ => bail!(Unsupported, "output {name} is a weight; outputs must be computed values"),
        };
        if on_device {
            device_outputs.push((name.clone(), src));
            continue;
        }
        let bytes = (node.shape.iter().product::<usize>() * 4) as u64;
        let staging = pool::create(
            &gpu.device,
            &gpu.counters,
            bytes.max(4).next_multiple_of(4),
            wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            "sgwam.staging",
        );
        outputs.push(Output { name: name.clone(), shape: node.shape.clone(), dtype: node.dtype, src, staging, bytes });
    }
    Ok((outputs, device_outputs))
}
