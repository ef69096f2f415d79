//! Views: slices read in place by the kernels that take strided operands.
//!
//! `ada_values` adds the `[n, d]` modulation table to temb seen as `[B, T, n, d]` and slices out
//! row j of each token; the output head does the same with 2 rows; the denoising loop slices
//! each step's timestep embedding out of all steps' (`denoise.rs`). The modulate and
//! gated-residual kernels read their scale, shift and gate operands by (batch, row) strides, and
//! the broadcast binary reads both operands by a stride per axis, and an RMSNorm and a rope read
//! their x as rows at one stride (Qwen3.5's q, sliced out of q_proj's [q | gate] per head; the
//! vision tower's q and k, sliced out of one qkv projection), an RMSNorm also at two (the DiT's
//! and the action expert's q and k rows of one [q | k | v], normed by one dispatch), so a slice
//! (and the reshapes around it) that feeds only those operands, or the copy of another slice
//! (which reads its input at any strides: `Views::strided`), needs no copy: the consumer reads
//! the sliced value at an element offset with its strides. Each such slice costs a dispatch
//! otherwise (6 per DiT or action-expert block, per step). The Euler step reads its velocity as
//! runs along the first axis (`RunView`), so the action head's rows 1..1+H and joint mode's
//! future latents, sliced out of the stream each step, are read in place too (one dispatch a
//! step in fast mode, two in joint mode).
//!
//! The memory plan treats an elided slice as an alias of the value it views, so that value lives
//! as long as the slice's consumers.

use crate::graph::{Graph, Op};

/// Where an elided node's values lie in its root's buffer: element offset and a stride per axis
/// of the node's shape.
#[derive(Clone, Debug, PartialEq, Eq)]
struct Strided {
    root: usize,
    offset: usize,
    shape: Vec<usize>,
    strides: Vec<usize>,
}

/// A `[B|1, R|1, D]` operand read in place: element offset and (batch, row) strides, 0 where
/// the axis broadcasts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RowView {
    pub offset: usize,
    pub stride_b: usize,
    pub stride_r: usize,
}

/// An operand read as runs of `run` contiguous values, `stride` apart, from `offset`: value j
/// at offset + (j / run)·stride + j % run (the Euler step's velocity).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RunView {
    pub offset: usize,
    pub run: usize,
    pub stride: usize,
}

/// The graph's elided slices and reshapes, per node.
#[derive(Clone, Debug, Default)]
pub struct Views {
    elided: Vec<Option<Strided>>,
}

impl Views {
    /// Finds them: slices and reshapes of views whose every consumer is a modulate scale/shift
    /// or a gated-residual gate (with the last axis contiguous), a broadcast binary, an Euler
    /// step's velocity (strided along the first axis only), a slice's copy, an RMSNorm's x (rows
    /// of its group at one or two levels of strides, `row_levels`), a rope's or a conv's x (its
    /// token rows at one stride), the delta rule's a and b, a GLU's a where the GLU folds into an
    /// RMSNorm, an attention's q, k and v, or another elided node.
    pub fn find(g: &Graph) -> Views {
        Self::find_with(g, |_, _, _| true)
    }

    /// As `find`, with an RMSNorm's x, a conv1d's x and an attention's k and v (operand `k` of
    /// consumer `c`) read in place only where `reads_view(c, k, rows)` (the adapter's choice, given
    /// an attention operand's rows as (element offset, stride):
    /// `LowerCx::norm_reads_views`, `LowerCx::conv1d_reads_views`,
    /// `LowerCx::attention_reads_kv_views`).
    pub fn find_with(g: &Graph, reads_view: impl Fn(usize, usize, Option<(usize, usize)>) -> bool) -> Views {
        let n = g.nodes.len();
        // Strided form of every slice / reshape reachable from a buffer value.
        let mut strided: Vec<Option<Strided>> = vec![None; n];
        let mut in_buffer = vec![false; n];
        for (i, node) in g.nodes.iter().enumerate() {
            in_buffer[i] = match node.op {
                Op::Weight { .. } => false,
                Op::Reshape => in_buffer[node.inputs[0]],
                _ => true,
            };
            let src = |j: usize| strided[j].clone().unwrap_or_else(|| contiguous(j, &g.nodes[j].shape));
            strided[i] = match &node.op {
                Op::Slice { axis, start, .. } if in_buffer[node.inputs[0]] => {
                    let mut s = src(node.inputs[0]);
                    s.offset += start * s.strides[*axis];
                    s.shape = node.shape.clone();
                    Some(s)
                }
                Op::Reshape => strided[node.inputs[0]].as_ref().and_then(|s| {
                    let strides = reshape_strides(&s.shape, &s.strides, &node.shape)?;
                    Some(Strided { shape: node.shape.clone(), strides, ..s.clone() })
                }),
                _ => None,
            };
        }
        let outputs = g.output_nodes();
        let mut consumers: Vec<Vec<usize>> = vec![vec![]; n];
        for (c, node) in g.nodes.iter().enumerate() {
            for &j in &node.inputs {
                consumers[j].push(c);
            }
        }
        let uses: Vec<usize> = consumers.iter().map(Vec::len).collect();
        let mut elided: Vec<Option<Strided>> = vec![None; n];
        for i in (0..n).rev() {
            let Some(s) = &strided[i] else { continue };
            if outputs.contains(&i) || consumers[i].is_empty() {
                continue;
            }
            let rows_ok = s.shape.len() == 3 && s.strides[2] == 1;
            // Rows of its last axis at one stride (a rope's, a conv's, a GLU's a).
            let last_rows = s.shape.last().is_some_and(|&row| rows_of(s, row).is_some());
            let ok = consumers[i].iter().all(|&c| {
                let node = &g.nodes[c];
                let at: Vec<usize> = (0..node.inputs.len()).filter(|&k| node.inputs[k] == i).collect();
                match node.op {
                    Op::Modulate { .. } => rows_ok && at.iter().all(|&k| k >= 1),
                    Op::RmsNorm { group, .. } => at == [0] && row_levels(s, group).is_some() && reads_view(c, 0, None),
                    // q, k and v (both segments) as rows of heads at one stride; not the masks.
                    Op::Attention(cfg) => {
                        let kv = if cfg.two_segments { 4 } else { 2 };
                        let row = |k: usize| if k == 0 { cfg.n_heads * cfg.head_dim } else { cfg.n_kv_heads * cfg.head_dim };
                        at.iter().all(|&k| {
                            let rows = rows_of(s, row(k)).map(|st| (s.offset, st));
                            k <= kv && rows.is_some() && (k == 0 || reads_view(c, k, rows))
                        })
                    }
                    Op::Rope(_) => at == [0] && last_rows,
                    // The Gated DeltaNet's conv over qkv and its delta rule's a and b (rows of
                    // channels and of heads at one stride), cut from one input projection.
                    Op::CausalConv1d { .. } => at == [0] && last_rows && reads_view(c, 0, None),
                    Op::GatedDeltaRule(cfg) => at.iter().all(|&k| (k == 1 || k == 2) && rows_of(s, cfg.n_v_heads).is_some()),
                    // A GLU's a where the GLU folds into the RMSNorm before it, which reads a's
                    // rows at a stride (the Gated DeltaNet's z).
                    Op::Glu(_) => at == [0] && last_rows && crate::backend::wgpu::epilogue::glu_folds_into_rms(g, c, &uses, &outputs),
                    Op::GatedResidual => rows_ok && at == [1],
                    Op::Binary(_) => true,
                    Op::EulerStep { .. } => at == [1] && runs_of(s).is_some(),
                    // A slice that is a copy reads its input at any strides (`Views::strided`):
                    // Qwen3.5's gate, cut from [q·gate] inside one [q·gate | k | v].
                    Op::Slice { .. } => true,
                    Op::Reshape => elided[c].is_some(),
                    _ => false,
                }
            });
            if ok {
                elided[i] = Some(s.clone());
            }
        }
        Views { elided }
    }

    /// Whether node `i` needs no dispatch and no memory of its own.
    pub fn is_elided(&self, i: usize) -> bool {
        self.elided.get(i).is_some_and(|s| s.is_some())
    }

    /// For the memory plan: the node each elided node reads (None where not elided).
    pub fn alias_of(&self) -> Vec<Option<usize>> {
        self.elided.iter().map(|s| s.as_ref().map(|s| s.root)).collect()
    }

    /// The node whose buffer holds node `i`'s values: its root where elided, else itself.
    pub fn root(&self, i: usize) -> usize {
        self.elided.get(i).and_then(|s| s.as_ref()).map_or(i, |s| s.root)
    }

    /// How a modulate or gated-residual kernel reads operand node `i` of shape `[B|1, R|1, D]`.
    pub fn row(&self, i: usize, shape: &[usize]) -> RowView {
        match self.elided.get(i).and_then(|s| s.as_ref()) {
            Some(s) => RowView {
                offset: s.offset,
                stride_b: if s.shape[0] == 1 { 0 } else { s.strides[0] },
                stride_r: if s.shape[1] == 1 { 0 } else { s.strides[1] },
            },
            None => {
                let (b, r, d) = (shape[0], shape[1], shape[2]);
                RowView { offset: 0, stride_b: if b == 1 { 0 } else { r * d }, stride_r: if r == 1 { 0 } else { d } }
            }
        }
    }

    /// How a broadcast binary producing `out` reads operand node `i` of shape `shape`: element
    /// offset and a stride per axis of `out` (0 where broadcast).
    pub fn broadcast(&self, i: usize, shape: &[usize], out: &[usize]) -> (usize, Vec<usize>) {
        match self.elided.get(i).and_then(|s| s.as_ref()) {
            Some(s) => {
                let mut strides = vec![0; out.len()];
                let lead = out.len() - shape.len();
                for (a, (&n, &st)) in s.shape.iter().zip(&s.strides).enumerate() {
                    strides[lead + a] = if n == 1 { 0 } else { st };
                }
                (s.offset, strides)
            }
            None => (0, crate::graph::builder::broadcast_strides(shape, out)),
        }
    }

    /// How a kernel that reads node `i` as rows of `len` values (an RMSNorm's x in rows of its
    /// group, a rope's x in rows of a token) reads it: (element offset, row stride) of its rows
    /// in the root's buffer where elided, else (0, len).
    pub fn rows(&self, i: usize, len: usize) -> (usize, usize) {
        match self.elided.get(i).and_then(|s| s.as_ref()).and_then(|s| rows_of(s, len).map(|st| (s.offset, st))) {
            Some(v) => v,
            None => (0, len),
        }
    }

    /// How an RMSNorm reads its x, node `i`, in rows of `group` values: at one or two levels of
    /// strides where elided (`row_levels`), else plain rows.
    pub fn norm_rows(&self, i: usize, group: usize) -> NormRows {
        let elided = self.elided.get(i).and_then(|s| s.as_ref());
        match elided.and_then(|s| row_levels(s, group).map(|(stride, per, inner)| NormRows { offset: s.offset, stride, per, inner })) {
            Some(v) => v,
            None => NormRows { offset: 0, stride: group, per: 1, inner: 0 },
        }
    }

    /// Where elided node `i`'s values lie in its root's buffer: (element offset, a stride per
    /// axis of its shape); None where it is not elided (then a plain buffer of its own).
    pub fn strided(&self, i: usize) -> Option<(usize, &[usize])> {
        self.elided.get(i).and_then(|s| s.as_ref()).map(|s| (s.offset, &s.strides[..]))
    }

    /// How an Euler step reads its velocity, node `i` of shape `shape`: in place where elided,
    /// else the whole contiguous value as one run.
    pub fn runs(&self, i: usize, shape: &[usize]) -> RunView {
        let elided = self.elided.get(i).and_then(|s| s.as_ref());
        match elided.and_then(|s| runs_of(s).map(|(run, stride)| RunView { offset: s.offset, run, stride })) {
            Some(v) => v,
            None => {
                let n = shape.iter().product::<usize>();
                RunView { offset: 0, run: n.max(1), stride: n }
            }
        }
    }
}

/// A strided value as runs along its first axis, (run, stride): every later axis contiguous
/// (size-1 axes aside), the first one at any stride (`rows_of` with a row of all later axes).
/// None where a later axis is strided.
fn runs_of(s: &Strided) -> Option<(usize, usize)> {
    let run: usize = s.shape.split_first()?.1.iter().product();
    (run > 0).then(|| rows_of(s, run)).flatten().map(|stride| (run, stride))
}

/// Where the rows of a strided value lie when it is seen as rows of `group` contiguous values
/// (a norm's rows): row r at offset + (r / per)·stride + (r % per)·inner. One level (`per` = 1,
/// `inner` unused) where every row is `stride` from the last; two where the rows come in runs of
/// `per`, `inner` apart, and the runs `stride` apart.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct NormRows {
    pub offset: usize,
    pub stride: usize,
    pub per: usize,
    pub inner: usize,
}

/// The row stride of a strided value seen as rows of `group` contiguous values at one stride (a
/// rope's token rows, an attention's rows of heads). Qwen3.5's gated attention slices q out of
/// [B, T, H, 2·hd] as [B, T, H, hd]: rows of hd, 2·hd apart. None where the value is laid out
/// otherwise, two-level rows included.
fn rows_of(s: &Strided, group: usize) -> Option<usize> {
    row_levels(s, group).filter(|&(_, per, _)| per == 1).map(|(stride, _, _)| stride)
}

/// A strided value as rows of `group` contiguous values at one or two levels of strides, (stride,
/// per, inner) as `NormRows` has them: the innermost `group` values contiguous, the outer axes
/// stepping over whole rows of one stride, or of two (one size-2 axis of [q | k | v]'s q and k
/// rows, d apart, inside tokens 3·d apart). None where the value is laid out otherwise.
fn row_levels(s: &Strided, group: usize) -> Option<(usize, usize, usize)> {
    // Innermost axes (size-1 ones aside) that make up one row, contiguous.
    let mut a = s.shape.len();
    let mut inner = 1;
    while inner < group {
        a = a.checked_sub(1)?;
        let n = s.shape[a];
        if n != 1 && s.strides[a] != inner {
            return None;
        }
        inner *= n;
    }
    if !inner.is_multiple_of(group) {
        return None;
    }
    // Rows within the innermost run lie group apart; the outer axes, innermost first, each
    // step over the rows of the ones inside it, within a level; an axis that does not starts
    // the second level.
    let per = inner / group;
    // Levels as (stride, rows so far).
    let mut levels: Vec<(usize, usize)> = if per > 1 { vec![(group, per)] } else { vec![] };
    for b in (0..a).rev() {
        let n = s.shape[b];
        if n == 1 {
            continue;
        }
        let depth = levels.len();
        match levels.last_mut() {
            Some((st, rows)) if s.strides[b] == *st * *rows => *rows *= n,
            _ if depth < 2 => levels.push((s.strides[b], n)),
            _ => return None,
        }
    }
    let (stride, per, inner) = match levels[..] {
        [] => (group, 1, 0),
        [(st, _)] => (st, 1, 0),
        [(inner, per), (st, _)] => (st, per, inner),
        _ => unreachable!(),
    };
    let (first, span) = if per == 1 { (stride, group) } else { (inner, per * inner) };
    (first >= group && (per == 1 || stride >= span)).then_some((stride, per, inner))
}

fn contiguous(root: usize, shape: &[usize]) -> Strided {
    let mut strides = vec![1; shape.len()];
    for a in (0..shape.len().saturating_sub(1)).rev() {
        strides[a] = strides[a + 1] * shape[a + 1];
    }
    Strided { root, offset: 0, shape: shape.to_vec(), strides }
}

/// Strides of a reshape of a strided value to `to` without moving data, where there are: each
/// run of old axes that are laid out as one contiguous block (in the strided sense) may be split
/// or merged freely; a reshape across runs would need a copy (None). Size-1 axes get stride 0.
fn reshape_strides(shape: &[usize], strides: &[usize], to: &[usize]) -> Option<Vec<usize>> {
    // Old axes of size 1 never step: drop them, then group the rest into runs where axis a
    // steps by (size of a + 1) × stride of a + 1.
    let axes: Vec<(usize, usize)> = shape.iter().zip(strides).filter(|(&n, _)| n != 1).map(|(&n, &st)| (n, st)).collect();
    let mut runs: Vec<(usize, usize)> = vec![]; // (elements, stride of the innermost axis)
    for &(n, st) in axes.iter().rev() {
        match runs.last_mut() {
            Some((m, inner)) if st == *m * *inner => *m *= n,
            _ => runs.push((n, st)),
        }
    }
    runs.reverse();
    let mut out = vec![0; to.len()];
    let mut run = runs.len();
    let mut left = 1; // elements of the current run not yet covered by new axes
    let mut step = 0; // stride of the next new axis within the current run
    for a in (0..to.len()).rev() {
        let n = to[a];
        if n == 1 {
            continue;
        }
        if left == 1 {
            run = run.checked_sub(1)?;
            (left, step) = runs[run];
        }
        if !left.is_multiple_of(n) {
            return None;
        }
        out[a] = step;
        step *= n;
        left /= n;
    }
    (left == 1 && run == 0 || runs.is_empty()).then_some(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::{GraphBuilder, NormKind};
    use crate::tensor::DType;

    /// ada_values' pattern: temb [B, T, 3·d] + table [3, d], three slices feeding modulate and
    /// gated_residual and a binary; one slice also feeds a unary, so it must stay a copy.
    fn graph(b_: usize, t: usize) -> (Graph, [usize; 3]) {
        #![allow(clippy::many_single_char_names)]
        let d = 8;
        let store = crate::weights::WeightStore::new();
        let mut b = GraphBuilder::new(&store);
        let x = b.input("x", &[b_, t, d], DType::F32);
        let temb = b.input("temb", &[b_, t, 3 * d], DType::F32);
        let table = b.input("table", &[3, d], DType::F32);
        let t4 = b.reshape(temb, &[b_, t, 3, d]).unwrap();
        let sum = b.add(t4, table).unwrap();
        let m: Vec<_> = (0..3)
            .map(|j| {
                let s = b.slice(sum, 2, j, 1).unwrap();
                b.reshape(s, &[b_, t, d]).unwrap()
            })
            .collect();
        let y = b.modulate(x, m[1], m[0], NormKind::Rms, 1e-6).unwrap();
        let y = b.gated_residual(x, m[2], y).unwrap();
        let z = b.add(y, m[2]).unwrap();
        let z = b.add(z, m[0]).unwrap();
        let u = b.unary(m[2], crate::graph::Unary::Silu);
        let z = b.add(z, u).unwrap();
        b.output("z", z);
        let g = b.finish();
        let id = |v: crate::graph::Var| v.0;
        (g, [id(m[0]), id(m[1]), id(m[2])])
    }

    #[test]
    fn slices_feeding_only_modulation_operands_are_read_in_place() {
        for (b_, t) in [(1, 1), (2, 5), (1, 4)] {
            let (g, m) = graph(b_, t);
            let v = Views::find(&g);
            assert!(v.is_elided(m[0]) && v.is_elided(m[1]), "shift and scale rows are views");
            assert!(!v.is_elided(m[2]), "the gate also feeds a unary: copied");
            let slice0 = g.nodes[m[0]].inputs[0];
            assert!(v.is_elided(slice0), "the slice under the reshape too");
            let sum = g.nodes[slice0].inputs[0];
            assert_eq!(v.root(m[1]), sum);
            let d = 8;
            let row = v.row(m[1], &g.nodes[m[1]].shape);
            let want = RowView { offset: d, stride_b: if b_ == 1 { 0 } else { t * 3 * d }, stride_r: if t == 1 { 0 } else { 3 * d } };
            assert_eq!(row, want, "B {b_}, T {t}");
            // Not elided: plain row strides of its own buffer.
            assert_eq!(v.row(m[2], &[b_, t, d]).offset, 0);
        }
    }

    /// The action head's pattern: rows 1..1+H of a computed [G, 1+H, A] as an Euler step's
    /// velocity: read in place as G runs of H·A values, (1+H)·A apart, from A; not as its state
    /// (operand 0), nor as runs when axis 2 is strided.
    #[test]
    fn an_euler_steps_sliced_velocity_is_read_in_place() {
        let (h, a) = (8, 7);
        for g_ in [1, 2] {
            let store = crate::weights::WeightStore::new();
            let mut b = GraphBuilder::new(&store);
            let sig = b.input("sigmas", &[5], DType::F32);
            let x = b.input("x", &[1, h, a], DType::F32);
            let u = b.input("u", &[g_, 1 + h, a], DType::F32);
            let w = b.input("w", &[1], DType::F32);
            let u = b.unary(u, crate::graph::Unary::Silu);
            let v = b.slice(u, 1, 1, h).unwrap();
            let y = b.euler_step(x, v, sig, (g_ == 2).then_some(w), 0).unwrap();
            b.output("y", y);
            let g = b.finish();
            let views = Views::find(&g);
            assert!(views.is_elided(v.0), "G {g_}");
            let want = RunView { offset: a, run: h * a, stride: if g_ == 1 { h * a } else { (1 + h) * a } };
            assert_eq!(views.runs(v.0, &g.nodes[v.0].shape), want, "G {g_}");
            assert_eq!(views.runs(x.0, &[1, h, a]), RunView { offset: 0, run: h * a, stride: h * a }, "not elided: one run");
        }
        // Strided along a later axis: no runs.
        assert_eq!(runs_of(&Strided { root: 0, offset: 1, shape: vec![2, 3, 4], strides: vec![30, 5, 1] }), None);
        assert_eq!(runs_of(&Strided { root: 0, offset: 1, shape: vec![2, 1, 4], strides: vec![30, 0, 1] }), Some((4, 30)));
    }

    /// Rows of a norm's group at one stride: Qwen3.5's q (hd of every 2·hd), a contiguous value
    /// (rows group apart, several in its last axis), and layouts that are not such rows.
    #[test]
    fn norm_rows_of_strided_values() {
        let st = |shape: &[usize], strides: &[usize]| Strided { root: 0, offset: 0, shape: shape.to_vec(), strides: strides.to_vec() };
        // [B, T, H, hd] of [B, T, H, 2·hd], hd = 8.
        assert_eq!(rows_of(&st(&[2, 3, 4, 8], &[192, 64, 16, 1]), 8), Some(16));
        assert_eq!(rows_of(&st(&[1, 3, 1, 8], &[0, 64, 0, 1]), 8), Some(64), "size-1 axes step nowhere");
        assert_eq!(rows_of(&c(&[2, 3, 16]), 8), Some(8), "contiguous: rows group apart");
        assert_eq!(rows_of(&c(&[2, 3, 16]), 16), Some(16));
        assert_eq!(rows_of(&st(&[2, 3, 16], &[96, 32, 1]), 8), None, "two rows a run, runs apart: no one stride");
        assert_eq!(rows_of(&st(&[2, 3, 4, 8], &[200, 64, 16, 1]), 8), None, "the batch axis off the row stride");
        assert_eq!(rows_of(&st(&[3, 8], &[16, 2]), 8), None, "a strided row");
        assert_eq!(rows_of(&st(&[3, 12], &[16, 1]), 8), None, "the group splits no run evenly");
        // Two levels: [B, L, 2, d] of [q | k | v] ([B, L, 3·d], d = 8): q's and k's rows d apart
        // in a token, tokens 3·d apart; and Qwen3.5's k of a joined [q·gate | k | v].
        assert_eq!(row_levels(&st(&[2, 5, 2, 8], &[120, 24, 8, 1]), 8), Some((24, 2, 8)));
        assert_eq!(row_levels(&st(&[2, 3, 16], &[96, 32, 1]), 8), Some((32, 2, 8)), "two rows a run, runs apart");
        assert_eq!(row_levels(&st(&[1, 4, 3, 8], &[0, 80, 8, 1]), 8), Some((80, 3, 8)));
        assert_eq!(row_levels(&st(&[2, 3, 16], &[48, 16, 1]), 8), Some((8, 1, 0)), "contiguous: one level");
        assert_eq!(row_levels(&st(&[2, 3, 2, 8], &[100, 24, 8, 1]), 8), None, "three levels");
        assert_eq!(row_levels(&st(&[3, 2, 8], &[12, 4, 1]), 8), None, "overlapping rows");
        assert_eq!(row_levels(&st(&[3, 2, 8], &[12, 8, 1]), 8), None, "runs overlapping the next");
    }

    fn c(shape: &[usize]) -> Strided {
        contiguous(0, shape)
    }

    #[test]
    fn reshapes_that_move_data_are_not_views() {
        let c = contiguous(0, &[2, 3, 4]);
        let r = |shape: &[usize], strides: &[usize], to: &[usize]| reshape_strides(shape, strides, to);
        assert_eq!(r(&c.shape, &c.strides, &[2, 1, 3, 4]), Some(vec![12, 0, 4, 1]));
        assert_eq!(r(&c.shape, &c.strides, &[6, 4]), Some(vec![4, 1]), "a contiguous value reshapes freely");
        assert_eq!(r(&c.shape, &c.strides, &[24]), Some(vec![1]));
        // Row 1 of [2, 3, 4] along axis 1: [2, 1, 4] with strides [12, 4, 1] → two runs of 4.
        assert_eq!(r(&[2, 1, 4], &[12, 4, 1], &[2, 4]), Some(vec![12, 1]));
        assert_eq!(r(&[2, 1, 4], &[12, 4, 1], &[2, 2, 2]), Some(vec![12, 2, 1]), "splitting within a run");
        assert_eq!(r(&[2, 1, 4], &[12, 4, 1], &[8]), None, "merging across runs moves data");
        assert_eq!(r(&[2, 1, 4], &[12, 4, 1], &[4, 2]), None);
        // Step 3 of [10, 1, 6·d] → [1, 1, 6, d]: the split of the contiguous last axis.
        assert_eq!(r(&[1, 1, 48], &[48, 48, 1], &[1, 1, 6, 8]), Some(vec![0, 0, 8, 1]));
        assert_eq!(r(&[1, 1], &[5, 5], &[1]), Some(vec![0]), "all size-1");
    }
}
