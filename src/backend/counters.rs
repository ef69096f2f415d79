//! What a backend did on its device, counted: buffers, pipelines and bind groups created;
//! dispatches, submits and bytes moved. Backend-neutral, so the policy and benches can report
//! device work without knowing which backend ran; a backend without a device keeps none.

/// A point-in-time copy of a device's running counters; subtract two to measure a stretch.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct DeviceCounters {
    pub buffers_created: u64,
    pub bytes_allocated: u64,
    pub pipelines_compiled: u64,
    pub bind_groups_created: u64,
    pub dispatches: u64,
    pub submits: u64,
    pub bytes_uploaded: u64,
    pub bytes_downloaded: u64,
    /// Device time of the graph runs, where the adapter has timestamp queries and they are on.
    pub gpu_ns: u64,
    /// Wall time spent creating shader modules and pipelines.
    pub pipeline_compile_ns: u64,
}

impl DeviceCounters {
    /// The work between two snapshots divided over `n` steps (rounded down); None where the
    /// backend keeps no counters or no step ran.
    pub fn per_step(before: Option<DeviceCounters>, after: Option<DeviceCounters>, n: usize) -> Option<DeviceCounters> {
        let (b, a) = (before?, after?);
        let n = u64::try_from(n).ok().filter(|&n| n > 0)?;
        let d = a - b;
        Some(DeviceCounters {
            buffers_created: d.buffers_created / n,
            bytes_allocated: d.bytes_allocated / n,
            pipelines_compiled: d.pipelines_compiled / n,
            bind_groups_created: d.bind_groups_created / n,
            dispatches: d.dispatches / n,
            submits: d.submits / n,
            bytes_uploaded: d.bytes_uploaded / n,
            bytes_downloaded: d.bytes_downloaded / n,
            gpu_ns: d.gpu_ns / n,
            pipeline_compile_ns: d.pipeline_compile_ns / n,
        })
    }

    /// A step of a device-resident loop of `n` steps whose whole run was `chunk`: its dispatches
    /// and device time over `n`; nothing else repeats per step (the loop uploads, submits and
    /// reads back once).
    pub fn loop_step(chunk: DeviceCounters, n: usize) -> DeviceCounters {
        let n = n.max(1) as u64;
        DeviceCounters { dispatches: chunk.dispatches / n, gpu_ns: chunk.gpu_ns / n, ..Default::default() }
    }
}

impl std::ops::Sub for DeviceCounters {
    type Output = DeviceCounters;
    fn sub(self, o: DeviceCounters) -> DeviceCounters {
        DeviceCounters {
            buffers_created: self.buffers_created - o.buffers_created,
            bytes_allocated: self.bytes_allocated - o.bytes_allocated,
            pipelines_compiled: self.pipelines_compiled - o.pipelines_compiled,
            bind_groups_created: self.bind_groups_created - o.bind_groups_created,
            dispatches: self.dispatches - o.dispatches,
            submits: self.submits - o.submits,
            bytes_uploaded: self.bytes_uploaded - o.bytes_uploaded,
            bytes_downloaded: self.bytes_downloaded - o.bytes_downloaded,
            gpu_ns: self.gpu_ns - o.gpu_ns,
            pipeline_compile_ns: self.pipeline_compile_ns - o.pipeline_compile_ns,
        }
    }
}

impl DeviceCounters {
    /// Buffers, pipelines and bind groups created.
    pub fn creations(&self) -> u64 {
        self.buffers_created + self.pipelines_compiled + self.bind_groups_created
    }
}

/// What a backend holds on its device, for reports and benches.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct MemoryStats {
    /// Weights uploaded (every tensor in every layout it was uploaded in).
    pub weight_bytes: u64,
    /// Activation memory of the compiled plans alive now (their slots at their peak, plus the
    /// texture linears' x textures), and the most they held at once.
    pub activation_bytes: u64,
    pub peak_activation_bytes: u64,
    /// The largest single plan's activation memory.
    pub largest_plan_bytes: u64,
}
