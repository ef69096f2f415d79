//! wgpu's running counters (atomics bumped where buffers, pipelines, bind groups, dispatches
//! and transfers happen), read out as the backend-neutral `DeviceCounters`.

use std::sync::atomic::{AtomicU64, Ordering::Relaxed};

use crate::backend::DeviceCounters;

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
        }
    }
}
