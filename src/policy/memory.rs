//! Where a loaded policy's memory is, per component: weight bytes as stored in the bundle,
//! bytes of their device copies (uploaded on first use, in the kernels' layouts; the text
//! encoder's go again when it is evicted, `residency`), and the peak activation memory of the
//! component's graphs compiled so far. `sgwam run` and `sgwam bench` print it.

use std::collections::HashSet;

use super::{guard, Policy};
use crate::bundle::Component;
use crate::weights::joined_parts;

/// One row of the memory table.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct ComponentMemory {
    pub component: &'static str,
    /// The bundle's tensors as stored (bf16 in presets).
    pub disk_bytes: u64,
    /// Device copies held now; None where the backend reads the host's (the CPU reference).
    pub device_bytes: Option<u64>,
    /// The largest activation peak of the component's compiled graphs (0: none compiled yet).
    pub peak_activation_bytes: u64,
}

impl Policy {
    /// The memory table by bundle component: planner (the Qwen3.5 trunk, with the weights it
    /// derives at load), text encoder, VAE, world-action model (with the SG-WAM heads, which
    /// the planner stage runs but the WAM component stores).
    pub fn memory_report(&self) -> Vec<ComponentMemory> {
        let be = self.backend.as_ref();
        let planner: HashSet<u64> = self.planner_weights.iter().map(|(_, w)| w.uid).collect();
        let uids = |c: Component| -> HashSet<u64> { self.bundle.store(c).iter().map(|(_, w)| w.uid).collect() };
        // A weight of the set, or one joined from its weights (`WeightStore::rows_of`).
        let holds = |set: &HashSet<u64>, u: u64| set.contains(&u) || joined_parts(u).is_some_and(|p| p.iter().all(|x| set.contains(x)));
        let (text, vae, wam) = (uids(Component::TextEncoder), uids(Component::Vae), uids(Component::Wam));
        let peak = |prefix: &str| {
            self.graphs().iter().filter(|(n, _)| n.starts_with(prefix)).map(|(_, g)| guard::activation_peak_bytes(g)).max().unwrap_or(0)
        };
        let vae_peak = self.encoders.values().map(|e| e.activation_bytes).chain(self.decoders.values().map(|d| d.activation_bytes)).max();
        let text_peak = if self.t5.runs() > 0 { guard::activation_peak_bytes(self.t5.graph()) } else { 0 };
        vec![
            ComponentMemory {
                component: "planner",
                disk_bytes: self.bundle.store(Component::Planner).nbytes(),
                device_bytes: be.device_weight_bytes(&|u| holds(&planner, u) && !holds(&wam, u)),
                peak_activation_bytes: peak("planner"),
            },
            ComponentMemory {
                component: "text_encoder",
                disk_bytes: self.bundle.store(Component::TextEncoder).nbytes(),
                device_bytes: be.device_weight_bytes(&|u| holds(&text, u)),
                peak_activation_bytes: text_peak,
            },
            ComponentMemory {
                component: "vae",
                disk_bytes: self.bundle.store(Component::Vae).nbytes(),
                device_bytes: be.device_weight_bytes(&|u| holds(&vae, u)),
                peak_activation_bytes: vae_peak.unwrap_or(0),
            },
            ComponentMemory {
                component: "wam",
                disk_bytes: self.bundle.store(Component::Wam).nbytes(),
                device_bytes: be.device_weight_bytes(&|u| holds(&wam, u)),
                peak_activation_bytes: peak("fast.").max(peak("joint.")),
            },
        ]
    }
}

/// The table as text, one line a component, in MiB.
pub fn format_memory_table(rows: &[ComponentMemory]) -> String {
    let mib = |b: u64| format!("{:.1}", b as f64 / 1048576.0);
    let mut s = format!("{:<13} {:>12} {:>12} {:>14}\n", "component", "disk MiB", "device MiB", "peak act. MiB");
    for r in rows {
        let dev = r.device_bytes.map_or("-".to_string(), mib);
        s += &format!("{:<13} {:>12} {:>12} {:>14}\n", r.component, mib(r.disk_bytes), dev, mib(r.peak_activation_bytes));
    }
    s
}

/// This process's peak resident set (`VmHWM` of /proc/self/status), where the OS says.
pub fn peak_rss_bytes() -> Option<u64> {
    proc_kib_field("/proc/self/status", "VmHWM:")
}

/// Physical memory of this machine (`MemTotal` of /proc/meminfo), where the OS says.
pub fn host_memory_bytes() -> Option<u64> {
    proc_kib_field("/proc/meminfo", "MemTotal:")
}

/// A `KEY: N kB` line of a /proc file, in bytes.
fn proc_kib_field(path: &str, key: &str) -> Option<u64> {
    let text = std::fs::read_to_string(path).ok()?;
    let kib: u64 = text.lines().find(|l| l.starts_with(key))?.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}
