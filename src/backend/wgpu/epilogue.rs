//! Fused epilogues: an activation, a gated residual or a GLU folded into the linear that
//! produces its input.
//!
//! A linear without a residual whose one consumer is an activation (the DiT and action-expert
//! FFN's GELU, the timestep MLP's SiLU, the vision tower's MLP) applies it as it stores each
//! value, after the bias; one whose one consumer is the `y` of a gated residual `x + g ⊙ y` (the
//! DiT and action-expert blocks' attention output and FFN, AdaLN-gated) stores `x + g ⊙ y`
//! instead; one whose one consumer is the `b` of a GLU `act(a) ⊙ b` with `a` made before it (the
//! Qwen3.5 SwiGLU MLP's up projection, T5's gated-GELU `wi_1`) stores `act(a) ⊙ y`. An RMSNorm
//! whose one consumer is an activation (the LTX VAE's norm → SiLU before each conv) applies it
//! too, and so does one whose one consumer is the `b` of a GLU (Qwen3.5's Gated DeltaNet output,
//! norm(o) ⊙ silu(z)) or a rope: interleaved (the LTX DiT's and the action expert's qk-norm →
//! rope: pairs (2i, 2i + 1) sit side by side in the norm's row, so the norm rotates what it
//! normalised) or rotate-half (Qwen3.5's q/k-norm → rope: the partner rot/2 away in the same
//! norm row, normalised again by the invocation that needs it). An attention whose one consumer
//! is the `b` of a GLU (Qwen3.5's gated attention, o ⊙ sigmoid(gate)) applies it as it stores
//! its output. One dispatch and one round trip through memory fewer each. The folded node then runs
//! nothing and aliases the producer's buffer in the memory plan. The kernels compute exactly what
//! the unfused ones do (the same `act` of `shaders/activation.wgsl`, the same `x + g·y`). With
//! the GPU tiling alone (`Variants::fuses_linears`), two more fold into `linear_tiled`: a concat
//! `[other ; y]` written by the linear that makes y (`ConcatFold`), and an Euler step without CFG
//! stored by the linear that makes its velocity (`EulerFold`).

use crate::graph::{Graph, Op, RopeCfg, RopePairing, Unary};

use super::kernels::elementwise::unary_code;

/// A gated residual folded into a linear: its `x` and gate `g` nodes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Gate {
    pub x: usize,
    pub g: usize,
}

/// A GLU folded into the linear, RMSNorm or attention that makes its `b`: the node `a` and the
/// activation applied to it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct GluGate {
    pub a: usize,
    pub act: Unary,
}

/// A concat `[other ; y]` along each batch's rows folded into the linear that makes y (the GPU
/// tiling alone, `Variants::fuses_linears`: the action stream's `[state ; action_in(actions)]`,
/// rebuilt every denoising step): the linear writes y's rows into the buffer of the concat node
/// `concat` after the `lead` rows of each batch and copies other's rows ([B, lead, n], made
/// before it) into those; y has `rows` rows a batch. The concat runs nothing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConcatFold {
    pub concat: usize,
    pub other: usize,
    pub lead: usize,
    pub rows: usize,
}

/// An Euler step without CFG folded into the linear that makes its velocity (the GPU tiling
/// alone: the action expert's output head, every denoising step): the step node `euler`, its x
/// and σ table and the step; its velocity `v` is the linear's output or a slice of it read in
/// place (the head's action rows, past the state row). The linear stores `x + (σ[step + 1] −
/// σ[step])·v` for the values of v alone, at v's own indices, into its buffer, which the Euler
/// step reads as.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EulerFold {
    pub euler: usize,
    pub v: usize,
    pub x: usize,
    pub sigma: usize,
    pub step: usize,
}

/// A rope folded into the RMSNorm that makes its x: its cos and sin tables and cfg.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RopeFold {
    pub cos: usize,
    pub sin: usize,
    pub cfg: RopeCfg,
}

/// Whether GLU node `glu` folds into the RMSNorm that makes its `b` whatever its `a` is (a plain
/// buffer or a view, which the norm kernels read at a row stride): the norm read by the GLU
/// alone and no output, `a` made before it, of the GLU's shape. `uses[j]`: node j's readers.
pub fn glu_folds_into_rms(g: &Graph, glu: usize, uses: &[usize], outputs: &[usize]) -> bool {
    let node = &g.nodes[glu];
    let (a, y) = (node.inputs[0], node.inputs[1]);
    let sole = uses[y] == 1 && !outputs.contains(&y);
    matches!(node.op, Op::Glu(_))
        && matches!(g.nodes[y].op, Op::RmsNorm { .. })
        && sole
        && a < y
        && !matches!(g.nodes[a].op, Op::Weight { .. })
        && g.nodes[a].shape == node.shape
}

#[derive(Clone, Debug, Default)]
pub struct Epilogues {
    /// Per linear or RMSNorm node: the activation it applies.
    act: Vec<Option<Unary>>,
    /// Per linear node: the gated residual it applies.
    gate: Vec<Option<Gate>>,
    /// Per linear, RMSNorm or attention node: the GLU it applies.
    glu: Vec<Option<GluGate>>,
    /// Per RMSNorm node: the rope it applies.
    rope: Vec<Option<RopeFold>>,
    /// Per linear node: the concat it writes its rows into (`find_for`'s `tiled` alone).
    concat: Vec<Option<ConcatFold>>,
    /// Per linear node: the Euler step it applies (`find_for`'s `tiled` alone).
    euler: Vec<Option<EulerFold>>,
    /// Per node folded into its producer (an activation, a gated residual, a GLU, a rope, a
    /// concat): that linear, RMSNorm or attention.
    folded_into: Vec<Option<usize>>,
}

impl Epilogues {
    /// `is_view(i)`: node i is read in place from another node's buffer (`views.rs`); a GLU's `a`
    /// is read at the linear's own output index, so it must be a plain buffer of its own.
    pub fn find(g: &Graph, is_view: impl Fn(usize) -> bool) -> Epilogues {
        Self::find_for(g, is_view, false)
    }

    /// As `find`, and where `tiled` (the GPU tiling's linears, `Variants::fuses_linears`) the
    /// concats folded into the linears that make their last part.
    pub fn find_for(g: &Graph, is_view: impl Fn(usize) -> bool, tiled: bool) -> Epilogues {
        let n = g.nodes.len();
        let uses = g.reader_counts();
        let outputs = g.output_nodes();
        let mut act = vec![None; n];
        let mut gate = vec![None; n];
        let mut glu = vec![None; n];
        let mut rope = vec![None; n];
        let mut concat = vec![None; n];
        let mut euler = vec![None; n];
        let mut folded_into = vec![None; n];
        let sole = |j: usize| uses[j] == 1 && !outputs.contains(&j);
        let sole_linear = |j: usize| matches!(g.nodes[j].op, Op::Linear { residual: false, .. }) && sole(j);
        let sole_rms = |j: usize| matches!(g.nodes[j].op, Op::RmsNorm { .. }) && sole(j);
        for (i, node) in g.nodes.iter().enumerate() {
            match node.op {
                Op::Unary(u) if sole_linear(node.inputs[0]) || sole_rms(node.inputs[0]) => {
                    act[node.inputs[0]] = Some(u);
                    folded_into[i] = Some(node.inputs[0]);
                }
                // x and g must exist when the linear runs: made before it.
                // y is the linear, or an activation folded into it that only this reads.
                Op::GatedResidual => {
                    let (x, gt, y) = (node.inputs[0], node.inputs[1], node.inputs[2]);
                    let lin = match folded_into[y] {
                        Some(l) if sole(y) && matches!(g.nodes[l].op, Op::Linear { .. }) => Some(l),
                        Some(_) => None,
                        None => sole_linear(y).then_some(y),
                    };
                    if let Some(l) = lin.filter(|&l| x < l && gt < l && gate[l].is_none()) {
                        gate[l] = Some(Gate { x, g: gt });
                        folded_into[i] = Some(l);
                    }
                }
                // a must exist when the linear runs, hold the output's shape in a buffer of its
                // own (not a weight, which is laid out for linears, nor a view).
                // The producer is a linear, an RMSNorm (Qwen3.5's Gated DeltaNet: norm(o) ⊙ silu(z))
                // or an attention (Qwen3.5's gated attention: o ⊙ sigmoid(gate)).
                // An RMSNorm also reads a view of a (`glu_folds_into_rms`; the Gated DeltaNet's
                // z, cut from its one input projection).
                Op::Glu(u) => {
                    let (a, y) = (node.inputs[0], node.inputs[1]);
                    let plain = !matches!(g.nodes[a].op, Op::Weight { .. }) && !is_view(a);
                    let producer = sole_linear(y) || (matches!(g.nodes[y].op, Op::Attention(_)) && sole(y));
                    if glu_folds_into_rms(g, i, &uses, &outputs) || (producer && a < y && plain && g.nodes[a].shape == node.shape) {
                        glu[y] = Some(GluGate { a, act: u });
                        folded_into[i] = Some(y);
                    }
                }
                // The tables must exist when the norm runs and be buffers of their own (read from
                // their start); the pairs must not straddle a norm row or a vec4 of the
                // subgroup kernels. Interleaved: even offsets, head dims and groups of 4.
                // Rotate-half (a partner rot/2 away): norm rows of whole heads, and offsets,
                // head dims and rot/2 of multiples of 4, so that a vec4 and its partner's lie
                // in one half together.
                // The norm may be reshaped in between (Qwen3.5's q-norm over [B, T, H, hd], its
                // rows read in place from [q | gate]): a rope reads flat indices either way.
                Op::Rope(cfg) => {
                    let (x, cos, sin) = (node.inputs[0], node.inputs[1], node.inputs[2]);
                    let x = match g.nodes[x].op {
                        Op::Reshape if sole(x) => g.nodes[x].inputs[0],
                        _ => x,
                    };
                    let (hd, off) = (cfg.head_dim, cfg.rot_offset);
                    let aligned = match (&g.nodes[x].op, cfg.pairing) {
                        (Op::RmsNorm { group, .. }, RopePairing::Interleaved) => {
                            group.is_multiple_of(4) && hd.is_multiple_of(4) && off.is_multiple_of(2)
                        }
                        (Op::RmsNorm { group, .. }, RopePairing::Half) => {
                            group.is_multiple_of(hd) && hd.is_multiple_of(4) && off.is_multiple_of(4) && cfg.rot_dims.is_multiple_of(8)
                        }
                        _ => false,
                    };
                    let tables = cos < x && sin < x && !is_view(cos) && !is_view(sin);
                    if sole_rms(x) && aligned && tables {
                        rope[x] = Some(RopeFold { cos, sin, cfg });
                        folded_into[i] = Some(x);
                    }
                }
                // [other ; y] along axis 1 of [B, rows, n]: y a linear without residual read by the
                // concat alone (so no other epilogue reads at its own index); other a plain buffer
                // made before it.
                Op::Concat { axis: 1 } if tiled && node.inputs.len() == 2 && !outputs.contains(&i) => {
                    let (other, y) = (node.inputs[0], node.inputs[1]);
                    let (os, ys) = (&g.nodes[other].shape, &g.nodes[y].shape);
                    let fits = os.len() == 3 && ys.len() == 3 && os[0] == ys[0] && os[2] == ys[2];
                    if sole_linear(y) && fits && other < y && !is_view(other) {
                        concat[y] = Some(ConcatFold { concat: i, other, lead: os[1], rows: ys[1] });
                        folded_into[i] = Some(y);
                    }
                }
                // x + dt·v with v a linear without residual or another epilogue, read by the step
                // alone, directly or through a slice read in place that the step alone reads; x
                // and σ plain buffers made before it (x lives until the step, after the linear).
                Op::EulerStep { step, cfg: false } if tiled && !outputs.contains(&node.inputs[1]) => {
                    let (x, v, sigma) = (node.inputs[0], node.inputs[1], node.inputs[2]);
                    let lin = match g.nodes[v].op {
                        Op::Slice { .. } if is_view(v) && sole(v) => g.nodes[v].inputs[0],
                        _ => v,
                    };
                    let bare = act[lin].is_none() && gate[lin].is_none() && glu[lin].is_none() && concat[lin].is_none();
                    let ready = x < lin && sigma < lin && !is_view(x) && !is_view(sigma);
                    if sole_linear(lin) && bare && ready {
                        euler[lin] = Some(EulerFold { euler: i, v, x, sigma, step });
                        folded_into[i] = Some(lin);
                    }
                }
                _ => {}
            }
        }
        Epilogues { act, gate, glu, rope, concat, euler, folded_into }
    }

    /// The `EPI_ACT` / `NORM_ACT` constant of a linear or RMSNorm node: 0, or 1 + the code of the
    /// activation it applies.
    pub fn act_param(&self, node: usize) -> u32 {
        self.act.get(node).copied().flatten().map_or(0, |u| 1 + unary_code(u))
    }

    /// The gated residual linear `linear` applies, if any.
    pub fn gate(&self, linear: usize) -> Option<Gate> {
        self.gate.get(linear).copied().flatten()
    }

    /// The GLU linear, RMSNorm or attention `linear` applies, if any.
    pub fn glu(&self, linear: usize) -> Option<GluGate> {
        self.glu.get(linear).copied().flatten()
    }

    /// The `EPI_GLU` / `NORM_GLU` / `ATT_GLU` constant of linear, RMSNorm or attention `linear`:
    /// 0, or 1 + the code of the activation applied to the GLU's `a`.
    pub fn glu_param(&self, linear: usize) -> u32 {
        self.glu(linear).map_or(0, |g| 1 + unary_code(g.act))
    }

    /// The concat linear `linear` writes its rows into, if any.
    pub fn concat(&self, linear: usize) -> Option<ConcatFold> {
        self.concat.get(linear).copied().flatten()
    }

    /// (linear, values): the linears whose buffers hold the concat folded into them, larger than
    /// their own output (for the memory plan).
    pub fn grown(&self, g: &Graph) -> Vec<(usize, usize)> {
        let folds = self.concat.iter().enumerate().filter_map(|(l, c)| c.map(|c| (l, c.concat)));
        folds.map(|(l, c)| (l, g.nodes[c].shape.iter().product())).collect()
    }

    /// The Euler step linear `linear` applies, if any.
    pub fn euler(&self, linear: usize) -> Option<EulerFold> {
        self.euler.get(linear).copied().flatten()
    }

    /// The rope RMSNorm `norm` applies, if any.
    pub fn rope(&self, norm: usize) -> Option<RopeFold> {
        self.rope.get(norm).copied().flatten()
    }

    /// The linear, RMSNorm or attention node `i` (an activation, a gated residual, a GLU, a rope)
    /// is folded into, if it is.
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
        let gt = b.input("g", &[1, 1, 8], DType::F32);
        let x3 = b.reshape(s3, &[1, 2, 8]).unwrap();
        let d = b.linear(x3, "a", 8, false).unwrap();
        let r = b.gated_residual(x3, gt, d).unwrap(); // folds: x3 and g come first
        let d2 = b.linear(r, "b", 8, false).unwrap();
        let late = b.input("late", &[1, 2, 8], DType::F32);
        let r2 = b.gated_residual(late, gt, d2).unwrap(); // x made after the linear: no
        b.output("y", r2);
        let g = b.finish();
        let e = Epilogues::find(&g, |_| false);
        assert_eq!(e.folded_into(ga.0), Some(a.0));
        assert_eq!(e.act_param(a.0), 1 + unary_code(Unary::GeluTanh));
        assert_eq!((e.folded_into(s1.0), e.act_param(l.0)), (None, 0));
        assert_eq!((e.folded_into(s3.0), e.act_param(c.0)), (None, 0));
        assert_eq!((e.folded_into(r.0), e.gate(d.0)), (Some(d.0), Some(Gate { x: x3.0, g: gt.0 })));
        assert_eq!((e.folded_into(r2.0), e.gate(d2.0)), (None, None));
    }
    #[test]
    fn a_glu_folds_into_the_rms_norm_or_attention_that_makes_its_b() {
        let ws = WeightStore::new();
        let mut b = GraphBuilder::new(&ws);
        let (x, z) = (b.input("x", &[3, 16], DType::F32), b.input("z", &[3, 16], DType::F32));
        let n1 = b.rms_norm(x, None, 8, 1e-6, false).unwrap();
        let g1 = b.glu(z, n1, Unary::Silu).unwrap(); // folds: z made first
        let n2 = b.rms_norm(g1, None, 8, 1e-6, false).unwrap();
        let late = b.unary(x, Unary::Relu);
        let g2 = b.glu(late, n2, Unary::Silu).unwrap(); // a made after the norm: no
        let n3 = b.rms_norm(g2, None, 16, 1e-6, false).unwrap();
        let g3 = b.glu(z, n3, Unary::Sigmoid).unwrap(); // n3 read twice: no
        let y = b.binary(g3, n3, crate::graph::Binary::Add).unwrap();
        let q = b.reshape(y, &[1, 3, 16]).unwrap();
        let cfg = crate::graph::AttnCfg {
            n_heads: 2,
            n_kv_heads: 2,
            head_dim: 8,
            scale: 0.5,
            causal: true,
            mask: crate::graph::MaskKind::None,
            two_segments: false,
        };
        let o = b.attention(q, q, q, None, None, cfg).unwrap();
        let z3 = b.reshape(z, &[1, 3, 16]).unwrap();
        let z3 = b.unary(z3, Unary::Relu);
        let g4 = b.glu(z3, o, Unary::Sigmoid).unwrap(); // no: z3 made after the attention
        let o2 = b.attention(g4, g4, g4, None, None, cfg).unwrap();
        let g5 = b.glu(z3, o2, Unary::Sigmoid).unwrap(); // folds
        b.output("y", g5);
        let g = b.finish();
        let e = Epilogues::find(&g, |_| false);
        assert_eq!((e.folded_into(g4.0), e.glu_param(o.0)), (None, 0));
        assert_eq!((e.folded_into(g5.0), e.glu_param(o2.0)), (Some(o2.0), 1 + unary_code(Unary::Sigmoid)));
        assert_eq!((e.folded_into(g1.0), e.glu_param(n1.0)), (Some(n1.0), 1 + unary_code(Unary::Silu)));
        assert_eq!((e.folded_into(g2.0), e.glu_param(n2.0)), (None, 0));
        assert_eq!((e.folded_into(g3.0), e.glu_param(n3.0)), (None, 0));
    }
    #[test]
    fn a_rope_folds_into_the_rms_norm_it_alone_reads() {
        let ws = WeightStore::new();
        let mut b = GraphBuilder::new(&ws);
        let (cos, sin) = (b.input("cos", &[1, 3, 8], DType::F32), b.input("sin", &[1, 3, 8], DType::F32));
        let (cos7, sin7) = (b.input("cos7", &[1, 3, 7], DType::F32), b.input("sin7", &[1, 3, 7], DType::F32));
        let x = b.input("x", &[1, 3, 32], DType::F32);
        let cfg = |pairing, rot_offset| RopeCfg { pairing, n_heads: 2, head_dim: 16, rot_offset, rot_dims: 16 - rot_offset };
        let n1 = b.rms_norm(x, None, 32, 1e-6, false).unwrap();
        let r1 = b.rope(n1, cos, sin, cfg(RopePairing::Interleaved, 0)).unwrap(); // folds
        let n2 = b.rms_norm(r1, None, 32, 1e-6, false).unwrap();
        let r2 = b.rope(n2, cos, sin, cfg(RopePairing::Half, 0)).unwrap(); // rotate half, rows of whole heads: folds
        let n3 = b.rms_norm(r2, None, 32, 1e-6, false).unwrap();
        let r3 = b.rope(n3, cos, sin, cfg(RopePairing::Interleaved, 0)).unwrap(); // n3 read twice: no
        let s3 = b.add(r3, n3).unwrap();
        let n4 = b.rms_norm(s3, None, 32, 1e-6, false).unwrap();
        let late = b.input("late", &[1, 3, 8], DType::F32);
        let r4 = b.rope(n4, late, sin, cfg(RopePairing::Interleaved, 0)).unwrap(); // cos made after: no
        let n5 = b.rms_norm(r4, None, 32, 1e-6, false).unwrap();
        let r5 = b.rope(n5, cos7, sin7, cfg(RopePairing::Interleaved, 2)).unwrap(); // even offset: folds
        let n6 = b.rms_norm(r5, None, 32, 1e-6, false).unwrap();
        let r6 = b.rope(n6, cos7, sin7, cfg(RopePairing::Half, 2)).unwrap(); // rotate half, offset 2: no
        let n7 = b.rms_norm(r6, None, 8, 1e-6, false).unwrap();
        let r7 = b.rope(n7, cos, sin, cfg(RopePairing::Half, 0)).unwrap(); // rows of half a head: no
        b.output("y", r7);
        let g = b.finish();
        let e = Epilogues::find(&g, |_| false);
        assert_eq!(e.folded_into(r1.0), Some(n1.0));
        assert_eq!(e.rope(n1.0), Some(RopeFold { cos: cos.0, sin: sin.0, cfg: cfg(RopePairing::Interleaved, 0) }));
        for (r, n) in [(r3, n3), (r4, n4), (r6, n6), (r7, n7)] {
            assert_eq!((e.folded_into(r.0), e.rope(n.0)), (None, None));
        }
        assert_eq!(e.folded_into(r2.0), Some(n2.0));
        assert_eq!(e.folded_into(r5.0), Some(n5.0));
        // A view's tables are read at an offset the norm does not know: no.
        let e = Epilogues::find(&g, |i| i == cos.0);
        assert_eq!((e.folded_into(r1.0), e.rope(n1.0)), (None, None));
    }

    #[test]
    fn a_concat_folds_into_the_linear_that_makes_its_last_part_on_the_gpu_tiling() {
        let mut ws = WeightStore::new();
        ws.insert_f32("l.weight", &[8, 4], vec![0.5; 32]);
        let mut b = GraphBuilder::new(&ws);
        let state = b.input("state", &[2, 1, 8], DType::F32);
        let x = b.input("x", &[2, 3, 4], DType::F32);
        let y1 = b.linear(x, "l", 8, false).unwrap();
        let c1 = b.concat(&[state, y1], 1).unwrap(); // folds
        let s1 = b.unary(c1, Unary::Relu);
        let y2 = b.linear(x, "l", 8, false).unwrap();
        let c2 = b.concat(&[y2, state], 1).unwrap(); // the linear is the first part: no
        let y3 = b.linear(x, "l", 8, false).unwrap();
        let late = b.unary(state, Unary::Neg);
        let c3 = b.concat(&[late, y3], 1).unwrap(); // the other part made after the linear: no
        let r = b.input("r", &[2, 3, 8], DType::F32);
        let y4 = b.linear_res(x, "l", 8, false, Some(r)).unwrap();
        let c4 = b.concat(&[state, y4], 1).unwrap(); // a residual linear: no
        let y5 = b.linear(x, "l", 8, false).unwrap();
        let c5 = b.concat(&[state, y5], 1).unwrap(); // an output: no
        for (i, c) in [s1, c2, c3, c4].into_iter().enumerate() {
            b.output(&format!("o{i}"), c);
        }
        b.output("c5", c5);
        let g = b.finish();
        let e = Epilogues::find_for(&g, |_| false, true);
        assert_eq!(
            (e.folded_into(c1.0), e.concat(y1.0)),
            (Some(y1.0), Some(ConcatFold { concat: c1.0, other: state.0, lead: 1, rows: 3 }))
        );
        assert_eq!(e.grown(&g), vec![(y1.0, 2 * 4 * 8)]);
        for (c, y) in [(c2, y2), (c3, y3), (c4, y4), (c5, y5)] {
            assert_eq!((e.folded_into(c.0), e.concat(y.0)), (None, None));
        }
        // Not without the GPU tiling, nor where the other part is a view.
        assert_eq!(Epilogues::find(&g, |_| false).concat(y1.0), None);
        assert_eq!(Epilogues::find_for(&g, |i| i == state.0, true).concat(y1.0), None);
    }

    #[test]
    fn a_glu_folds_into_the_linear_that_makes_its_b() {
        let mut ws = WeightStore::new();
        for name in ["gate", "up"] {
            ws.insert_f32(&format!("{name}.weight"), &[8, 8], vec![0.5; 64]);
        }
        let mut b = GraphBuilder::new(&ws);
        let x = b.input("x", &[2, 8], DType::F32);
        let g = b.linear(x, "gate", 8, false).unwrap();
        let u = b.linear(x, "up", 8, false).unwrap();
        let y = b.glu(g, u, Unary::Silu).unwrap(); // folds into up: g made first
        let u2 = b.linear(y, "up", 8, false).unwrap();
        let g2 = b.linear(y, "gate", 8, false).unwrap();
        let y2 = b.glu(g2, u2, Unary::Silu).unwrap(); // a made after the linear: no
        let u3 = b.linear(y2, "up", 8, false).unwrap();
        let y3 = b.glu(x, u3, Unary::GeluTanh).unwrap(); // a is a view: no
        let u4 = b.linear(y3, "up", 8, false).unwrap();
        let y4 = b.glu(y3, u4, Unary::GeluTanh).unwrap(); // folds: a is a plain value
        b.output("y", y4);
        let graph = b.finish();
        let e = Epilogues::find(&graph, |i| i == x.0);
        assert_eq!((e.folded_into(y.0), e.glu(u.0)), (Some(u.0), Some(GluGate { a: g.0, act: Unary::Silu })));
        assert_eq!(e.glu_param(u.0), 1 + unary_code(Unary::Silu));
        assert_eq!((e.folded_into(y2.0), e.glu(u2.0), e.glu_param(u2.0)), (None, None, 0));
        assert_eq!((e.folded_into(y3.0), e.glu(u3.0)), (None, None));
        assert_eq!((e.folded_into(y4.0), e.glu(u4.0)), (Some(u4.0), Some(GluGate { a: y3.0, act: Unary::GeluTanh })));
    }
}
