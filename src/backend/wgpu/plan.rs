//! Memory plan: activations share buffers by lifetime. Reshapes alias their
//! input; computed values take the best-fitting free slot (or grow the
//! largest free one); inputs get slots of their own; graph outputs live to the end.

use crate::graph::{Graph, Op};

#[derive(Debug, Default, Clone)]
pub struct MemoryPlan {
    /// Slot of each node (None for weights/constants).
    pub slot_of: Vec<Option<usize>>,
    /// Bytes of each slot.
    pub slot_bytes: Vec<u64>,
}

impl MemoryPlan {
    pub fn peak_bytes(&self) -> u64 {
        self.slot_bytes.iter().sum()
    }
}

pub fn plan(g: &Graph) -> MemoryPlan {
    plan_except(g, &[], &[], &Fused::default())
}

/// What the fused kernels change in the plan (`prologue.rs`, `epilogue.rs`).
#[derive(Clone, Debug, Default)]
pub struct Fused {
    /// (value, node): a node reads a value the graph does not give it (a folded modulate's scale
    /// and shift, read by its linear), so that the value lives until that node.
    pub late_reads: Vec<(usize, usize)>,
    /// (node, values): a node whose buffer holds more values than its own shape (a linear that
    /// writes its rows into the concat folded into it).
    pub grown: Vec<(usize, usize)>,
}

/// As `plan`, leaving the nodes in `external` (inputs bound to outside buffers) without a slot;
/// `alias_of[i] = Some(j)`: node i is read in place from node j's buffer (an elided slice,
/// `views.rs`), like a reshape; `fused`: the late reads and grown buffers of fused kernels.
pub fn plan_except(g: &Graph, external: &[usize], alias_of: &[Option<usize>], fused: &Fused) -> MemoryPlan {
    let n = g.nodes.len();
    let late_reads = &fused.late_reads;
    let mut last = g.last_uses();
    for &(v, at) in late_reads {
        last[v] = last[v].max(at);
    }
    let mut root: Vec<usize> = (0..n).collect();
    let alias = |i: usize| alias_of.get(i).copied().flatten();
    for (i, node) in g.nodes.iter().enumerate() {
        if let Some(j) = alias(i) {
            root[i] = root[j];
        } else if matches!(node.op, Op::Reshape) {
            root[i] = root[node.inputs[0]];
        }
    }
    let mut end = vec![0usize; n];
    for i in 0..n {
        end[root[i]] = end[root[i]].max(last[i]);
    }
    let mut slot_of: Vec<Option<usize>> = vec![None; n];
    let mut slot_bytes: Vec<u64> = vec![];
    let mut free: Vec<usize> = vec![];
    let mut released = vec![false; n];
    for (i, node) in g.nodes.iter().enumerate() {
        if external.contains(&i) {
            continue;
        }
        match node.op {
            Op::Weight { .. } | Op::Constant { .. } => continue,
            _ if alias(i).is_some() => slot_of[i] = slot_of[root[i]],
            Op::Reshape => {
                slot_of[i] = slot_of[root[i]];
            }
            _ => {
                let own = node.shape.iter().product::<usize>();
                let values = fused.grown.iter().filter(|&&(j, _)| j == i).fold(own, |v, &(_, w)| v.max(w));
                let need = (values.max(1) * 4) as u64;
                let need = need.next_multiple_of(16);
                let best =
                    free.iter().enumerate().filter(|(_, &s)| slot_bytes[s] >= need).min_by_key(|(_, &s)| slot_bytes[s]).map(|(k, _)| k);
                let pick = best.or_else(|| free.iter().enumerate().max_by_key(|(_, &s)| slot_bytes[s]).map(|(k, _)| k));
                // Inputs are all written before the first dispatch, so they never
                // take a slot that an earlier value frees.
                let pick = if matches!(node.op, Op::Input { .. }) { None } else { pick };
                let s = match pick {
                    Some(k) => {
                        let s = free.swap_remove(k);
                        slot_bytes[s] = slot_bytes[s].max(need);
                        s
                    }
                    None => {
                        slot_bytes.push(need);
                        slot_bytes.len() - 1
                    }
                };
                slot_of[i] = Some(s);
            }
        }
        // Release what ends here: inputs read for the last time, and unused values.
        let mut cands: Vec<usize> = node.inputs.iter().map(|&j| root[j]).collect();
        cands.extend(late_reads.iter().filter(|&&(_, at)| at == i).map(|&(v, _)| root[v]));
        cands.push(root[i]);
        for r in cands {
            if end[r] == i && !released[r] {
                if let Some(s) = slot_of[r] {
                    released[r] = true;
                    free.push(s);
                }
            }
        }
    }
    MemoryPlan { slot_of, slot_bytes }
}
