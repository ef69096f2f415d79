//! The graph IR: ops with static shapes. Model code builds a `Graph` once
//! (see `builder.rs`); a backend compiles it into an executable and runs it.
//! Nothing here knows about devices, buffers or command encoders.

use std::sync::Arc;

use serde::Serialize;

use crate::tensor::DType;

pub type NodeId = usize;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
pub enum Unary {
    Silu,
    /// tanh approximation (`gelu_pytorch_tanh`, T5's `gelu_new`).
    GeluTanh,
    /// exact erf GELU.
    GeluErf,
    Sigmoid,
    Exp,
    /// log(1 + e^x), computed stably.
    Softplus,
    Relu,
    Neg,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
pub enum Binary {
    Add,
    Sub,
    Mul,
    Div,
}

/// Which norm a fused AdaLN modulate applies before `(1 + scale) + shift`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
pub enum NormKind {
    Rms,
    Layer,
}

/// How RoPE pairs dimensions within a head.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
pub enum RopePairing {
    /// (i, i + rot/2): HF "rotate_half" (Qwen, vision towers).
    Half,
    /// (2i, 2i + 1): LTX-Video's interleaved pairs.
    Interleaved,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct RopeCfg {
    pub pairing: RopePairing,
    pub n_heads: usize,
    pub head_dim: usize,
    /// First rotated dim within each head (dims before it pass through).
    pub rot_offset: usize,
    /// Number of rotated dims (even); the cos/sin tables have rot_dims/2 columns.
    pub rot_dims: usize,
}

/// Additive attention mask, broadcast over heads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum MaskKind {
    None,
    /// [B or 1, Lq, Lk_total] additive bias.
    Full,
    /// [B, Lk_total] additive bias per key (key padding).
    Keys,
    /// [B or 1, H, Lq, Lk_total] additive bias per head (T5's relative position bias).
    HeadBias,
    /// `HeadBias` plus a `Keys` mask [B, Lk_total] added on top; inputs: bias, then key mask
    /// (build it with `GraphBuilder::attention_biased`).
    HeadBiasKeys,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct AttnCfg {
    pub n_heads: usize,
    pub n_kv_heads: usize,
    pub head_dim: usize,
    /// Multiplies q·k (1/√d usually; 1 for T5).
    pub scale: f32,
    /// Query i sees key j iff j ≤ i + (Lk_total − Lq).
    pub causal: bool,
    pub mask: MaskKind,
    /// Keys/values come in two segments read in place (joint attention):
    /// inputs then are q, k1, v1, k2, v2 [, mask].
    pub two_segments: bool,
}

/// Shapes of a gated delta rule (Gated DeltaNet core), see `Op::GatedDeltaRule`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct DeltaCfg {
    pub n_k_heads: usize,
    pub n_v_heads: usize,
    pub k_dim: usize,
    pub v_dim: usize,
}

impl DeltaCfg {
    /// Channels of the packed `[q | k | v]` input row.
    pub fn channels(&self) -> usize {
        2 * self.n_k_heads * self.k_dim + self.n_v_heads * self.v_dim
    }
}

/// A 3-D convolution over channels-last activations [F, H, W, C_in] → [F', H', W', C_out].
/// The weight is `[C_out, C_in, kt, kh, kw]` as PyTorch stores it. Time is padded by
/// replicating frames (`pad_t` = copies of the first / last frame: LTX's causal and
/// non-causal padding), space by zeros (`pad_h` rows above/below, `pad_w` columns
/// left/right; asymmetric pads let a band of rows read its neighbours' rows instead).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
pub struct Conv3dCfg {
    pub kernel: [usize; 3],
    pub stride: [usize; 3],
    pub pad_t: [usize; 2],
    pub pad_h: [usize; 2],
    pub pad_w: [usize; 2],
    pub bias: bool,
    /// A residual [F', H', W', C_out] added to the output.
    pub residual: bool,
}

impl Conv3dCfg {
    /// Output (frames, rows, cols) for an input of (frames, rows, cols), if at least one.
    pub fn out_dims(&self, f: usize, h: usize, w: usize) -> Option<[usize; 3]> {
        let dims = [(f, self.pad_t), (h, self.pad_h), (w, self.pad_w)];
        let mut out = [0; 3];
        for (i, &(n, p)) in dims.iter().enumerate() {
            let padded = n + p[0] + p[1];
            if n == 0 || self.stride[i] == 0 || self.kernel[i] == 0 || padded < self.kernel[i] {
                return None;
            }
            out[i] = (padded - self.kernel[i]) / self.stride[i] + 1;
        }
        Some(out)
    }
}

#[derive(Clone, Debug, Serialize)]
pub enum Op {
    /// A per-run input, uploaded on every run.
    Input {
        name: String,
    },
    /// A named weight from the store. `for_linear`: consumed as the `[N, K]` matrix of a
    /// linear, so a backend may store it in another layout; otherwise rows as stored. With
    /// `parts`, the rows of those weights stacked (`WeightStore::rows_of`: one linear for
    /// several over the same x), `name` naming the whole.
    Weight {
        name: String,
        for_linear: bool,
        #[serde(skip_serializing_if = "Vec::is_empty")]
        parts: Vec<String>,
    },
    /// A small constant made at build time (RoPE tables, position ids).
    Constant {
        #[serde(skip)]
        data: Arc<Vec<f32>>,
    },
    /// y = x Wᵀ (+ b) (+ residual); inputs x [.., K], W [N, K], (b [N]), (residual [.., N]).
    Linear {
        bias: bool,
        residual: bool,
    },
    /// Batched a [B, M, K] × b ([B, K, N] or, with trans_b, [B, N, K]).
    MatMul {
        trans_b: bool,
    },
    /// Fused attention with online softmax; q [B, Lq, H·d], k/v [B, Lk, Hkv·d] → [B, Lq, H·d].
    Attention(AttnCfg),
    /// Softmax over the last axis.
    Softmax,
    /// x·rsqrt(mean(x²)+eps) over groups of `group` values (the last dim, or a head),
    /// times w or (1 + w) when affine; inputs x (, w [n·group]: n rows of weights, group r
    /// scaled by row r mod n; n = 1 but where several norms run as one, `weight_rows`).
    RmsNorm {
        eps: f32,
        plus_one: bool,
        group: usize,
        affine: bool,
    },
    /// (x − mean)·rsqrt(var + eps) over the last dim (· w + b when affine).
    LayerNorm {
        eps: f32,
        affine: bool,
    },
    /// AdaLN: norm(x)(1 + scale) + shift, norm without affine; x [B, R, D], scale/shift
    /// [B|1, R|1, D].
    Modulate {
        norm: NormKind,
        eps: f32,
    },
    /// x + g ⊙ y with g [B|1, R|1, D] broadcast like `Modulate`.
    GatedResidual,
    Unary(Unary),
    /// act(a) ⊙ b (SwiGLU with Silu, gated GELU with GeluTanh).
    Glu(Unary),
    /// Elementwise with numpy broadcasting of either side.
    Binary(Binary),
    /// x·mul + add.
    Affine {
        mul: f32,
        add: f32,
    },
    /// Rotary embedding; inputs x [B, L, H·d], cos, sin [B|1, L, rot_dims/2].
    Rope(RopeCfg),
    /// Rows of a table [V, D] (packed dtype allowed) at i32 ids [..] → [.., D].
    Gather,
    /// Same data, new shape (no copy).
    Reshape,
    Permute {
        perm: Vec<usize>,
    },
    Slice {
        axis: usize,
        start: usize,
        len: usize,
    },
    Concat {
        axis: usize,
    },
    /// Causal depthwise conv over time: x [B, L, C], w (C·K values, K last, e.g. the
    /// checkpoint's [C, 1, K]); y[b, t, c] = Σ_j w[c, j]·x[b, t − (K−1) + j, c] (zero
    /// before t = 0), then SiLU when `silu`.
    CausalConv1d {
        silu: bool,
    },
    /// Gated delta rule with its input preparation fused (Qwen3.5 Gated DeltaNet):
    /// inputs qkv [B, L, 2·nk·dk + nv·dv] (flat `[q | k | v]`, head-major), a [B, L, nv],
    /// b [B, L, nv], A_log [nv], dt_bias [nv] → o [B, L, nv·dv]. Per token: q, k are
    /// L2-normalized `x·rsqrt(Σx² + 1e-6)`, q scaled by dk^−½, β = sigmoid(b),
    /// g = −exp(A_log)·softplus(a + dt_bias); value head h uses key head h / (nv / nk);
    /// per head S₀ = 0 ∈ R^{dk×dv}: `S ← e^g S; δ = β(v − Sᵀk); S ← S + k δᵀ; o = Sᵀq`.
    GatedDeltaRule(DeltaCfg),
    /// 3-D convolution, channels-last; inputs x, w (, b) (, residual).
    Conv3d(Conv3dCfg),
    /// Space-to-depth over a channels-last [F, H, W, C] → [F/s0, H/s1, W/s2, C·s0·s1·s2/group]:
    /// channel `c·s0s1s2 + (t·s1 + h)·s2 + w` (c, t, h, w order), then the mean of each run
    /// of `group` consecutive channels. `pad_t` copies of frame 0 are prepended first.
    SpaceToDepth {
        stride: [usize; 3],
        group: usize,
        pad_t: usize,
    },
    /// The inverse arrangement: [F, H, W, C·s0·s1·s2] → [F·s0 − drop_t, H·s1, W·s2, C], dropping
    /// the first `drop_t` output frames.
    DepthToSpace {
        stride: [usize; 3],
        drop_t: usize,
    },
    /// One flow-matching Euler step fused with the CFG combine (the device twin of
    /// `sampler::euler_step` ∘ `sampler::cfg_combine`): inputs x [R, ..], v [G·R, ..] (G = 2 with
    /// `cfg`: the guided rows, then the unguided ones), the σ table [S] and, with `cfg`, the scale
    /// w [1] → `x + (σ[step + 1] − σ[step])·(v_u + w·(v_c − v_u))` (`v_c` alone without `cfg`),
    /// in f32, in this order.
    EulerStep {
        step: usize,
        cfg: bool,
    },
    /// The timestep sinusoid computed from the σ table: `t = σ[step]·scale` (with `row_steps`,
    /// row b takes `σ[step + b]`: every step of a loop at once), 0 for the first `clean` tokens of
    /// every row (joint mode's conditioning frame), then `[cos(t·f_0..h) | sin(t·f_0..h)]`;
    /// inputs σ [S] and the frequencies f [h] → [B, T, 2h].
    TimestepSinusoid {
        step: usize,
        scale: f32,
        clean: usize,
        row_steps: bool,
    },
}

impl Op {
    /// Short kind name for dumps and counters.
    pub fn kind(&self) -> &'static str {
        match self {
            Op::Input { .. } => "input",
            Op::Weight { .. } => "weight",
            Op::Constant { .. } => "constant",
            Op::Linear { .. } => "linear",
            Op::MatMul { .. } => "matmul",
            Op::Attention(_) => "attention",
            Op::Softmax => "softmax",
            Op::RmsNorm { .. } => "rms_norm",
            Op::LayerNorm { .. } => "layer_norm",
            Op::Modulate { .. } => "modulate",
            Op::GatedResidual => "gated_residual",
            Op::Unary(_) => "unary",
            Op::Glu(_) => "glu",
            Op::Binary(_) => "binary",
            Op::Affine { .. } => "affine",
            Op::Rope(_) => "rope",
            Op::Gather => "gather",
            Op::Reshape => "reshape",
            Op::Permute { .. } => "permute",
            Op::Slice { .. } => "slice",
            Op::Concat { .. } => "concat",
            Op::CausalConv1d { .. } => "causal_conv1d",
            Op::GatedDeltaRule(_) => "gated_delta_rule",
            Op::Conv3d(_) => "conv3d",
            Op::SpaceToDepth { .. } => "space_to_depth",
            Op::DepthToSpace { .. } => "depth_to_space",
            Op::EulerStep { .. } => "euler_step",
            Op::TimestepSinusoid { .. } => "timestep_sinusoid",
        }
    }
    /// Leaves hold data that is not computed by a kernel.
    pub fn is_leaf(&self) -> bool {
        matches!(self, Op::Input { .. } | Op::Weight { .. } | Op::Constant { .. })
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct Node {
    pub op: Op,
    pub inputs: Vec<NodeId>,
    pub shape: Vec<usize>,
    pub dtype: DType,
    /// Scoped name, e.g. `layers.3.self_attn.q_proj`.
    pub name: String,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct Graph {
    pub nodes: Vec<Node>,
    /// Named outputs, in order.
    pub outputs: Vec<(String, NodeId)>,
}

impl Graph {
    pub fn inputs(&self) -> impl Iterator<Item = (&str, &Node)> {
        self.nodes.iter().filter_map(|n| match &n.op {
            Op::Input { name } => Some((name.as_str(), n)),
            _ => None,
        })
    }

    /// `mark` with every node that a marked node reads, directly or through others, marked too
    /// (a node comes after its inputs).
    pub fn with_inputs(&self, mut mark: Vec<bool>) -> Vec<bool> {
        for i in (0..self.nodes.len()).rev() {
            if mark[i] {
                for &j in &self.nodes[i].inputs {
                    mark[j] = true;
                }
            }
        }
        mark
    }

    /// The nodes where `keep` (closed under inputs), renumbered in order, with `outputs`
    /// (indices into `self`).
    pub fn keep_nodes(&self, keep: &[bool], outputs: Vec<(String, NodeId)>) -> Graph {
        let mut new_id = vec![usize::MAX; self.nodes.len()];
        let mut nodes = vec![];
        for (i, node) in self.nodes.iter().enumerate().filter(|&(i, _)| keep[i]) {
            new_id[i] = nodes.len();
            nodes.push(Node { inputs: node.inputs.iter().map(|&j| new_id[j]).collect(), ..node.clone() });
        }
        Graph { nodes, outputs: outputs.into_iter().map(|(name, o)| (name, new_id[o])).collect() }
    }

    /// The nodes the outputs are, in the outputs' order.
    pub fn output_nodes(&self) -> Vec<NodeId> {
        self.outputs.iter().map(|&(_, o)| o).collect()
    }

    /// Per node, how many times the other nodes read it (a node reading it twice counts twice).
    pub fn reader_counts(&self) -> Vec<usize> {
        let mut uses = vec![0; self.nodes.len()];
        for node in &self.nodes {
            for &j in &node.inputs {
                uses[j] += 1;
            }
        }
        uses
    }

    /// The nodes that every run needs: what the outputs read, directly or through others, and
    /// every graph input (a caller supplies each input the graph declares, read or not).
    pub fn live_nodes(&self) -> Vec<bool> {
        let outputs = self.output_nodes();
        self.with_inputs((0..self.nodes.len()).map(|i| outputs.contains(&i) || matches!(self.nodes[i].op, Op::Input { .. })).collect())
    }

    /// This graph without the nodes that no output reads (`live_nodes`), renumbered in order;
    /// None where every node is live. A model may build a value that one configuration does not
    /// read (the last DiT block's query in the fast video pass, which only needs its K/V); a
    /// device backend then neither runs it nor holds memory for it.
    pub fn without_dead_nodes(&self) -> Option<Graph> {
        let live = self.live_nodes();
        (!live.iter().all(|&l| l)).then(|| self.keep_nodes(&live, self.outputs.clone()))
    }

    /// Per node, the index of the last node that reads it (outputs live to the end).
    pub fn last_uses(&self) -> Vec<usize> {
        let mut last: Vec<usize> = (0..self.nodes.len()).collect();
        for (i, n) in self.nodes.iter().enumerate() {
            for &j in &n.inputs {
                last[j] = last[j].max(i);
            }
        }
        for &(_, o) in &self.outputs {
            last[o] = usize::MAX;
        }
        last
    }

    /// A copy in which every computed node is also an output (for node-by-node debugging).
    pub fn with_all_outputs(&self) -> Graph {
        let mut g = self.clone();
        g.outputs = self
            .nodes
            .iter()
            .enumerate()
            .filter(|(_, n)| !n.op.is_leaf() && !matches!(n.op, Op::Reshape))
            .map(|(i, n)| (format!("#{i} {}", n.name), i))
            .collect();
        g
    }

    /// Counts of nodes by op kind (for dumps and benches).
    pub fn op_histogram(&self) -> std::collections::BTreeMap<&'static str, usize> {
        let mut h = std::collections::BTreeMap::new();
        for n in &self.nodes {
            *h.entry(n.op.kind()).or_insert(0) += 1;
        }
        h
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("graph serializes")
    }
}

#[cfg(test)]
mod tests {
    use crate::graph::{GraphBuilder, Unary};
    use crate::tensor::DType;
    use crate::weights::WeightStore;

    /// A chain that no output reads goes, renumbered; an unread graph input stays (callers supply
    /// every declared input); a graph whose every node is live comes back as None.
    #[test]
    fn dead_nodes_are_dropped_and_inputs_kept() {
        let ws = WeightStore::new();
        let mut b = GraphBuilder::new(&ws);
        let x = b.input("x", &[2, 4], DType::F32);
        let unread = b.input("unread", &[3], DType::F32);
        let dead = b.unary(x, Unary::Silu);
        let dead = b.add(dead, x).unwrap();
        let y = b.unary(x, Unary::GeluErf);
        let _ = b.unary(dead, Unary::Silu);
        b.output("y", y);
        let g = b.finish();
        let p = g.without_dead_nodes().expect("three dead nodes");
        assert_eq!(p.nodes.len(), 3, "x, unread, y");
        assert_eq!(p.nodes.iter().map(|n| n.name.as_str()).collect::<Vec<_>>(), ["x", "unread", g.nodes[y.0].name.as_str()]);
        assert_eq!(p.outputs, [("y".to_string(), 2)]);
        assert_eq!(p.nodes[2].inputs, [0]);
        assert!(matches!(&p.nodes[1].op, crate::graph::Op::Input { name } if name == "unread"));
        assert_eq!(g.nodes[unread.0].name, p.nodes[1].name);
        assert!(p.without_dead_nodes().is_none(), "nothing left to drop");
    }
}
