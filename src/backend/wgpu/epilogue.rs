//! Fused epilogues: an activation folded into the linear that produces its input.
//!
//! A linear without a residual whose one consumer is an activation (the DiT and action-expert
//! FFN's GELU, the timestep MLP's SiLU, the vision tower's MLP) applies it as it stores each
//! value, after the bias: one dispatch and one round trip through memory fewer. The activation
//! node then runs nothing and aliases the linear's buffer in the memory plan. The linears call
//! the same `act` as the unary kernel (`shaders/activation.wgsl`), so results do not change.

use crate::graph::{Graph, Op, Unary};

use super::kernels::elementwise::unary_code;

#[derive(Clone, Debug, Default)]
pub struct Epilogues {
    /// Per linear node: the activation it applies.
    act: Vec<Option<Unary>>,
    /// Per activation node folded into its linear: that linear.
    folded_into: Vec<Option<usize>>,
}

impl Epilogues {
    pub fn find(g: &Graph) -> Epilogues {
        let n = g.nodes.len();
        let mut uses = vec![0usize; n];
        for node in &g.nodes {
            for &j in &node.inputs {
                uses[j] += 1;
            }
        }
        let outputs: Vec<usize> = g.outputs.iter().map(|&(_, o)| o).collect();
        let mut act = vec![None; n];
        let mut folded_into = vec![None; n];
        for (i, node) in g.nodes.iter().enumerate() {
            let Op::Unary(u) = node.op else { continue };
            let j = node.inputs[0];
            let fits = matches!(g.nodes[j].op, Op::Linear { residual: false, .. }) && uses[j] == 1 && !outputs.contains(&j);
            if fits {
                act[j] = Some(u);
                folded_into[i] = Some(j);
            }
        }
        Epilogues { act, folded_into }
    }

    /// The linear's `act` parameter: 0, or 1 + the activation's code.
    pub fn act_param(&self, linear: usize) -> u32 {
        self.act.get(linear).copied().flatten().map_or(0, |u| 1 + unary_code(u))
    }

    /// The linear activation node `i` is folded into, if it is.
    pub fn folded_into(&self, i: usize) -> Option<usize> {
        self.folded_into.get(i).copied().flatten()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::GraphBuilder;
    use crate::tensor::DType;
    use crate::weights::WeightStore;

    #[test]
    fn an_activation_folds_into_a_linear_it_alone_reads() {
        let mut ws = WeightStore::new();
        for (name, n) in [("a", 8), ("b", 8), ("c", 8)] {
            ws.insert_f32(&format!("{name}.weight"), &[n, 8], vec![0.5; n * 8]);
        }
        let mut b = GraphBuilder::new(&ws);
        let x = b.input("x", &[2, 8], DType::F32);
        let a = b.linear(x, "a", 8, false).unwrap();
        let ga = b.unary(a, Unary::GeluTanh); // folds
        let l = b.linear(ga, "b", 8, false).unwrap();
        let s1 = b.unary(l, Unary::Silu); // l has two readers: no
        let s2 = b.binary(l, s1, crate::graph::Binary::Add).unwrap();
        let c = b.linear_res(s2, "c", 8, false, Some(x)).unwrap();
        let s3 = b.unary(c, Unary::Silu); // a residual linear: no
        b.output("y", s3);
        let g = b.finish();
        let e = Epilogues::find(&g);
        assert_eq!(e.folded_into(ga.0), Some(a.0));
        assert_eq!(e.act_param(a.0), 1 + unary_code(Unary::GeluTanh));
        assert_eq!((e.folded_into(s1.0), e.act_param(l.0)), (None, 0));
        assert_eq!((e.folded_into(s3.0), e.act_param(c.0)), (None, 0));
    }
}
