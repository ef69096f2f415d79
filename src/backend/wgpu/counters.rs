//! wgpu's running counters (atomics bumped where buffers, pipelines, bind groups, dispatches
//! and transfers happen), read out as the backend-neutral `DeviceCounters`.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering::Relaxed};

use std::sync::Mutex;

use crate::backend::{DeviceCounters, KernelProfile};

#[derive(Default, Debug)]
pub struct Counters {
    pub buffers_created: AtomicU64,
    pub bytes_allocated: AtomicU64,
    pub pipelines_compiled: AtomicU64,
    pub bind_groups_created: AtomicU64,
    pub dispatches: AtomicU64,
    pub submits: AtomicU64,
    pub bytes_uploaded: AtomicU64,
    pub bytes_downloaded: AtomicU64,
    pub gpu_ns: AtomicU64,
    pub pipeline_compile_ns: AtomicU64,
    /// Activation bytes of the live compiled plans, and their high-water mark.
    pub activation_bytes: AtomicU64,
    pub peak_activation_bytes: AtomicU64,
    pub largest_plan_bytes: AtomicU64,
    /// Graph runs write timestamps (`Backend::time_device`).
    pub timing: AtomicBool,
    /// Where graph runs time each dispatch (`Backend::profile_kernels`).
    pub profile: Mutex<Option<KernelProfile>>,
}

impl Counters {
    pub fn add(c: &AtomicU64, n: u64) {
        c.fetch_add(n, Relaxed);
    }
    pub fn snapshot(&self) -> DeviceCounters {
        DeviceCounters {
            buffers_created: self.buffers_created.load(Relaxed),
            bytes_allocated: self.bytes_allocated.load(Relaxed),
            pipelines_compiled: self.pipelines_compiled.load(Relaxed),
            bind_groups_created: self.bind_groups_created.load(Relaxed),
            dispatches: self.dispatches.load(Relaxed),
            submits: self.submits.load(Relaxed),
            bytes_uploaded: self.bytes_uploaded.load(Relaxed),
            bytes_downloaded: self.bytes_downloaded.load(Relaxed),
            gpu_ns: self.gpu_ns.load(Relaxed),
            pipeline_compile_ns: self.pipeline_compile_ns.load(Relaxed),
        }
    }
    /// A plan of `bytes` activation memory came alive (`true`) or was dropped.
    pub fn plan_alive(&self, bytes: u64, alive: bool) {
        if alive {
            let now = self.activation_bytes.fetch_add(bytes, Relaxed) + bytes;
            self.peak_activation_bytes.fetch_max(now, Relaxed);
            self.largest_plan_bytes.fetch_max(bytes, Relaxed);
        } else {
            self.activation_bytes.fetch_sub(bytes, Relaxed);
        }
    }
    pub fn timing(&self) -> bool {
        self.timing.load(Relaxed)
    }
    pub fn profile(&self) -> Option<KernelProfile> {
        self.profile.lock().unwrap().clone()
    }
}
