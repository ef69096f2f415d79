//! What the engine creates and does on a device, counted. A warm run must
//! create nothing; benches report dispatches, submits and bytes per run.

use std::sync::atomic::{AtomicU64, Ordering::Relaxed};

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

/// A point-in-time copy, subtractable.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct Snapshot {
    pub buffers_created: u64,
    pub bytes_allocated: u64,
    pub pipelines_compiled: u64,
    pub bind_groups_created: u64,
    pub dispatches: u64,
    pub submits: u64,
    pub bytes_uploaded: u64,
    pub bytes_downloaded: u64,
}

impl Counters {
    pub fn add(c: &AtomicU64, n: u64) {
        c.fetch_add(n, Relaxed);
    }
    pub fn snapshot(&self) -> Snapshot {
        Snapshot {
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

impl Snapshot {
    /// The work between two snapshots divided over `n` steps (rounded down); None where the
    /// backend keeps no counters or no step ran.
    pub fn per_step(before: Option<Snapshot>, after: Option<Snapshot>, n: usize) -> Option<Snapshot> {
        let (b, a) = (before?, after?);
        let n = u64::try_from(n).ok().filter(|&n| n > 0)?;
        let d = a - b;
        Some(Snapshot {
            buffers_created: d.buffers_created / n,
            bytes_allocated: d.bytes_allocated / n,
            pipelines_compiled: d.pipelines_compiled / n,
            bind_groups_created: d.bind_groups_created / n,
            dispatches: d.dispatches / n,
            submits: d.submits / n,
            bytes_uploaded: d.bytes_uploaded / n,
            bytes_downloaded: d.bytes_downloaded / n,
        })
    }
}

impl std::ops::Sub for Snapshot {
    type Output = Snapshot;
    fn sub(self, o: Snapshot) -> Snapshot {
        Snapshot {
            buffers_created: self.buffers_created - o.buffers_created,
            bytes_allocated: self.bytes_allocated - o.bytes_allocated,
            pipelines_compiled: self.pipelines_compiled - o.pipelines_compiled,
            bind_groups_created: self.bind_groups_created - o.bind_groups_created,
            dispatches: self.dispatches - o.dispatches,
            submits: self.submits - o.submits,
            bytes_uploaded: self.bytes_uploaded - o.bytes_uploaded,
            bytes_downloaded: self.bytes_downloaded - o.bytes_downloaded,
        }
    }
}

impl Snapshot {
    /// Buffers, pipelines and bind groups created.
    pub fn creations(&self) -> u64 {
        self.buffers_created + self.pipelines_compiled + self.bind_groups_created
    }
}
