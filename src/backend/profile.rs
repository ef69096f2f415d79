//! Device time per kernel, for finding where a chunk's milliseconds go. A backend that can time
//! single dispatches (wgpu with timestamp queries) runs each one in its own timed pass while a
//! profile is installed, and adds its time under the current section (a policy stage), the
//! graph op it lowers and the kernel entry. Backend-neutral: the policy and `sgwam bench` read
//! it without knowing which backend ran. Profiling serializes the dispatches and submits every
//! 2048 of them, so the stage times measured alongside it are not the product's.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

/// One (section, op, kernel) row: how many dispatches ran and their summed device time.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct KernelTime {
    pub section: String,
    pub op: String,
    pub kernel: String,
    pub dispatches: u64,
    pub ns: u64,
}

#[derive(Default)]
struct State {
    section: String,
    rows: BTreeMap<(String, &'static str, &'static str), (u64, u64)>,
}

/// A shared handle: the backend adds to it, the caller names sections and takes the rows.
#[derive(Clone, Default)]
pub struct KernelProfile(Arc<Mutex<State>>);

impl std::fmt::Debug for KernelProfile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("KernelProfile")
    }
}

impl KernelProfile {
    /// Later dispatches count under `name` (e.g. the policy stage now starting).
    pub fn set_section(&self, name: &str) {
        self.0.lock().unwrap().section = name.to_string();
    }
    /// Adds one dispatch of `kernel` lowering an `op` node that took `ns` on the device.
    pub fn add(&self, op: &'static str, kernel: &'static str, ns: u64) {
        let mut s = self.0.lock().unwrap();
        let key = (s.section.clone(), op, kernel);
        let e = s.rows.entry(key).or_default();
        e.0 += 1;
        e.1 += ns;
    }
    /// The rows so far, slowest first, and clears them.
    pub fn take(&self) -> Vec<KernelTime> {
        let rows = std::mem::take(&mut self.0.lock().unwrap().rows);
        let mut v: Vec<KernelTime> = rows
            .into_iter()
            .map(|((section, op, kernel), (dispatches, ns))| KernelTime { section, op: op.into(), kernel: kernel.into(), dispatches, ns })
            .collect();
        v.sort_by_key(|r| std::cmp::Reverse(r.ns));
        v
    }
}

/// A table of `rows` scaled by `1 / per` (e.g. per inference), slowest first: per section, the
/// op, the kernel, dispatches, milliseconds and the share of the section's time.
pub fn format_profile(rows: &[KernelTime], per: usize) -> String {
    let per = per.max(1) as f64;
    let mut totals: BTreeMap<&str, u64> = BTreeMap::new();
    for r in rows {
        *totals.entry(&r.section).or_default() += r.ns;
    }
    let mut out = format!("{:<9} {:<18} {:<28} {:>10} {:>10} {:>7}\n", "section", "op", "kernel", "dispatches", "ms", "share");
    let mut sections: Vec<(&str, u64)> = totals.into_iter().collect();
    sections.sort_by_key(|s| std::cmp::Reverse(s.1));
    for (section, total) in sections {
        for r in rows.iter().filter(|r| r.section == section) {
            out += &format!(
                "{:<9} {:<18} {:<28} {:>10.1} {:>10.3} {:>6.1}%\n",
                section,
                r.op,
                r.kernel,
                r.dispatches as f64 / per,
                r.ns as f64 / per / 1e6,
                100.0 * r.ns as f64 / total.max(1) as f64
            );
        }
        out += &format!("{:<9} {:<18} {:<28} {:>10} {:>10.3}\n", section, "(all)", "", "", total as f64 / per / 1e6);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_add_up_per_section_op_and_kernel_and_sort_slowest_first() {
        let p = KernelProfile::default();
        p.set_section("planner");
        p.add("linear", "linear_a", 10);
        p.add("linear", "linear_a", 5);
        p.add("attention", "attn_b", 30);
        p.set_section("actions");
        p.add("linear", "linear_a", 7);
        let rows = p.take();
        let got: Vec<(&str, &str, u64, u64)> = rows.iter().map(|r| (r.section.as_str(), r.op.as_str(), r.dispatches, r.ns)).collect();
        assert_eq!(got, vec![("planner", "attention", 1, 30), ("planner", "linear", 2, 15), ("actions", "linear", 1, 7)]);
        assert!(p.take().is_empty(), "take clears the rows");
        let table = format_profile(&rows, 1);
        assert!(table.contains("planner") && table.contains("(all)"), "{table}");
    }
}
