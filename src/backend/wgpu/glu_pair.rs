//! A GLU's two linears over the same x as one dispatch (the GPU tiling alone).
//!
//! Qwen3.5's SwiGLU MLP runs `silu(gate_proj(x)) ⊙ up_proj(x)` in every layer, and T5 v1.1's
//! gated-GELU feed-forward `gelu(wi_0(x)) ⊙ wi_1(x)` in every block. The GLU already folds into
//! the linear that makes its `b` (`epilogue.rs`), which reads the gate's output from memory; with
//! the GPU tiling (`Variants::fuses_linears`) the gate linear also runs inside that dispatch:
//! `linear_tiled_pair` loads each x tile once, multiplies it by both weights' tiles and stores
//! `act(x W_aᵀ + b_a) ⊙ (x W_bᵀ + b_b)`. One dispatch fewer per MLP, and the gate's output never
//! goes through memory. Both sums are linear_tiled's, in the same order, so the values are what
//! the two dispatches compute.
//!
//! The gate linear then runs nothing and takes no buffer: in the memory plan it aliases the
//! linear it folds into, which nothing reads before that linear runs.

use crate::graph::{Graph, Op};

use super::epilogue::Epilogues;

/// The gate linear of a GLU folded into the linear that makes the GLU's `b`: the gate's node,
/// its weight node and its bias node (where the two linears have biases).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PairFold {
    pub gate: usize,
    pub weight: usize,
    pub bias: Option<usize>,
}

#[derive(Clone, Debug, Default)]
pub struct GluPairs {
    /// Per linear node: the gate linear it computes beside its own.
    pair: Vec<Option<PairFold>>,
    /// Per folded gate linear: the linear it runs inside.
    inside: Vec<Option<usize>>,
}

impl GluPairs {
    /// The pairs that fold, where `fold`: a GLU folded into a linear `b` (no residual) whose `a`
    /// is a linear of the same x read by the GLU alone and no output, with weights of one shape
    /// (`same_layout(wa, wb)`: stored alike, so that they split into the same column chunks) and
    /// a bias on both or on neither.
    pub fn find(g: &Graph, epilogues: &Epilogues, fold: bool, same_layout: impl Fn(usize, usize) -> bool) -> GluPairs {
        let n = g.nodes.len();
        let mut p = GluPairs { pair: vec![None; n], inside: vec![None; n] };
        if !fold {
            return p;
        }
        let uses = g.reader_counts();
        let outputs = g.output_nodes();
        for (b, node) in g.nodes.iter().enumerate() {
            let Op::Linear { bias, residual: false } = node.op else { continue };
            let Some(glu) = epilogues.glu(b) else { continue };
            let a = glu.a;
            let Op::Linear { bias: a_bias, residual: false } = g.nodes[a].op else { continue };
            let (ins, a_ins) = (&node.inputs, &g.nodes[a].inputs);
            let (w, wa) = (ins[1], a_ins[1]);
            let weights = [w, wa].iter().all(|&j| matches!(g.nodes[j].op, Op::Weight { .. }));
            let sole = uses[a] == 1 && !outputs.contains(&a);
            let alike = weights && g.nodes[w].shape == g.nodes[wa].shape && same_layout(wa, w);
            if sole && a_ins[0] == ins[0] && a_bias == bias && alike {
                p.pair[b] = Some(PairFold { gate: a, weight: wa, bias: a_bias.then(|| a_ins[2]) });
                p.inside[a] = Some(b);
            }
        }
        p
    }

    /// The gate linear that linear `b` computes beside its own, if any.
    pub fn pair(&self, b: usize) -> Option<PairFold> {
        self.pair.get(b).copied().flatten()
    }

    /// The linear that folded gate linear `i` runs inside (it then runs nothing).
    pub fn inside(&self, i: usize) -> Option<usize> {
        self.inside.get(i).copied().flatten()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::{GraphBuilder, Unary};
    use crate::tensor::DType;
    use crate::weights::WeightStore;

    #[test]
    fn a_gate_linear_folds_into_the_up_linear_of_its_glu() {
        let mut ws = WeightStore::new();
        for name in ["g", "u", "g2", "u2", "g3", "u3", "g4", "u4"] {
            ws.insert_f32(&format!("{name}.weight"), &[8, 4], vec![0.5; 32]);
        }
        ws.insert_f32("u4.bias", &[8], vec![0.5; 8]);
        let mut b = GraphBuilder::new(&ws);
        let x = b.input("x", &[1, 3, 4], DType::F32);
        let x2 = b.input("x2", &[1, 3, 4], DType::F32);
        let g1 = b.linear(x, "g", 8, false).unwrap();
        let u1 = b.linear(x, "u", 8, false).unwrap();
        let y1 = b.glu(g1, u1, Unary::Silu).unwrap(); // folds
        let g2 = b.linear(x, "g2", 8, false).unwrap();
        let u2 = b.linear(x2, "u2", 8, false).unwrap();
        let y2 = b.glu(g2, u2, Unary::Silu).unwrap(); // another x: no
        let g3 = b.linear(x, "g3", 8, false).unwrap();
        let u3 = b.linear(x, "u3", 8, false).unwrap();
        let y3 = b.glu(g3, u3, Unary::GeluTanh).unwrap(); // g3 is an output: no
        let g4 = b.linear(x, "g4", 8, false).unwrap();
        let u4 = b.linear(x, "u4", 8, true).unwrap();
        let y4 = b.glu(g4, u4, Unary::Silu).unwrap(); // a bias on one alone: no
        for (name, v) in [("y1", y1), ("y2", y2), ("y3", y3), ("g3", g3), ("y4", y4)] {
            b.output(name, v);
        }
        let g = b.finish();
        let ep = Epilogues::find_for(&g, |_| false, true);
        for u in [u1, u2, u3, u4] {
            assert!(ep.glu(u.0).is_some(), "every GLU folds into its up linear as before");
        }
        let p = GluPairs::find(&g, &ep, true, |_, _| true);
        assert_eq!(p.pair(u1.0), Some(PairFold { gate: g1.0, weight: g.nodes[g1.0].inputs[1], bias: None }));
        assert_eq!(p.inside(g1.0), Some(u1.0));
        for (gate, up) in [(g2, u2), (g3, u3), (g4, u4)] {
            assert_eq!((p.pair(up.0), p.inside(gate.0)), (None, None), "{}", g.nodes[up.0].name);
        }
        // Weights stored differently, or variants that keep the linears apart: nothing folds.
        let unlike = GluPairs::find(&g, &ep, true, |_, _| false);
        let apart = GluPairs::find(&g, &ep, false, |_, _| true);
        for q in [unlike, apart] {
            assert_eq!((q.pair(u1.0), q.inside(g1.0)), (None, None));
        }
    }
}
