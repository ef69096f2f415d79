//! Constant folding: the values a graph computes from its weights and constants alone (Qwen3.5's
//! vision position embedding, resampled from a weight table by two matmuls with interpolation
//! constants) are the same on every run, so a device backend computes them once, at compile, on
//! the CPU reference, and the graph it runs reads them as constants. Values past a size bound stay
//! on the device: a folded value is device memory held for the executable's life.

use std::sync::Arc;

use super::cpu::CpuBackend;
use super::Backend;
use crate::error::Result;
use crate::graph::{Graph, Node, Op};
use crate::tensor::{DType, Tensors};
use crate::weights::WeightStore;

/// The most bytes of folded values one graph holds, and the most one value computed on the way
/// may take on the host.
pub const MAX_FOLDED_BYTES: usize = 64 << 20;
pub const MAX_FOLD_VALUE_BYTES: usize = 256 << 20;

/// `g` with each value computed from weights and constants alone, and read by a node that is not
/// (or an output), replaced by a constant of its value; nodes nothing reads any more are dropped
/// (graph inputs are kept). None where there is nothing to fold or the values exceed the bounds.
pub fn fold_constants(g: &Graph, weights: &WeightStore, max_bytes: usize) -> Result<Option<Graph>> {
    let n = g.nodes.len();
    let bytes = |i: usize| g.nodes[i].shape.iter().product::<usize>() * 4;
    // konst: computed from weights and constants only; computes: and runs something on the way.
    let mut konst = vec![false; n];
    let mut computes = vec![false; n];
    for (i, node) in g.nodes.iter().enumerate() {
        konst[i] = match node.op {
            Op::Weight { .. } | Op::Constant { .. } => true,
            Op::Input { .. } => false,
            _ => !node.inputs.is_empty() && node.inputs.iter().all(|&j| konst[j]),
        };
        computes[i] = konst[i] && !node.op.is_leaf() && (!matches!(node.op, Op::Reshape) || node.inputs.iter().any(|&j| computes[j]));
    }
    let outputs = g.output_nodes();
    // Read by a node that is not constant itself (leaves read nothing).
    let mut read_outside = vec![false; n];
    for (i, node) in g.nodes.iter().enumerate() {
        for &j in &node.inputs {
            read_outside[j] |= !konst[i];
        }
    }
    let frontier: Vec<usize> =
        (0..n).filter(|&i| computes[i] && g.nodes[i].dtype == DType::F32 && (read_outside[i] || outputs.contains(&i))).collect();
    if frontier.is_empty() {
        return Ok(None);
    }
    // The sub-graph that makes them, in the same order.
    let needed = g.with_inputs((0..n).map(|i| frontier.contains(&i)).collect());
    let held: usize = frontier.iter().map(|&f| bytes(f)).sum();
    if held > max_bytes || (0..n).any(|i| needed[i] && !g.nodes[i].op.is_leaf() && bytes(i) > MAX_FOLD_VALUE_BYTES) {
        return Ok(None);
    }
    let sub = g.keep_nodes(&needed, frontier.iter().map(|&f| (format!("fold#{f}"), f)).collect());
    let values = CpuBackend.compile(&sub, weights)?.run(&Tensors::new())?;
    let mut folded = g.clone();
    for &f in &frontier {
        let data = values[&format!("fold#{f}")].f32()?.to_vec();
        folded.nodes[f] = Node { op: Op::Constant { data: Arc::new(data) }, inputs: vec![], ..g.nodes[f].clone() };
    }
    // Keep what the outputs read, and every graph input.
    Ok(Some(folded.without_dead_nodes().unwrap_or(folded)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::GraphBuilder;

    /// pe = C · W (a constant times a weight) read by a node with an input: folded into one
    /// constant of C · W's value, the weight and the matmul dropped; past the bound, unchanged.
    #[test]
    fn values_of_weights_and_constants_alone_fold_into_constants() {
        let mut ws = WeightStore::new();
        let w: Vec<f32> = (0..12).map(|i| i as f32 * 0.5 - 2.0).collect();
        ws.insert_f32("table", &[1, 4, 3], w.clone());
        let mut b = GraphBuilder::new(&ws);
        let c = b.constant("interp", &[1, 2, 4], vec![1.0, 0.0, 2.0, -1.0, 0.5, 0.5, 0.0, 3.0]).unwrap();
        let t = b.weight("table", &[1, 4, 3]).unwrap();
        let pe = b.matmul(c, t, false).unwrap(); // [1, 2, 3]
        let pe = b.reshape(pe, &[1, 2, 3]).unwrap();
        let x = b.input("x", &[1, 2, 3], DType::F32);
        let y = b.add(x, pe).unwrap();
        b.output("y", y);
        let g = b.finish();
        let f = fold_constants(&g, &ws, MAX_FOLDED_BYTES).unwrap().expect("pe folds");
        let kinds: Vec<&str> = f.nodes.iter().map(|n| n.op.kind()).collect();
        assert_eq!(kinds, ["constant", "input", "binary"], "the weight, the constant and the matmul are gone");
        let Op::Constant { data } = &f.nodes[0].op else { unreachable!() };
        let cw: Vec<f32> = (0..2)
            .flat_map(|r| (0..3).map(move |k| (r, k)))
            .map(|(r, k)| (0..4).map(|j| [1.0, 0.0, 2.0, -1.0, 0.5, 0.5, 0.0, 3.0][r * 4 + j] * w[j * 3 + k]).sum())
            .collect();
        assert_eq!(**data, cw);
        assert_eq!(f.nodes[0].shape, [1, 2, 3]);
        assert_eq!(f.outputs, [("y".to_string(), 2)]);
        assert!(fold_constants(&g, &ws, 16).unwrap().is_none(), "24 bytes past a 16-byte bound stay");
        // Nothing computed from constants alone: nothing to fold.
        let mut b = GraphBuilder::new(&ws);
        let x = b.input("x", &[1, 4, 3], DType::F32);
        let t = b.weight("table", &[1, 4, 3]).unwrap();
        let y = b.add(x, t).unwrap();
        b.output("y", y);
        assert!(fold_constants(&b.finish(), &ws, MAX_FOLDED_BYTES).unwrap().is_none());
    }
}
