//! The CPU reference backend: interprets a graph node by node with the plain
//! reference ops in this folder. Obviously correct first, fast never.

pub mod attention;
pub mod conv1d;
pub mod conv3d;
pub mod deltanet;
pub mod elementwise;
pub mod layout;
pub mod linear;
pub mod norm;
pub mod rope;
pub mod sampler;

use std::collections::HashMap;
use std::sync::Arc;

use super::{check_inputs, Backend, BackendKind, Executable};
use crate::error::Result;
use crate::graph::{Graph, MaskKind, Op};
use crate::tensor::Tensors;
use crate::tensor::{Data, Tensor};
use crate::weights::WeightStore;

pub struct CpuBackend;

impl Backend for CpuBackend {
    fn kind(&self) -> BackendKind {
        BackendKind::Cpu
    }
    fn name(&self) -> String {
        "cpu (reference)".into()
    }
    fn compile(&self, graph: &Graph, weights: &WeightStore) -> Result<Box<dyn Executable>> {
        // Values no output reads are not computed (the device backend drops them too).
        let graph = graph.without_dead_nodes().unwrap_or_else(|| graph.clone());
        // Weights are widened to f32 once, here, not on every run.
        let mut w = HashMap::new();
        for (i, n) in graph.nodes.iter().enumerate() {
            match &n.op {
                Op::Weight { name, parts, .. } => {
                    w.insert(i, Arc::new(weights.resolve(name, parts)?.to_f32()?));
                }
                Op::Constant { data } => {
                    w.insert(i, data.clone());
                }
                _ => {}
            }
        }
        Ok(Box::new(CpuExec { graph, leaves: w }))
    }
}

pub struct CpuExec {
    graph: Graph,
    leaves: HashMap<usize, Arc<Vec<f32>>>,
}

#[derive(Clone)]
enum Val {
    F(Arc<Vec<f32>>),
    I(Arc<Vec<i32>>),
}

impl Val {
    fn f(&self) -> &[f32] {
        match self {
            Val::F(v) => v,
            Val::I(_) => panic!("graph builder guarantees f32 here"),
        }
    }
}

impl Executable for CpuExec {
    fn run(&mut self, inputs: &Tensors) -> Result<Tensors> {
        let g = &self.graph;
        check_inputs(g, inputs)?;
        let last = g.last_uses();
        let mut vals: Vec<Option<Val>> = vec![None; g.nodes.len()];
        for (i, node) in g.nodes.iter().enumerate() {
            let get = |j: usize| vals[j].as_ref().expect("value computed before use");
            let fin = |j: usize| get(node.inputs[j]).f();
            let sh = |j: usize| g.nodes[node.inputs[j]].shape.as_slice();
            let out: Val = match &node.op {
                Op::Input { name } => match &inputs[name].data {
                    Data::F32(v) => Val::F(Arc::new(v.clone())),
                    Data::I32(v) => Val::I(Arc::new(v.clone())),
                },
                Op::Weight { .. } | Op::Constant { .. } => Val::F(self.leaves[&i].clone()),
                Op::Linear { bias, residual } => {
                    let (k, n) = (sh(1)[1], sh(1)[0]);
                    let m = fin(0).len() / k;
                    let b = if *bias { Some(fin(2)) } else { None };
                    let r = if *residual { Some(fin(node.inputs.len() - 1)) } else { None };
                    Val::F(Arc::new(linear::linear(fin(0), fin(1), b, r, m, k, n)))
                }
                Op::MatMul { trans_b } => {
                    let (sa, sb) = (sh(0), sh(1));
                    let n = if *trans_b { sb[1] } else { sb[2] };
                    Val::F(Arc::new(linear::matmul(fin(0), fin(1), sa[0], sa[1], sa[2], n, *trans_b)))
                }
                Op::Attention(cfg) => {
                    let qs = sh(0);
                    let mut segs = vec![(fin(1), fin(2))];
                    let mut lk = [sh(1)[1], 0];
                    if cfg.two_segments {
                        segs.push((fin(3), fin(4)));
                        lk[1] = sh(3)[1];
                    }
                    let mi = if cfg.two_segments { 5 } else { 3 };
                    let (mask, mb) = match cfg.mask {
                        MaskKind::None => (None, false),
                        _ => (Some(fin(mi)), sh(mi)[0] > 1),
                    };
                    let km = if cfg.mask == MaskKind::HeadBiasKeys { Some(fin(mi + 1)) } else { None };
                    let s = attention::AttnShapes { batch: qs[0], lq: qs[1], lk };
                    Val::F(Arc::new(attention::attention_masked(fin(0), &segs, mask, km, mb, &s, cfg)))
                }
                Op::Softmax => Val::F(Arc::new(norm::softmax(fin(0), *node.shape.last().unwrap()))),
                Op::RmsNorm { eps, plus_one, group, affine } => {
                    let w = if *affine { Some(fin(1)) } else { None };
                    Val::F(Arc::new(norm::rms_norm(fin(0), w, *group, *eps, *plus_one)))
                }
                Op::LayerNorm { eps, affine } => {
                    let wb = if *affine { Some((fin(1), fin(2))) } else { None };
                    Val::F(Arc::new(norm::layer_norm(fin(0), wb, *node.shape.last().unwrap(), *eps)))
                }
                Op::Modulate { norm: nk, eps } => Val::F(Arc::new(norm::modulate(fin(0), sh(0), fin(1), sh(1), fin(2), sh(2), *nk, *eps))),
                Op::GatedResidual => Val::F(Arc::new(elementwise::gated_residual(fin(0), sh(0), fin(1), sh(1), fin(2)))),
                Op::Unary(u) => Val::F(Arc::new(elementwise::unary(fin(0), *u))),
                Op::Glu(u) => Val::F(Arc::new(elementwise::glu(fin(0), fin(1), *u))),
                Op::Binary(b) => Val::F(Arc::new(elementwise::binary(fin(0), sh(0), fin(1), sh(1), &node.shape, *b))),
                Op::Affine { mul, add } => Val::F(Arc::new(elementwise::affine(fin(0), *mul, *add))),
                Op::Rope(cfg) => {
                    let xs = sh(0);
                    Val::F(Arc::new(rope::rope(fin(0), xs[0], xs[1], fin(1), fin(2), sh(1)[0] > 1, cfg)))
                }
                Op::Gather => {
                    let ids = match get(node.inputs[1]) {
                        Val::I(v) => v.clone(),
                        Val::F(_) => unreachable!("builder checks ids are i32"),
                    };
                    let (v, d) = (sh(0)[0], sh(0)[1]);
                    if let Some(&bad) = ids.iter().find(|&&t| t < 0 || t as usize >= v) {
                        crate::bail!(Input, "{}: id {bad} out of range for a table of {v} rows", node.name);
                    }
                    Val::F(Arc::new(layout::gather(fin(0), d, &ids)))
                }
                Op::Reshape => get(node.inputs[0]).clone(),
                Op::Permute { perm } => Val::F(Arc::new(layout::permute(fin(0), sh(0), perm))),
                Op::Slice { axis, start, len } => Val::F(Arc::new(layout::slice(fin(0), sh(0), *axis, *start, *len))),
                Op::Concat { axis } => {
                    let parts: Vec<(&[f32], &[usize])> = (0..node.inputs.len()).map(|j| (fin(j), sh(j))).collect();
                    Val::F(Arc::new(layout::concat(&parts, *axis)))
                }
                Op::CausalConv1d { silu } => {
                    let (xs, k) = (sh(0), *sh(1).last().unwrap());
                    Val::F(Arc::new(conv1d::causal_conv1d(fin(0), fin(1), xs[0], xs[1], xs[2], k, *silu)))
                }
                Op::GatedDeltaRule(cfg) => {
                    let xs = sh(0);
                    Val::F(Arc::new(deltanet::gated_delta_rule(fin(0), fin(1), fin(2), fin(3), fin(4), xs[0], xs[1], cfg)))
                }
                Op::Conv3d(cfg) => {
                    let b = if cfg.bias { Some(fin(2)) } else { None };
                    let r = if cfg.residual { Some(fin(node.inputs.len() - 1)) } else { None };
                    let out = [node.shape[0], node.shape[1], node.shape[2]];
                    Val::F(Arc::new(conv3d::conv3d(fin(0), sh(0), fin(1), node.shape[3], b, r, cfg, out)))
                }
                Op::SpaceToDepth { stride, group, pad_t } => {
                    Val::F(Arc::new(conv3d::space_to_depth(fin(0), sh(0), *stride, *group, *pad_t, &node.shape)))
                }
                Op::DepthToSpace { stride, drop_t } => {
                    Val::F(Arc::new(conv3d::depth_to_space(fin(0), sh(0), *stride, *drop_t, &node.shape)))
                }
                Op::EulerStep { step, cfg } => {
                    let w = if *cfg { Some(fin(3)[0]) } else { None };
                    Val::F(Arc::new(sampler::euler_step(fin(0), fin(1), fin(2), w, *step)))
                }
                Op::TimestepSinusoid { step, scale, clean, row_steps } => {
                    let (rows, tokens) = (node.shape[0], node.shape[1]);
                    let s = sampler::Sinusoid { step: *step, scale: *scale, clean: *clean, row_steps: *row_steps };
                    Val::F(Arc::new(sampler::timestep_sinusoid(fin(0), fin(1), s, rows, tokens)))
                }
            };
            vals[i] = Some(out);
            // Free what no later node reads (outputs are marked live to the end).
            for &j in &node.inputs {
                if last[j] == i {
                    vals[j] = None;
                }
            }
        }
        let mut outs = Tensors::new();
        for (name, id) in &g.outputs {
            let shape = &g.nodes[*id].shape;
            let t = match vals[*id].as_ref().expect("outputs stay live") {
                Val::F(v) => Tensor::new(shape, v.to_vec())?,
                Val::I(v) => Tensor::new_i32(shape, v.to_vec())?,
            };
            outs.insert(name.clone(), t);
        }
        Ok(outs)
    }
}
