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

/// One kind of block in one section (e.g. `action_expert.transformer_blocks.*` in `actions`): how
/// many instances ran (step 3's block 1 is one instance), and their dispatches and device time
/// summed over instances and calls.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct BlockTime {
    pub section: String,
    pub kind: String,
    pub instances: usize,
    pub dispatches: u64,
    /// The fewest and most dispatches of one instance, summed over calls (a Qwen3.5 layer is
    /// linear attention or full attention under one kind).
    pub min_dispatches: u64,
    pub max_dispatches: u64,
    pub ns: u64,
}

#[derive(Default)]
struct State {
    section: String,
    rows: BTreeMap<(String, &'static str, &'static str), (u64, u64)>,
    /// (section, block instance) → (kind, dispatches, ns).
    blocks: BTreeMap<(String, String), (String, u64, u64)>,
}

/// Words after which a numbered node-name segment is a block index.
const BLOCK_WORDS: [&str; 6] = ["layers", "blocks", "transformer_blocks", "block", "down_blocks", "up_blocks"];

/// The block a node belongs to, from its scoped name: `(kind, instance)`, where the instance is
/// the name up to its first block index (`step3.action_expert.transformer_blocks.1`) and the kind
/// drops the denoising step and writes the index as `*`
/// (`action_expert.transformer_blocks.*`). None outside blocks.
pub fn block_of(name: &str) -> Option<(String, String)> {
    let segs: Vec<&str> = name.split('.').collect();
    let at = (1..segs.len()).find(|&i| segs[i].bytes().all(|c| c.is_ascii_digit()) && BLOCK_WORDS.contains(&segs[i - 1]))?;
    let instance = segs[..=at].join(".");
    let is_step = |s: &str| s.strip_prefix("step").is_some_and(|n| !n.is_empty() && n.bytes().all(|c| c.is_ascii_digit()));
    let kind: Vec<&str> = segs[..at].iter().copied().filter(|s| !is_step(s)).chain(["*"]).collect();
    Some((kind.join("."), instance))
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
    /// Adds one dispatch of `kernel` lowering an `op` node named `node` that took `ns` on the
    /// device.
    pub fn add(&self, op: &'static str, kernel: &'static str, node: &str, ns: u64) {
        let mut s = self.0.lock().unwrap();
        let key = (s.section.clone(), op, kernel);
        let e = s.rows.entry(key).or_default();
        e.0 += 1;
        e.1 += ns;
        if let Some((kind, instance)) = block_of(node) {
            let key = (s.section.clone(), instance);
            let e = s.blocks.entry(key).or_insert_with(|| (kind, 0, 0));
            e.1 += 1;
            e.2 += ns;
        }
    }
    /// The blocks so far, per section and kind, and clears them.
    pub fn take_blocks(&self) -> Vec<BlockTime> {
        let blocks = std::mem::take(&mut self.0.lock().unwrap().blocks);
        let mut by_kind: BTreeMap<(String, String), BlockTime> = BTreeMap::new();
        for ((section, _), (kind, dispatches, ns)) in blocks {
            let e = by_kind.entry((section.clone(), kind.clone())).or_insert(BlockTime {
                section,
                kind,
                instances: 0,
                dispatches: 0,
                min_dispatches: u64::MAX,
                max_dispatches: 0,
                ns: 0,
            });
            e.instances += 1;
            e.dispatches += dispatches;
            e.min_dispatches = e.min_dispatches.min(dispatches);
            e.max_dispatches = e.max_dispatches.max(dispatches);
            e.ns += ns;
        }
        by_kind.into_values().collect()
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

/// Dispatches and device time per block instance, per section and block kind, for `per` calls.
pub fn format_blocks(rows: &[BlockTime], per: usize) -> String {
    let per = per.max(1) as f64;
    let mut out = format!("{:<9} {:<40} {:>9} {:>22} {:>12}\n", "section", "block", "instances", "dispatches per block", "ms per block");
    for r in rows {
        let (lo, hi) = (r.min_dispatches as f64 / per, r.max_dispatches as f64 / per);
        let range = if lo == hi { format!("{lo:.0}") } else { format!("{lo:.0}–{hi:.0}") };
        out += &format!(
            "{:<9} {:<40} {:>9} {:>22} {:>12.3}\n",
            r.section,
            r.kind,
            r.instances,
            range,
            r.ns as f64 / per / r.instances.max(1) as f64 / 1e6
        );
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
        p.add("linear", "linear_a", "linear", 10);
        p.add("linear", "linear_a", "linear", 5);
        p.add("attention", "attn_b", "attention", 30);
        p.set_section("actions");
        p.add("linear", "linear_a", "linear", 7);
        let rows = p.take();
        let got: Vec<(&str, &str, u64, u64)> = rows.iter().map(|r| (r.section.as_str(), r.op.as_str(), r.dispatches, r.ns)).collect();
        assert_eq!(got, vec![("planner", "attention", 1, 30), ("planner", "linear", 2, 15), ("actions", "linear", 1, 7)]);
        assert!(p.take().is_empty(), "take clears the rows");
        let table = format_profile(&rows, 1);
        assert!(table.contains("planner") && table.contains("(all)"), "{table}");
    }

    #[test]
    fn blocks_group_instances_by_kind_without_the_step() {
        assert_eq!(
            block_of("step3.action_expert.transformer_blocks.1.attn1.attention"),
            Some(("action_expert.transformer_blocks.*".into(), "step3.action_expert.transformer_blocks.1".into()))
        );
        assert_eq!(block_of("language_model.layers.12.mlp.linear").map(|b| b.0), Some("language_model.layers.*".into()));
        assert_eq!(block_of("step0.linear"), None);
        assert_eq!(block_of("encoder.embed_tokens.gather"), None);
        let p = KernelProfile::default();
        p.set_section("actions");
        for step in 0..2 {
            for (blk, n) in [(0, 3), (1, 5)] {
                for _ in 0..n {
                    p.add("linear", "k", &format!("step{step}.action_expert.transformer_blocks.{blk}.linear"), 2);
                }
            }
            p.add("euler_step", "k", &format!("step{step}.euler_step"), 1);
        }
        let b = p.take_blocks();
        assert_eq!(b.len(), 1, "{b:?}");
        assert_eq!((b[0].instances, b[0].dispatches, b[0].min_dispatches, b[0].max_dispatches, b[0].ns), (4, 16, 3, 5, 32));
        assert!(format_blocks(&b, 1).contains("3–5"));
        assert!(p.take_blocks().is_empty(), "take_blocks clears them");
    }
}
