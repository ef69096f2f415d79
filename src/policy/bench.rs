//! `sgwam bench`: load a bundle, warm it up, run N inferences and report what a control step
//! costs: per-stage wall time (median, p90) and device time where the adapter has timestamp
//! queries, device work per chunk and per denoising step, the memory the compiled plans hold,
//! and the time spent compiling pipelines. Optionally the CPU reference on the same bundle and
//! observation in the same process, for the speed ratio.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;

use super::{InferOptions, Observation, Policy};
use crate::backend::{Backend, DeviceCounters, MemoryStats};
use crate::bail;
use crate::error::Result;
use crate::sampler::{Mode, SamplerLoop};

/// What to measure.
#[derive(Clone, Debug)]
pub struct BenchOptions {
    pub mode: Option<Mode>,
    pub steps: Option<usize>,
    pub guidance_scale: Option<f32>,
    pub sampler_loop: Option<SamplerLoop>,
    /// Timed inferences after the warm-up.
    pub iters: usize,
    /// Then as many again with each dispatch timed (`Backend::profile_kernels`).
    pub profile: bool,
}

/// One stage over the timed inferences.
#[derive(Clone, Debug, Serialize)]
pub struct StageStats {
    pub median_ms: f64,
    pub p90_ms: f64,
    /// Device time (timestamp queries), where the adapter has them.
    pub gpu_median_ms: Option<f64>,
    /// Device work of one call's stage (the last timed call).
    pub dispatches: u64,
    pub submits: u64,
    pub bytes_up: u64,
    pub bytes_down: u64,
}

/// Device work of a stretch.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct Work {
    pub dispatches: u64,
    pub submits: u64,
    pub bytes_up: u64,
    pub bytes_down: u64,
}

impl From<DeviceCounters> for Work {
    fn from(c: DeviceCounters) -> Work {
        Work { dispatches: c.dispatches, submits: c.submits, bytes_up: c.bytes_uploaded, bytes_down: c.bytes_downloaded }
    }
}

/// `sgwam bench --json`.
#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    pub device: String,
    pub bundle: String,
    pub mode: String,
    pub steps: usize,
    pub cfg: f32,
    pub sampler_loop: String,
    pub iters: usize,
    pub load_ms: f64,
    /// The warm-up call (the first inference: every graph compiled and run once).
    pub warm_up_ms: f64,
    /// Pipeline (shader) compilation during load and warm-up.
    pub compile_ms: f64,
    pub pipelines_compiled: u64,
    /// Per stage, plus `total` (the sum of the stages of a call).
    pub stages: BTreeMap<String, StageStats>,
    pub per_chunk: Work,
    /// Per denoising step: the host loop's per-step traffic, or the device loop's dispatches / N
    /// (it uploads, submits and reads back once per chunk).
    pub per_step: Work,
    pub memory: MemoryStats,
    /// Per component: bytes on disk, on the device, peak activations (`Policy::memory_report`).
    pub components: Vec<super::memory::ComponentMemory>,
    pub text_encoder_evicted: bool,
    /// The process's peak resident set after the run (Linux).
    pub peak_rss_bytes: Option<u64>,
    /// Median total of the CPU reference on the same bundle and observation, when asked for.
    pub cpu_reference: Option<CpuReference>,
    /// Device time per stage, op and kernel over the profiled calls (summed over `iters` calls),
    /// when asked for and the backend can time dispatches.
    pub kernels: Option<Vec<crate::backend::KernelTime>>,
    /// With `profile`: dispatches and device time per block (a DiT block, an action-expert
    /// block, a Qwen3.5 layer), summed over the profiled calls.
    pub blocks: Option<Vec<crate::backend::BlockTime>>,
}

#[derive(Clone, Debug, Serialize)]
pub struct CpuReference {
    pub stages_median_ms: BTreeMap<String, f64>,
    /// CPU time / this backend's time, per stage (> 1: this backend is faster): the median of
    /// the ratios of calls taken back to back.
    pub speedup: BTreeMap<String, f64>,
}

/// The random-init bundle of a preset, written once under the user's cache directory (`tiny` is
/// the built-in one).
pub fn preset_bundle(preset: &str) -> Result<PathBuf> {
    if preset == "tiny" {
        return super::builtin::tiny_bundle();
    }
    if !crate::bundle::presets::PRESETS.contains(&preset) {
        bail!(Input, "unknown preset {preset:?} (presets: {})", crate::bundle::presets::PRESETS.join(", "));
    }
    let base = std::env::var_os("XDG_CACHE_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
        .unwrap_or_else(std::env::temp_dir);
    let dir = base.join("sgwam").join(format!("bench-{preset}-v{}-r{}", env!("CARGO_PKG_VERSION"), super::builtin::CACHED_BUNDLE_REVISION));
    if dir.join(crate::bundle::manifest::MANIFEST_FILE).is_file() {
        return Ok(dir);
    }
    eprintln!("sgwam: writing a random-init {preset} bundle to {}", dir.display());
    let specs = super::params::param_specs(preset)?;
    let opts = crate::bundle::init::InitOptions {
        preset: preset.into(),
        created_by: format!("sgwam bench --preset {preset}"),
        force: true,
        ..Default::default()
    };
    crate::bundle::init::write_random_bundle(&dir, &specs, &opts)?;
    Ok(dir)
}

/// The built-in test frame per view, a zero state and a fixed instruction.
pub fn test_observation(p: &Policy) -> Observation {
    let images = p.bundle.cameras().iter().enumerate().map(|(i, c)| (c.clone(), super::builtin::test_image(i))).collect();
    Observation { images, state: vec![0.0; p.bundle.dims.state_dim], instruction: "put the red block in the bowl".into() }
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    let i = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1;
    sorted[i]
}

fn sorted(mut v: Vec<f64>) -> Vec<f64> {
    v.sort_by(|a, b| a.total_cmp(b));
    v
}

/// Per stage: the wall times and device times of the timed calls.
#[derive(Default)]
struct Samples {
    order: Vec<String>,
    wall: BTreeMap<String, Vec<f64>>,
    gpu: BTreeMap<String, Vec<f64>>,
    work: BTreeMap<String, Work>,
}

impl Samples {
    fn add(&mut self, chunk: &super::ActionChunk, timed_device: bool) {
        let mut total = 0.0;
        for (k, v) in &chunk.timings {
            if !self.order.iter().any(|o| o == k) {
                self.order.push(k.to_string());
            }
            self.wall.entry(k.to_string()).or_default().push(*v);
            total += v;
        }
        self.wall.entry("total".into()).or_default().push(total);
        let mut gpu_total = 0.0;
        for (k, c) in &chunk.stage_counters {
            if timed_device {
                self.gpu.entry(k.to_string()).or_default().push(c.gpu_ns as f64 / 1e6);
                gpu_total += c.gpu_ns as f64 / 1e6;
            }
            self.work.insert(k.to_string(), Work::from(*c));
        }
        if timed_device {
            self.gpu.entry("total".into()).or_default().push(gpu_total);
        }
        if let Some(c) = chunk.per_chunk {
            self.work.insert("total".into(), c.into());
        }
    }

    fn stats(&self) -> BTreeMap<String, StageStats> {
        self.wall
            .iter()
            .map(|(k, v)| {
                let v = sorted(v.clone());
                let w = self.work.get(k).copied().unwrap_or_default();
                let gpu = self.gpu.get(k).map(|g| percentile(&sorted(g.clone()), 0.5));
                let s = StageStats {
                    median_ms: percentile(&v, 0.5),
                    p90_ms: percentile(&v, 0.9),
                    gpu_median_ms: gpu,
                    dispatches: w.dispatches,
                    submits: w.submits,
                    bytes_up: w.bytes_up,
                    bytes_down: w.bytes_down,
                };
                (k.clone(), s)
            })
            .collect()
    }
}

fn infer_options(o: &BenchOptions) -> InferOptions {
    InferOptions {
        mode: o.mode,
        num_steps: o.steps,
        guidance_scale: o.guidance_scale,
        seed: Some(0),
        sampler_loop: o.sampler_loop,
        ..Default::default()
    }
}

/// The total of each stage's wall time in one call, and "total".
fn stage_times(chunk: &super::ActionChunk) -> BTreeMap<String, f64> {
    let mut m: BTreeMap<String, f64> = chunk.timings.iter().map(|(k, v)| (k.to_string(), *v)).collect();
    m.insert("total".into(), chunk.timings.iter().map(|(_, v)| v).sum());
    m
}

/// The CPU reference's calls paired with this backend's: each CPU call runs right after a timed
/// call, and per stage the ratio is the median of the per-pair ratios (the machine's speed drifts,
/// a pair taken back to back sees the same speed).
struct CpuPairs {
    policy: Policy,
    opts: InferOptions,
    cpu: BTreeMap<String, Vec<f64>>,
    ratio: BTreeMap<String, Vec<f64>>,
}

impl CpuPairs {
    fn pair(&mut self, obs: &Observation, this: &super::ActionChunk) -> Result<()> {
        let c = stage_times(&self.policy.infer(obs, &self.opts)?);
        let t = stage_times(this);
        for (k, cv) in c {
            if let Some(tv) = t.get(&k) {
                self.ratio.entry(k.clone()).or_default().push(cv / tv);
            }
            self.cpu.entry(k).or_default().push(cv);
        }
        Ok(())
    }
    fn report(self) -> CpuReference {
        let med = |v: &Vec<f64>| percentile(&sorted(v.clone()), 0.5);
        CpuReference {
            stages_median_ms: self.cpu.iter().map(|(k, v)| (k.clone(), med(v))).collect(),
            speedup: self.ratio.iter().map(|(k, v)| (k.clone(), med(v))).collect(),
        }
    }
}

/// Loads `dir` on `backend`, warms up and times `opts.iters` calls; with `cpu_reference` also
/// the CPU reference backend, one call right after each timed call (`CpuPairs`).
pub fn bench(dir: &Path, backend: Box<dyn Backend>, opts: &BenchOptions, cpu_reference: bool) -> Result<BenchReport> {
    if opts.iters == 0 {
        bail!(Input, "bench: --iters must be at least 1");
    }
    let timed_device = backend.time_device(true);
    let c0 = backend.device_counters().unwrap_or_default();
    let t = Instant::now();
    let mut policy = Policy::load(dir, backend)?;
    let load_ms = t.elapsed().as_secs_f64() * 1e3;
    let obs = test_observation(&policy);
    let o = infer_options(opts);
    let t = Instant::now();
    let first = policy.warm_up(&obs, &o)?;
    let warm_up_ms = t.elapsed().as_secs_f64() * 1e3;
    let compiled = policy.backend.device_counters().unwrap_or_default() - c0;
    let mut pairs = if cpu_reference {
        let mut cpu = Policy::load(dir, Box::new(crate::backend::cpu::CpuBackend))?;
        let co = InferOptions { sampler_loop: None, ..o.clone() };
        cpu.warm_up(&obs, &co)?;
        Some(CpuPairs { policy: cpu, opts: co, cpu: BTreeMap::new(), ratio: BTreeMap::new() })
    } else {
        None
    };
    let mut samples = Samples::default();
    let mut last = first;
    for _ in 0..opts.iters {
        last = policy.infer(&obs, &o)?;
        samples.add(&last, timed_device);
        if let Some(p) = pairs.as_mut() {
            p.pair(&obs, &last)?;
        }
    }
    let stages = samples.stats();
    let (kernels, blocks) = match opts.profile {
        true => profile_calls(&mut policy, &obs, &o, opts.iters)?.unzip(),
        false => (None, None),
    };
    let cpu = pairs.map(CpuPairs::report);
    Ok(BenchReport {
        device: policy.backend_name(),
        bundle: dir.display().to_string(),
        mode: last.mode.to_string(),
        steps: last.action_passes,
        cfg: opts.guidance_scale.unwrap_or(policy.bundle.sampler.guidance_scale),
        sampler_loop: last.sampler_loop.to_string(),
        iters: opts.iters,
        load_ms,
        warm_up_ms,
        compile_ms: compiled.pipeline_compile_ns as f64 / 1e6,
        pipelines_compiled: compiled.pipelines_compiled,
        stages,
        per_chunk: last.per_chunk.map(Work::from).unwrap_or_default(),
        per_step: last.per_step.map(Work::from).unwrap_or_default(),
        memory: policy.backend.memory_stats().unwrap_or_default(),
        components: policy.memory_report(),
        text_encoder_evicted: policy.evicts_text_encoder(),
        peak_rss_bytes: super::memory::peak_rss_bytes(),
        cpu_reference: cpu,
        kernels,
        blocks,
    })
}

/// `iters` more calls with each dispatch timed, attributed to the stage running it; None where
/// the backend cannot time dispatches. Separate from the timed calls: profiling serializes the
/// dispatches, so it changes what it measures.
fn profile_calls(
    policy: &mut Policy,
    obs: &Observation,
    o: &InferOptions,
    iters: usize,
) -> Result<Option<(Vec<crate::backend::KernelTime>, Vec<crate::backend::BlockTime>)>> {
    let profile = crate::backend::KernelProfile::default();
    if !policy.backend.profile_kernels(Some(profile.clone())) {
        return Ok(None);
    }
    let hook = profile.clone();
    policy.on_stage(move |stage| hook.set_section(stage));
    let r = (0..iters).try_for_each(|_| policy.infer(obs, o).map(drop));
    policy.backend.profile_kernels(None);
    policy.clear_on_stage();
    r?;
    Ok(Some((profile.take(), profile.take_blocks())))
}

impl BenchReport {
    /// The human-readable report.
    pub fn print(&self) {
        println!("sgwam bench: {} on {}", self.bundle, self.device);
        println!(
            "{} mode, {} steps, cfg {}, {} loop; {} timed calls after a warm-up",
            self.mode, self.steps, self.cfg, self.sampler_loop, self.iters
        );
        println!(
            "load {:.0} ms, warm-up call {:.0} ms, pipeline compilation {:.0} ms ({} pipelines)",
            self.load_ms, self.warm_up_ms, self.compile_ms, self.pipelines_compiled
        );
        println!(
            "{:<9} {:>10} {:>10} {:>10} {:>10} {:>8} {:>11} {:>11}",
            "stage", "median ms", "p90 ms", "gpu ms", "dispatches", "submits", "bytes up", "bytes down"
        );
        let mut names: Vec<&String> = self.stages.keys().filter(|k| *k != "total").collect();
        let rank = |k: &str| ["planner", "text", "vae", "video", "actions", "joint", "decode"].iter().position(|s| *s == k).unwrap_or(99);
        names.sort_by_key(|k| rank(k));
        let total = "total".to_string();
        names.push(&total);
        for k in names {
            let s = &self.stages[k];
            let gpu = s.gpu_median_ms.map(|g| format!("{g:.2}")).unwrap_or_else(|| "-".into());
            println!(
                "{:<9} {:>10.2} {:>10.2} {:>10} {:>10} {:>8} {:>11} {:>11}",
                k, s.median_ms, s.p90_ms, gpu, s.dispatches, s.submits, s.bytes_up, s.bytes_down
            );
        }
        let w = |w: &Work| format!("{} dispatches, {} submits, {} B up, {} B down", w.dispatches, w.submits, w.bytes_up, w.bytes_down);
        println!("per chunk: {}", w(&self.per_chunk));
        println!("per step:  {}", w(&self.per_step));
        let m = &self.memory;
        println!(
            "memory: weights {:.1} MiB, activations {:.1} MiB live (peak {:.1} MiB, largest plan {:.1} MiB)",
            m.weight_bytes as f64 / 1048576.0,
            m.activation_bytes as f64 / 1048576.0,
            m.peak_activation_bytes as f64 / 1048576.0,
            m.largest_plan_bytes as f64 / 1048576.0
        );
        print!(
            "per component (text encoder {} after use):\n{}",
            if self.text_encoder_evicted { "evicted" } else { "kept" },
            super::memory::format_memory_table(&self.components)
        );
        if let Some(r) = self.peak_rss_bytes {
            println!("peak RSS {:.1} MiB", r as f64 / 1048576.0);
        }
        if let Some(c) = &self.cpu_reference {
            let r: Vec<String> = c.speedup.iter().map(|(k, v)| format!("{k} {v:.2}×")).collect();
            println!("vs the CPU reference (cpu time / this time, median over back-to-back pairs): {}", r.join(", "));
        }
        if let Some(k) = &self.kernels {
            println!("device time per call by stage, op and kernel (each dispatch timed alone, {} calls):", self.iters);
            print!("{}", crate::backend::profile::format_profile(k, self.iters));
        }
        if let Some(b) = &self.blocks {
            println!("dispatches and device time per block ({} calls):", self.iters);
            print!("{}", crate::backend::profile::format_blocks(b, self.iters));
        }
    }
}
