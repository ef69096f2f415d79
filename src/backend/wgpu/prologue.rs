//! Fused prologues: an AdaLN modulate folded into the linear that alone reads it.
//!
//! Every DiT and action-expert block runs `norm(x)(1 + scale) + shift` right before a linear
//! (norm1 → [q | k | v], norm2 → the FFN's first linear) and the output heads once more before
//! their projection. With the GPU tiling (`Variants::fuses_linears`) that linear computes the
//! norm's row statistics of its x tile first and modulates each value as it loads it into the
//! tile, so the modulate runs nothing and its output never goes through memory: a denoising step
//! of the action expert loses a dispatch per modulate, where it is launch-bound. The linear
//! computes exactly what the modulate kernel does (mean, then the mean of squared deviations,
//! `inverseSqrt(var + eps)`, `v · (1 + scale) + shift`), so only the order of the row sums
//! differs. The CPU adapters keep the modulate apart: their linears read x from a texture copied
//! from the modulate's buffer.
//!
//! The folded modulate reads as its x in the memory plan (an alias), so x lives until the linear
//! has read it; its scale and shift are late reads of the linear (`plan::Fused`).

use crate::graph::{Graph, NormKind, Op};

/// A modulate folded into the linear that reads it: its x, scale and shift nodes, the norm and
/// its epsilon.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ModulateFold {
    pub x: usize,
    pub scale: usize,
    pub shift: usize,
    pub norm: NormKind,
    pub eps: f32,
}

#[derive(Clone, Debug, Default)]
pub struct Prologues {
    /// Per linear node: the modulate it applies to x.
    modulate: Vec<Option<ModulateFold>>,
    /// Per folded modulate node: its x, whose buffer it reads as.
    alias: Vec<Option<usize>>,
}

impl Prologues {
    /// The modulates that fold, where `fold` (`Variants::fuses_linears`): a modulate of rows
    /// [B, R, D] read by one linear alone, as its x, and no output. x, scale and shift come before
    /// the modulate, so they exist when the linear runs.
    pub fn find(g: &Graph, fold: bool) -> Prologues {
        let n = g.nodes.len();
        let mut p = Prologues { modulate: vec![None; n], alias: vec![None; n] };
        if !fold {
            return p;
        }
        let uses = g.reader_counts();
        let outputs = g.output_nodes();
        for (i, node) in g.nodes.iter().enumerate() {
            let Op::Linear { .. } = node.op else { continue };
            let (m, w) = (node.inputs[0], node.inputs[1]);
            let Op::Modulate { norm, eps } = g.nodes[m].op else { continue };
            let rows = &g.nodes[m].shape;
            let k = g.nodes[w].shape.last().copied();
            let sole = uses[m] == 1 && !outputs.contains(&m);
            if sole && rows.len() == 3 && k == rows.last().copied() && matches!(g.nodes[w].op, Op::Weight { .. }) {
                let ins = &g.nodes[m].inputs;
                p.modulate[i] = Some(ModulateFold { x: ins[0], scale: ins[1], shift: ins[2], norm, eps });
                p.alias[m] = Some(ins[0]);
            }
        }
        p
    }

    /// The modulate linear `linear` applies to its x, if any.
    pub fn modulate(&self, linear: usize) -> Option<ModulateFold> {
        self.modulate.get(linear).copied().flatten()
    }

    /// The x of modulate node `i` where it folds into its linear (it then runs nothing).
    pub fn alias_of(&self, i: usize) -> Option<usize> {
        self.alias.get(i).copied().flatten()
    }

    /// (value, linear): the scale and shift each linear reads for its folded modulate, which the
    /// graph has the modulate read (for the memory plan: they must live until the linear).
    pub fn late_reads(&self) -> Vec<(usize, usize)> {
        let folds = self.modulate.iter().enumerate().filter_map(|(l, m)| m.map(|m| (l, m)));
        folds.flat_map(|(l, m)| [(m.scale, l), (m.shift, l)]).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::GraphBuilder;
    use crate::tensor::DType;
    use crate::weights::WeightStore;

    #[test]
    fn a_modulate_folds_into_the_linear_it_alone_feeds() {
        let mut ws = WeightStore::new();
        ws.insert_f32("l.weight", &[8, 8], vec![0.5; 64]);
        let mut b = GraphBuilder::new(&ws);
        let x = b.input("x", &[1, 3, 8], DType::F32);
        let (sc, sh) = (b.input("sc", &[1, 1, 8], DType::F32), b.input("sh", &[1, 1, 8], DType::F32));
        let m1 = b.modulate(x, sc, sh, NormKind::Rms, 1e-6).unwrap();
        let l1 = b.linear(m1, "l", 8, false).unwrap(); // folds
        let m2 = b.modulate(l1, sc, sh, NormKind::Layer, 1e-5).unwrap();
        let l2 = b.linear(m2, "l", 8, false).unwrap(); // m2 read twice: no
        let s = b.add(l2, m2).unwrap();
        let m3 = b.modulate(s, sc, sh, NormKind::Layer, 1e-5).unwrap();
        let l3 = b.linear(m3, "l", 8, false).unwrap(); // m3 is an output: no
        b.output("m3", m3);
        b.output("y", l3);
        let g = b.finish();
        let p = Prologues::find(&g, true);
        assert_eq!(p.modulate(l1.0), Some(ModulateFold { x: x.0, scale: sc.0, shift: sh.0, norm: NormKind::Rms, eps: 1e-6 }));
        assert_eq!(p.alias_of(m1.0), Some(x.0));
        assert_eq!(p.late_reads(), vec![(sc.0, l1.0), (sh.0, l1.0)]);
        for (m, l) in [(m2, l2), (m3, l3)] {
            assert_eq!((p.alias_of(m.0), p.modulate(l.0)), (None, None));
        }
        // Variants that keep the modulate apart fold nothing.
        let apart = Prologues::find(&g, false);
        assert_eq!((apart.alias_of(m1.0), apart.modulate(l1.0)), (None, None));
    }
}
