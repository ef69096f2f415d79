//! Adapter selection and device creation. Hardware GPUs first, then CPU
//! adapters (lavapipe); `--device` / `SGWAM_DEVICE` picks by index or name.
//! The device is created with the adapter's own limits and whichever of our
//! optional features it has; errors are captured, never panics.

use std::sync::{Arc, Mutex};

use super::counters::Counters;
use super::variants::Variants;
use crate::bail;
use crate::error::{Error, Result};

/// One adapter as `sgwam devices` shows it.
#[derive(Clone, Debug)]
pub struct AdapterSummary {
    pub index: usize,
    pub name: String,
    pub backend: String,
    pub device_type: wgpu::DeviceType,
    pub driver: String,
    pub features: Vec<&'static str>,
    pub max_storage_binding: u64,
    pub max_buffer: u64,
    pub max_workgroup_invocations: u32,
    pub max_workgroup_storage: u32,
    pub max_workgroups_per_dim: u32,
    pub subgroup_size: (u32, u32),
    /// rgba32float and rgba32uint can be read-only storage textures (the texture linears).
    pub storage_read_textures: bool,
}

impl AdapterSummary {
    /// The subgroup size of the CPU-adapter kernels built on subgroup broadcasts, where the
    /// adapter's subgroups are exactly one of the sizes they are written for: 8 (llvmpipe with
    /// 256-bit vectors) or 16 (llvmpipe with `LP_NATIVE_VECTOR_WIDTH=512`). Their unrolled steps
    /// over the lanes are pipeline-constant branches (`LANES`), so they cannot follow a size
    /// chosen at run time.
    pub fn broadcast_lanes(&self) -> Option<u32> {
        match self.subgroup_size {
            (8, 8) => Some(8),
            (16, 16) => Some(16),
            _ => None,
        }
    }
    /// What the texture linears need of the adapter: subgroups of 8 or 16 (`broadcast_lanes`)
    /// and read-only rgba32 storage textures.
    pub fn supports_texture_linears(&self) -> bool {
        self.broadcast_lanes().is_some() && self.storage_read_textures
    }
}

/// Asks llvmpipe (lavapipe, the CPU adapter) for 512-bit vectors where the CPU has AVX-512 and
/// the user has not chosen: sets `LP_NATIVE_VECTOR_WIDTH=512` unless that variable is set
/// (`LP_NATIVE_VECTOR_WIDTH=256` keeps Mesa's default), and Mesa's shader cache to a folder of
/// its own unless one is chosen. Mesa defaults to 256 bits; at 512 its
/// subgroups are 16 lanes, which the CPU-adapter kernels are written for as well
/// (`AdapterSummary::broadcast_lanes`), and on a CPU that executes 512-bit vectors at full width
/// (Zen 5) each instruction does twice the work: the full-size planner ran 2x faster
/// (docs/torch_compare.md). Returns the width it set, if it set one. GPUs are not affected.
///
/// It changes the process environment, so the binaries call it first thing in `main`, before any
/// thread starts (C code such as the Vulkan driver reads the environment without Rust's lock)
/// and before the first adapter is made (llvmpipe reads the variable once).
pub fn prefer_wide_cpu_vectors() -> Option<u32> {
    if std::env::var_os("LP_NATIVE_VECTOR_WIDTH").is_some() || !cpu_has_avx512() {
        return None;
    }
    std::env::set_var("LP_NATIVE_VECTOR_WIDTH", "512");
    // Mesa 22.3's shader cache key leaves the vector width out, so code compiled at 256 bits
    // would be loaded at 512 (a kernel forced to 8 lanes passed at 512 with the cache on and
    // failed with it off): the wide code gets a cache folder of its own.
    let base = std::env::var_os("XDG_CACHE_HOME")
        .map(std::path::PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| std::path::PathBuf::from(h).join(".cache")));
    let chosen =
        ["MESA_SHADER_CACHE_DIR", "MESA_GLSL_CACHE_DIR", "MESA_SHADER_CACHE_DISABLE"].iter().any(|v| std::env::var_os(v).is_some());
    match base {
        Some(base) if !chosen => std::env::set_var("MESA_SHADER_CACHE_DIR", base.join("mesa_shader_cache_lp512")),
        None if !chosen => std::env::set_var("MESA_SHADER_CACHE_DISABLE", "true"),
        _ => {}
    }
    Some(512)
}

fn cpu_has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

fn instance() -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    if std::env::var_os("WGPU_BACKEND").is_none() {
        desc.backends = wgpu::Backends::PRIMARY;
    }
    wgpu::Instance::new(desc)
}

fn rank(t: wgpu::DeviceType) -> u8 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

/// Adapters in preference order (hardware first).
fn sorted_adapters(inst: &wgpu::Instance) -> Vec<wgpu::Adapter> {
    let mut v = pollster::block_on(inst.enumerate_adapters(wgpu::Backends::all()));
    v.sort_by_key(|a| rank(a.get_info().device_type));
    v
}

pub const OPTIONAL_FEATURES: [(&str, wgpu::Features); 5] = [
    ("SHADER_F16", wgpu::Features::SHADER_F16),
    ("SUBGROUP", wgpu::Features::SUBGROUP),
    ("TIMESTAMP_QUERY", wgpu::Features::TIMESTAMP_QUERY),
    ("TIMESTAMP_QUERY_INSIDE_PASSES", wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES),
    ("PIPELINE_CACHE", wgpu::Features::PIPELINE_CACHE),
];

fn summary(index: usize, a: &wgpu::Adapter) -> AdapterSummary {
    let info = a.get_info();
    let f = a.features();
    let l = a.limits();
    AdapterSummary {
        index,
        name: info.name.clone(),
        backend: format!("{:?}", info.backend),
        device_type: info.device_type,
        driver: format!("{} {}", info.driver, info.driver_info),
        features: OPTIONAL_FEATURES.iter().filter(|(_, x)| f.contains(*x)).map(|(n, _)| *n).collect(),
        max_storage_binding: l.max_storage_buffer_binding_size,
        max_buffer: l.max_buffer_size,
        max_workgroup_invocations: l.max_compute_invocations_per_workgroup,
        max_workgroup_storage: l.max_compute_workgroup_storage_size,
        max_workgroups_per_dim: l.max_compute_workgroups_per_dimension,
        subgroup_size: (info.subgroup_min_size, info.subgroup_max_size),
        storage_read_textures: [wgpu::TextureFormat::Rgba32Float, wgpu::TextureFormat::Rgba32Uint].iter().all(|&t| {
            let ff = a.get_texture_format_features(t);
            ff.allowed_usages.contains(wgpu::TextureUsages::STORAGE_BINDING)
                && ff
                    .flags
                    .contains(wgpu::TextureFormatFeatureFlags::STORAGE_READ_ONLY | wgpu::TextureFormatFeatureFlags::STORAGE_WRITE_ONLY)
        }),
    }
}

pub fn list_adapters() -> Vec<AdapterSummary> {
    sorted_adapters(&instance()).iter().enumerate().map(|(i, a)| summary(i, a)).collect()
}

/// A device ready to run graphs, with its chosen kernel variants and counters.
pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub adapter: AdapterSummary,
    pub features: wgpu::Features,
    pub limits: wgpu::Limits,
    pub variants: Variants,
    pub counters: Arc<Counters>,
    /// First uncaptured error or device loss, reported by the next operation.
    pub fault: Arc<Mutex<Option<String>>>,
    /// Compiled pipelines kept across processes, where the adapter has `PIPELINE_CACHE`.
    pub pipeline_cache: Option<DiskPipelineCache>,
    /// Bytes written through the queue (weight uploads) since the last flush: wgpu keeps each
    /// write in a staging copy until a submission completes, so uploads flush every
    /// `STAGING_FLUSH_BYTES` to keep the host copy bounded (`Gpu::staged`).
    staged_bytes: std::sync::atomic::AtomicU64,
}

/// Staging memory an upload may pile up before it is flushed to the device.
pub const STAGING_FLUSH_BYTES: u64 = 256 << 20;

/// wgpu's pipeline cache backed by a file in the user's cache directory
/// (`…/sgwam/pipelines/<adapter>-<driver hash>.bin`), keyed by adapter and driver so another
/// driver never reads it; safe to delete (a missing or stale file is an empty cache: wgpu checks
/// the data's header and falls back). `SGWAM_NO_PIPELINE_CACHE=1` turns it off.
pub struct DiskPipelineCache {
    pub cache: wgpu::PipelineCache,
    pub path: std::path::PathBuf,
    /// Bytes read at open (0: a cold cache).
    pub loaded_bytes: usize,
}

impl DiskPipelineCache {
    fn open(device: &wgpu::Device, info: &wgpu::AdapterInfo) -> Option<Self> {
        if std::env::var_os("SGWAM_NO_PIPELINE_CACHE").is_some_and(|v| v == "1") {
            return None;
        }
        let key = wgpu::util::pipeline_cache_key(info)?;
        let base = std::env::var_os("XDG_CACHE_HOME")
            .map(std::path::PathBuf::from)
            .or_else(|| std::env::var_os("HOME").map(|h| std::path::PathBuf::from(h).join(".cache")))?;
        // The driver and its version are part of the key: FNV-1a of the driver strings, and of the
        // adapter's name, which tells llvmpipe's vector width ("256 bits", "512 bits": code
        // compiled for one is no use to the other).
        let driver = format!("{} {} {} {}", info.name, info.driver, info.driver_info, env!("CARGO_PKG_VERSION"));
        let h = driver.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3));
        let path = base.join("sgwam").join("pipelines").join(format!("{key}-{h:016x}.bin"));
        let data = std::fs::read(&path).ok();
        // SAFETY: the data was written by `persist` from `PipelineCache::get_data` of a device of
        // this adapter and driver (the file name says so); wgpu validates its header and, with
        // `fallback`, starts empty when it does not match.
        let cache = unsafe {
            device.create_pipeline_cache(&wgpu::PipelineCacheDescriptor {
                label: Some("sgwam.pipelines"),
                data: data.as_deref(),
                fallback: true,
            })
        };
        Some(DiskPipelineCache { cache, path, loaded_bytes: data.map_or(0, |d| d.len()) })
    }

    /// Writes the cache's data (to a temporary file, then renamed over the old one).
    pub fn persist(&self) -> Result<usize> {
        let Some(data) = self.cache.get_data() else { return Ok(0) };
        let io = |e: std::io::Error| Error::Device(format!("writing the pipeline cache {}: {e}", self.path.display()));
        if let Some(dir) = self.path.parent() {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        static WRITES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = WRITES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let tmp = self.path.with_extension(format!("tmp{}.{n}", std::process::id()));
        std::fs::write(&tmp, &data).map_err(io)?;
        std::fs::rename(&tmp, &self.path).map_err(io)?;
        Ok(data.len())
    }
}

impl Gpu {
    /// Records `bytes` just written through the queue; past `STAGING_FLUSH_BYTES` submits
    /// nothing and waits, which runs the pending copies and frees their staging buffers.
    pub fn staged(&self, bytes: u64) {
        use std::sync::atomic::Ordering::Relaxed;
        if self.staged_bytes.fetch_add(bytes, Relaxed) + bytes >= STAGING_FLUSH_BYTES {
            self.staged_bytes.store(0, Relaxed);
            self.queue.submit(std::iter::empty());
            // A lost device reports itself at the next graph run (`fault`).
            let _ = self.device.poll(wgpu::PollType::Wait { submission_index: None, timeout: None });
        }
    }

    /// Loop iterations one shader invocation may run in total before the driver silently ends
    /// its loops: gallivm (llvmpipe, lavapipe) stops every loop of a shader once 65535
    /// iterations have run, counted together over all its loops (`LP_MAX_TGSI_LOOP_ITERATIONS`),
    /// and the kernel then writes wrong values without any error. None on other drivers.
    pub fn loop_budget(&self) -> Option<u64> {
        let a = &self.adapter;
        let gallivm = a.name.to_lowercase().contains("llvmpipe") || a.driver.to_lowercase().contains("llvmpipe");
        gallivm.then_some(65_535)
    }

    /// Opens the adapter chosen by `selector` (index or case-insensitive name
    /// substring), else `SGWAM_DEVICE`, else the best one.
    pub fn open(selector: Option<&str>) -> Result<Arc<Gpu>> {
        let inst = instance();
        let adapters = sorted_adapters(&inst);
        if adapters.is_empty() {
            bail!(
                Device,
                "no GPU adapter found (no Vulkan/Metal/DX12 device). On a CPU-only Linux machine install lavapipe: apt-get install -y mesa-vulkan-drivers libvulkan1"
            );
        }
        let env = std::env::var("SGWAM_DEVICE").ok();
        let sel = selector.map(String::from).or(env);
        let idx = match sel.as_deref() {
            None | Some("") => 0,
            Some(s) => {
                if let Ok(i) = s.parse::<usize>() {
                    if i >= adapters.len() {
                        bail!(Device, "device index {i} out of range: {} adapter(s) (see `sgwam devices`)", adapters.len());
                    }
                    i
                } else {
                    let low = s.to_lowercase();
                    adapters
                        .iter()
                        .position(|a| a.get_info().name.to_lowercase().contains(&low))
                        .ok_or_else(|| Error::Device(format!("no adapter matches {s:?} (see `sgwam devices`)")))?
                }
            }
        };
        let adapter = &adapters[idx];
        let summ = summary(idx, adapter);
        let wanted =
            wgpu::Features::SHADER_F16 | wgpu::Features::SUBGROUP | wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::PIPELINE_CACHE;
        let features = adapter.features() & wanted;
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("sgwam"),
            required_features: features,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| Error::Device(format!("adapter {:?} refused a device: {e}", summ.name)))?;
        let fault = Arc::new(Mutex::new(None));
        let f2 = fault.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            let mut g = f2.lock().unwrap();
            if g.is_none() {
                *g = Some(e.to_string());
            }
        }));
        let f3 = fault.clone();
        device.set_device_lost_callback(move |reason, msg| {
            let mut g = f3.lock().unwrap();
            if g.is_none() {
                *g = Some(format!("device lost ({reason:?}): {msg}"));
            }
        });
        let variants = Variants::choose(&summ, features);
        let pipeline_cache =
            if features.contains(wgpu::Features::PIPELINE_CACHE) { DiskPipelineCache::open(&device, &adapter.get_info()) } else { None };
        let counters = Arc::new(Counters::default());
        Ok(Arc::new(Gpu {
            device,
            queue,
            adapter: summ,
            features,
            limits,
            variants,
            counters,
            fault,
            pipeline_cache,
            staged_bytes: Default::default(),
        }))
    }

    /// Fails if the device reported an error or was lost since the last check.
    pub fn check_fault(&self, doing: &str) -> Result<()> {
        if let Some(m) = self.fault.lock().unwrap().take() {
            bail!(Device, "while {doing}: {m}");
        }
        Ok(())
    }

    /// Runs `f` inside a validation error scope, turning a wgpu error into ours.
    pub fn scoped<T>(&self, doing: &str, f: impl FnOnce() -> T) -> Result<T> {
        let guard = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let r = f();
        if let Some(e) = pollster::block_on(oom.pop()) {
            let _ = pollster::block_on(guard.pop());
            bail!(Device, "out of device memory while {doing}: {e}");
        }
        if let Some(e) = pollster::block_on(guard.pop()) {
            bail!(Device, "while {doing}: {e}");
        }
        self.check_fault(doing)?;
        Ok(r)
    }

    pub fn max_binding(&self) -> u64 {
        self.limits.max_storage_buffer_binding_size.min(self.limits.max_buffer_size)
    }
}
