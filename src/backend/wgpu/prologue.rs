//! Fused prologues: a row norm folded into the linears that read it.
//!
//! Every DiT and action-expert block runs the AdaLN modulate `norm(x)(1 + scale) + shift` right
//! before a linear (norm1 → [q | k | v], norm2 → the FFN's first linear), and the output heads
//! once more before their projection. Every Qwen3.5 layer runs an RMSNorm before its input
//! projection and another before its MLP's gate and up, every vision block a LayerNorm before
//! [q | k | v] and another before its MLP, every T5 block an RMSNorm before q, k and v and before
//! the feed-forward. With the GPU tiling (`Variants::fuses_linears`) each linear that reads such
//! a norm computes the norm's row statistics of its x tile first and normalises (and scales and
//! shifts) each value as it loads it into the tile, so the norm runs nothing and its output never
//! goes through memory: one dispatch fewer per norm. The linear computes exactly what the norm
//! kernels do (the mean for a LayerNorm, then the mean of squared deviations,
//! `inverseSqrt(var + eps)`; then `· (1 + scale) + shift`, `· (1 + w)`, `· w` or `· w + b`), so only
//! the order of the row sums differs. A norm read by several linears folds into each: each
//! recomputes the statistics of its rows, which a GPU reads from its cache. The CPU adapters keep
//! the norm apart: their linears read x from a texture copied from the norm's buffer.
//!
//! The folded norm reads as its x in the memory plan (an alias), so x lives until the last linear
//! has read it; a modulate's scale and shift are late reads of each linear (`plan::Fused`).

use crate::graph::{Graph, NormKind, Op};

/// How a folded norm scales its normalised values: the modulate's and Qwen3.5's `1 + s`, a
/// weight `w` as it is, or not at all.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scale {
    OnePlus,
    Plain,
    None,
}

/// A row norm folded into a linear that reads it: its x, the scale and shift it reads (a
/// modulate's [B|1, R|1, D] values, or a norm's weight and bias, one row for every row), the norm
/// and its epsilon. `per_row`: scale and shift are a modulate's, read by (batch, row).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NormFold {
    pub x: usize,
    pub scale: Option<usize>,
    pub shift: Option<usize>,
    pub scale_kind: Scale,
    pub norm: NormKind,
    pub eps: f32,
    pub per_row: bool,
}

#[derive(Clone, Debug, Default)]
pub struct Prologues {
    /// Per linear node: the norm it applies to x.
    norm: Vec<Option<NormFold>>,
    /// Per folded norm node: its x, whose buffer it reads as.
    alias: Vec<Option<usize>>,
}

impl Prologues {
    /// The norms that fold, where `fold` (`Variants::fuses_linears`): a modulate of rows
    /// [B, R, D], an RMSNorm over whole rows with one weight row (or none), or a LayerNorm, read
    /// by linears alone, as their x, and no output; x is no view (`is_view`: read in place from
    /// another node's buffer at an offset, which the linear's x does not take). x, scale and
    /// shift come before the norm, so they exist when the linears run.
    pub fn find(g: &Graph, fold: bool, is_view: impl Fn(usize) -> bool) -> Prologues {
        let n = g.nodes.len();
        let mut p = Prologues { norm: vec![None; n], alias: vec![None; n] };
        if !fold {
            return p;
        }
        let outputs = g.output_nodes();
        // Whether every reader of node j reads it as a linear's x, against a weight of j's width.
        let mut only_linears = vec![true; n];
        for node in &g.nodes {
            for (q, &j) in node.inputs.iter().enumerate() {
                let k = g.nodes[j].shape.last().copied();
                let as_x = match node.op {
                    Op::Linear { .. } if q == 0 => {
                        let w = node.inputs[1];
                        matches!(g.nodes[w].op, Op::Weight { .. })
                            && g.nodes[w].shape.last().copied() == k
                            && !node.inputs[1..].contains(&j)
                    }
                    _ => false,
                };
                only_linears[j] &= as_x;
            }
        }
        let read = g.reader_counts();
        // x, or what it reshapes: read in place at an offset where that is a view.
        let viewed = |mut x: usize| {
            while matches!(g.nodes[x].op, Op::Reshape) {
                x = g.nodes[x].inputs[0];
            }
            is_view(x)
        };
        // Per norm node that folds: what each of its linears applies.
        let mut folds = vec![None; n];
        for (m, node) in g.nodes.iter().enumerate() {
            if read[m] == 0 || !only_linears[m] || outputs.contains(&m) || node.inputs.first().is_none_or(|&x| viewed(x)) {
                continue;
            }
            let ins = &node.inputs;
            let d = node.shape.last().copied().unwrap_or(0);
            let fold = match node.op {
                Op::Modulate { norm, eps } if node.shape.len() == 3 => Some(NormFold {
                    x: ins[0],
                    scale: Some(ins[1]),
                    shift: Some(ins[2]),
                    scale_kind: Scale::OnePlus,
                    norm,
                    eps,
                    per_row: true,
                }),
                // One weight row: [d] for a group of the whole row.
                Op::RmsNorm { eps, plus_one, group, affine } if group == d && ins.get(1).is_none_or(|&w| g.nodes[w].shape == [d]) => {
                    let scale_kind = match (affine && ins.len() > 1, plus_one) {
                        (false, _) => Scale::None,
                        (true, true) => Scale::OnePlus,
                        (true, false) => Scale::Plain,
                    };
                    let scale = (scale_kind != Scale::None).then(|| ins[1]);
                    Some(NormFold { x: ins[0], scale, shift: None, scale_kind, norm: NormKind::Rms, eps, per_row: false })
                }
                Op::LayerNorm { eps, affine } => {
                    let (scale, shift) = if affine { (Some(ins[1]), Some(ins[2])) } else { (None, None) };
                    let scale_kind = if affine { Scale::Plain } else { Scale::None };
                    Some(NormFold { x: ins[0], scale, shift, scale_kind, norm: NormKind::Layer, eps, per_row: false })
                }
                _ => None,
            };
            if let Some(f) = fold {
                folds[m] = Some(f);
                p.alias[m] = Some(f.x);
            }
        }
        // Every reader of a folding norm is a linear reading it as x.
        for (l, reader) in g.nodes.iter().enumerate() {
            if let Some(&m) = reader.inputs.first() {
                p.norm[l] = folds[m];
            }
        }
        p
    }

    /// The norm linear `linear` applies to its x, if any.
    pub fn norm(&self, linear: usize) -> Option<NormFold> {
        self.norm.get(linear).copied().flatten()
    }

    /// The x of norm node `i` where it folds into its linears (it then runs nothing).
    pub fn alias_of(&self, i: usize) -> Option<usize> {
        self.alias.get(i).copied().flatten()
    }

    /// (value, linear): the scale and shift each linear reads for its folded norm, which the
    /// graph has the norm read (for the memory plan: they must live until the linear).
    pub fn late_reads(&self) -> Vec<(usize, usize)> {
        let folds = self.norm.iter().enumerate().filter_map(|(l, m)| m.map(|m| (l, m)));
        folds.flat_map(|(l, m)| [m.scale, m.shift].into_iter().flatten().map(move |v| (v, l))).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::{GraphBuilder, Var};
    use crate::tensor::DType;
    use crate::weights::WeightStore;

    #[test]
    fn a_norm_folds_into_the_linears_that_alone_read_it() {
        let mut ws = WeightStore::new();
        ws.insert_f32("l.weight", &[8, 8], vec![0.5; 64]);
        for w in ["n.weight", "n.bias"] {
            ws.insert_f32(w, &[8], vec![0.5; 8]);
        }
        ws.insert_f32("g.weight", &[4], vec![0.5; 4]);
        let mut b = GraphBuilder::new(&ws);
        let x = b.input("x", &[1, 3, 8], DType::F32);
        let (sc, sh) = (b.input("sc", &[1, 1, 8], DType::F32), b.input("sh", &[1, 1, 8], DType::F32));
        let m1 = b.modulate(x, sc, sh, NormKind::Rms, 1e-6).unwrap();
        let l1 = b.linear(m1, "l", 8, false).unwrap(); // folds
        let m2 = b.modulate(l1, sc, sh, NormKind::Layer, 1e-5).unwrap();
        let l2 = b.linear(m2, "l", 8, false).unwrap(); // m2 also read by the add: no
        let s = b.add(l2, m2).unwrap();
        let m3 = b.modulate(s, sc, sh, NormKind::Layer, 1e-5).unwrap();
        let l3 = b.linear(m3, "l", 8, false).unwrap(); // m3 is an output: no
        let w = b.weight("n.weight", &[8]).unwrap();
        let r = b.rms_norm(l3, Some(w), 8, 1e-6, true).unwrap();
        let (l4, l5) = (b.linear(r, "l", 8, false).unwrap(), b.linear(r, "l", 8, false).unwrap()); // folds into both
        let wb = (b.weight("n.weight", &[8]).unwrap(), b.weight("n.bias", &[8]).unwrap());
        let ln = b.layer_norm(l4, Some(wb), 1e-5).unwrap();
        let l6 = b.linear(ln, "l", 8, false).unwrap(); // folds, w and b
        let gw = b.weight("g.weight", &[4]).unwrap();
        let grouped = b.rms_norm(l5, Some(gw), 4, 1e-6, false).unwrap();
        let l7 = b.linear(grouped, "l", 8, false).unwrap(); // per-head groups: no
        b.output("m3", m3);
        for (name, v) in [("y3", l3), ("y6", l6), ("y7", l7)] {
            b.output(name, v);
        }
        let g = b.finish();
        let p = Prologues::find(&g, true, |_| false);
        let fold = |x: Var, scale, shift, scale_kind, norm, eps, per_row| NormFold { x: x.0, scale, shift, scale_kind, norm, eps, per_row };
        assert_eq!(p.norm(l1.0), Some(fold(x, Some(sc.0), Some(sh.0), Scale::OnePlus, NormKind::Rms, 1e-6, true)));
        assert_eq!(p.alias_of(m1.0), Some(x.0));
        for l in [l4, l5] {
            assert_eq!(p.norm(l.0), Some(fold(l3, Some(w.0), None, Scale::OnePlus, NormKind::Rms, 1e-6, false)));
        }
        assert_eq!(p.norm(l6.0), Some(fold(l4, Some(wb.0 .0), Some(wb.1 .0), Scale::Plain, NormKind::Layer, 1e-5, false)));
        assert_eq!(p.late_reads()[..2], [(sc.0, l1.0), (sh.0, l1.0)]);
        for (m, l) in [(m2, l2), (m3, l3), (grouped, l7)] {
            assert_eq!((p.alias_of(m.0), p.norm(l.0)), (None, None));
        }
        // With x read in place from another node's buffer, or variants that keep the norms apart,
        // nothing folds.
        let views = Prologues::find(&g, true, |_| true);
        let apart = Prologues::find(&g, false, |_| false);
        for q in [views, apart] {
            assert_eq!((q.alias_of(m1.0), q.norm(l1.0), q.norm(l6.0)), (None, None, None));
        }
    }
}
