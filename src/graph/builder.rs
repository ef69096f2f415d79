//! Builds graphs with shape checking at every op, so a bad checkpoint or a
//! wrong config fails while building, naming the node, not while running.

use std::collections::HashMap;
use std::sync::Arc;

use super::ir::*;
use crate::bail;
use crate::error::Result;
use crate::tensor::{numel, DType};
use crate::weights::WeightStore;

/// A handle to a node (its value).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Var(pub NodeId);

pub struct GraphBuilder<'w> {
    pub graph: Graph,
    weights: &'w WeightStore,
    scope: Vec<String>,
    weight_nodes: HashMap<(String, bool), NodeId>,
    /// Values built once per graph by [`GraphBuilder::once`], by key.
    once: HashMap<String, Var>,
    /// In recording mode, weights missing from the store are listed here
    /// (name, shape) instead of failing: how `weights_tool init` learns every
    /// parameter a model needs from the model code itself.
    recording: Option<Vec<(String, Vec<usize>)>>,
}

impl<'w> GraphBuilder<'w> {
    pub fn new(weights: &'w WeightStore) -> Self {
        GraphBuilder {
            graph: Graph::default(),
            weights,
            scope: vec![],
            weight_nodes: HashMap::new(),
            once: HashMap::new(),
            recording: None,
        }
    }

    /// A builder that records the weights it is asked for (see `recorded`).
    pub fn recording(weights: &'w WeightStore) -> Self {
        GraphBuilder { recording: Some(vec![]), ..Self::new(weights) }
    }

    /// The (name, shape) of every weight requested but absent, in request order.
    pub fn recorded(&self) -> &[(String, Vec<usize>)] {
        self.recording.as_deref().unwrap_or(&[])
    }

    pub fn weights(&self) -> &'w WeightStore {
        self.weights
    }

    pub fn finish(self) -> Graph {
        self.graph
    }

    /// Runs `f` with `name` pushed on the node-name scope.
    pub fn scoped<T>(&mut self, name: &str, f: impl FnOnce(&mut Self) -> Result<T>) -> Result<T> {
        self.scope.push(name.to_string());
        let r = f(self);
        self.scope.pop();
        r
    }

    /// The value `f` builds, built on the first call with `key` only: later calls return that
    /// node. For a value an unrolled loop reads in every iteration but that depends on no
    /// iteration (the key names what it is made of, node ids included).
    pub fn once(&mut self, key: String, f: impl FnOnce(&mut Self) -> Result<Var>) -> Result<Var> {
        if let Some(&v) = self.once.get(&key) {
            return Ok(v);
        }
        let v = f(self)?;
        self.once.insert(key, v);
        Ok(v)
    }

    fn scoped_name(&self, leaf: &str) -> String {
        if self.scope.is_empty() {
            leaf.to_string()
        } else {
            format!("{}.{leaf}", self.scope.join("."))
        }
    }

    pub fn shape(&self, v: Var) -> &[usize] {
        &self.graph.nodes[v.0].shape
    }
    pub fn dtype(&self, v: Var) -> DType {
        self.graph.nodes[v.0].dtype
    }

    fn push(&mut self, op: Op, inputs: Vec<Var>, shape: Vec<usize>, dtype: DType) -> Var {
        let name = self.scoped_name(op.kind());
        self.graph.nodes.push(Node { op, inputs: inputs.iter().map(|v| v.0).collect(), shape, dtype, name });
        Var(self.graph.nodes.len() - 1)
    }

    pub fn output(&mut self, name: &str, v: Var) {
        self.graph.outputs.push((name.to_string(), v.0));
    }

    // ---- leaves -------------------------------------------------------------

    pub fn input(&mut self, name: &str, shape: &[usize], dtype: DType) -> Var {
        let v = self.push(Op::Input { name: name.to_string() }, vec![], shape.to_vec(), dtype);
        self.graph.nodes[v.0].name = name.to_string();
        v
    }

    pub fn constant(&mut self, name: &str, shape: &[usize], data: Vec<f32>) -> Result<Var> {
        if numel(shape) != data.len() {
            bail!(Shape, "constant {name}: shape {shape:?} vs {} values", data.len());
        }
        let v = self.push(Op::Constant { data: Arc::new(data) }, vec![], shape.to_vec(), DType::F32);
        self.graph.nodes[v.0].name = self.scoped_name(name);
        Ok(v)
    }

    fn weight_node(&mut self, name: &str, shape: Option<&[usize]>, for_linear: bool) -> Result<Var> {
        if let (Some(rec), Some(s)) = (self.recording.as_mut(), shape) {
            if !self.weights.contains(name) {
                if let Some(&id) = self.weight_nodes.get(&(name.to_string(), for_linear)) {
                    return Ok(Var(id));
                }
                if !rec.iter().any(|(n, _)| n == name) {
                    rec.push((name.to_string(), s.to_vec()));
                }
                return Ok(self.weight_leaf(name, for_linear, vec![], s.to_vec(), DType::F32));
            }
        }
        let w = match shape {
            Some(s) => self.weights.get_shaped(name, s)?,
            None => self.weights.get(name)?,
        };
        if let Some(&id) = self.weight_nodes.get(&(name.to_string(), for_linear)) {
            return Ok(Var(id));
        }
        let (shape, dtype) = (w.shape.clone(), w.dtype);
        if dtype == DType::I32 {
            bail!(Weights, "tensor {name} is i32; weights must be f32, f16 or bf16");
        }
        Ok(self.weight_leaf(name, for_linear, vec![], shape, dtype))
    }

    /// A new weight node `name` (of `parts`' rows where given), remembered for reuse.
    fn weight_leaf(&mut self, name: &str, for_linear: bool, parts: Vec<String>, shape: Vec<usize>, dtype: DType) -> Var {
        let v = self.push(Op::Weight { name: name.to_string(), for_linear, parts }, vec![], shape, dtype);
        self.graph.nodes[v.0].name = name.to_string();
        self.weight_nodes.insert((name.to_string(), for_linear), v.0);
        v
    }

    /// A weight used elementwise (norm scales, biases, tables): widened to f32 by the backend.
    pub fn weight(&mut self, name: &str, shape: &[usize]) -> Result<Var> {
        let v = self.weight_node(name, Some(shape), false)?;
        self.graph.nodes[v.0].dtype = DType::F32;
        Ok(v)
    }

    /// A weight consumed as a packed table (embedding gather), dtype kept.
    pub fn weight_packed(&mut self, name: &str, shape: &[usize]) -> Result<Var> {
        self.weight_node(name, Some(shape), false)
    }

    // ---- ops ----------------------------------------------------------------

    /// y = x Wᵀ + b for weight `{prefix}.weight` [N, K] and, if present in the store and
    /// `bias`, `{prefix}.bias` [N].
    pub fn linear(&mut self, x: Var, prefix: &str, n: usize, bias: bool) -> Result<Var> {
        self.linear_res(x, prefix, n, bias, None)
    }

    /// As `linear`, with a fused residual add.
    pub fn linear_res(&mut self, x: Var, prefix: &str, n: usize, bias: bool, residual: Option<Var>) -> Result<Var> {
        let k = *self.shape(x).last().unwrap_or(&0);
        let w = self.weight_node(&format!("{prefix}.weight"), Some(&[n, k]), true)?;
        let b = if bias { Some(self.weight(&format!("{prefix}.bias"), &[n])?) } else { None };
        self.linear_w(x, w, b, residual)
    }

    /// The linears `{prefix}` over the same x (widths `ns`) as one linear, their outputs side by
    /// side along the last axis: one dispatch instead of one per part, on the weights' rows
    /// stacked (`WeightStore::rows_of`; biases likewise). Where the parts cannot be stacked
    /// (their weights' or biases' dtypes differ) or a recording builder lacks them, the separate
    /// linears and a concat, with the same values.
    pub fn linear_rows(&mut self, x: Var, prefixes: &[&str], ns: &[usize], bias: bool) -> Result<Var> {
        let k = *self.shape(x).last().unwrap_or(&0);
        let names = |suffix: &str| -> Vec<String> { prefixes.iter().map(|p| format!("{p}.{suffix}")).collect() };
        let (wn, bn) = (names("weight"), names("bias"));
        let present = wn.iter().chain(if bias { &bn[..] } else { &[] }).all(|n| self.weights.contains(n));
        // The weights' dtype, and the biases' where there are any: each must agree across the
        // parts to stack.
        let w_dtype = if present { self.stack_dtype(&wn, |j| vec![ns[j], k])? } else { None };
        let b_stacks = !bias || (present && self.stack_dtype(&bn, |j| vec![ns[j]])?.is_some());
        let dtype = w_dtype.filter(|_| prefixes.len() >= 2 && b_stacks);
        let Some(dtype) = dtype else {
            let parts = prefixes.iter().zip(ns).map(|(p, &n)| self.linear(x, p, n, bias)).collect::<Result<Vec<_>>>()?;
            let axis = self.shape(x).len().saturating_sub(1);
            return if parts.len() == 1 { Ok(parts[0]) } else { self.concat(&parts, axis) };
        };
        let n: usize = ns.iter().sum();
        let w = self.joined_weight(&wn, vec![n, k], dtype, true);
        let b = bias.then(|| self.joined_weight(&bn, vec![n], DType::F32, false));
        self.linear_w(x, w, b, None)
    }

    /// The dtype weights `names` share, each checked against its shape `shape_of(j)`, so their
    /// rows can be stacked (`WeightStore::rows_of`); None where one is missing from the store (a
    /// recording builder) or their dtypes differ.
    fn stack_dtype(&self, names: &[String], shape_of: impl Fn(usize) -> Vec<usize>) -> Result<Option<DType>> {
        if !names.iter().all(|n| self.weights.contains(n)) {
            return Ok(None);
        }
        let mut dtypes = vec![];
        for (j, n) in names.iter().enumerate() {
            dtypes.push(self.weights.get_shaped(n, &shape_of(j))?.dtype);
        }
        Ok(dtypes.first().copied().filter(|&d| dtypes.iter().all(|&x| x == d)))
    }

    /// Elementwise weights `names`, each [len], stacked as one [n·len] (`Op::Weight`'s `parts`):
    /// the weights of several norms run as one (`rms_norm`'s weight rows). None where the store
    /// lacks one of them (a recording builder) or their dtypes differ: the caller runs the norms
    /// apart.
    pub fn weight_rows(&mut self, names: &[String], len: usize) -> Result<Option<Var>> {
        if names.len() < 2 || self.stack_dtype(names, |_| vec![len])?.is_none() {
            return Ok(None);
        }
        Ok(Some(self.joined_weight(names, vec![names.len() * len], DType::F32, false)))
    }

    /// The weight node of `parts`' rows stacked (`Op::Weight`'s `parts`), named for all of them.
    fn joined_weight(&mut self, parts: &[String], shape: Vec<usize>, dtype: DType, for_linear: bool) -> Var {
        let name = parts.join("+");
        match self.weight_nodes.get(&(name.clone(), for_linear)) {
            Some(&id) => Var(id),
            None => self.weight_leaf(&name, for_linear, parts.to_vec(), shape, dtype),
        }
    }

    pub fn linear_w(&mut self, x: Var, w: Var, b: Option<Var>, residual: Option<Var>) -> Result<Var> {
        let xs = self.shape(x).to_vec();
        let ws = self.shape(w).to_vec();
        if ws.len() != 2 || xs.last() != Some(&ws[1]) {
            bail!(Shape, "{}: linear of x {xs:?} with weight {ws:?} [N, K]", self.scoped_name("linear"));
        }
        let mut out = xs.clone();
        *out.last_mut().unwrap() = ws[0];
        let mut inputs = vec![x, w];
        if let Some(b) = b {
            if self.shape(b) != [ws[0]] {
                bail!(Shape, "{}: bias {:?} for N = {}", self.scoped_name("linear"), self.shape(b), ws[0]);
            }
            inputs.push(b);
        }
        if let Some(r) = residual {
            if self.shape(r) != out.as_slice() {
                bail!(Shape, "{}: residual {:?} vs output {out:?}", self.scoped_name("linear"), self.shape(r));
            }
            inputs.push(r);
        }
        Ok(self.push(Op::Linear { bias: b.is_some(), residual: residual.is_some() }, inputs, out, DType::F32))
    }

    pub fn matmul(&mut self, a: Var, b: Var, trans_b: bool) -> Result<Var> {
        let (sa, sb) = (self.shape(a).to_vec(), self.shape(b).to_vec());
        if sa.len() != 3 || sb.len() != 3 || sa[0] != sb[0] {
            bail!(Shape, "{}: matmul needs [B,M,K] and [B,K,N], got {sa:?} {sb:?}", self.scoped_name("matmul"));
        }
        let (k2, n) = if trans_b { (sb[2], sb[1]) } else { (sb[1], sb[2]) };
        if sa[2] != k2 {
            bail!(Shape, "{}: matmul inner dims {sa:?} {sb:?} (trans_b {trans_b})", self.scoped_name("matmul"));
        }
        Ok(self.push(Op::MatMul { trans_b }, vec![a, b], vec![sa[0], sa[1], n], DType::F32))
    }

    /// Fused attention. `kv2`: a second key/value segment read in place (joint attention).
    pub fn attention(&mut self, q: Var, k: Var, v: Var, kv2: Option<(Var, Var)>, mask: Option<Var>, cfg: AttnCfg) -> Result<Var> {
        let name = self.scoped_name("attention");
        let (qs, ks, vs) = (self.shape(q).to_vec(), self.shape(k).to_vec(), self.shape(v).to_vec());
        let (h, hk, d) = (cfg.n_heads, cfg.n_kv_heads, cfg.head_dim);
        if qs.len() != 3 || ks.len() != 3 || vs != ks {
            bail!(Shape, "{name}: q {qs:?}, k {ks:?}, v {vs:?} must be [B, L, heads·d] with k = v");
        }
        if hk == 0 || h % hk != 0 || qs[2] != h * d || ks[2] != hk * d || ks[0] != qs[0] {
            bail!(Shape, "{name}: q {qs:?}, k {ks:?} do not fit {h} heads, {hk} kv heads, head_dim {d}");
        }
        let mut inputs = vec![q, k, v];
        let mut lk = ks[1];
        if cfg.two_segments != kv2.is_some() {
            bail!(Shape, "{name}: two_segments = {} but kv2 given = {}", cfg.two_segments, kv2.is_some());
        }
        if let Some((k2, v2)) = kv2 {
            let (k2s, v2s) = (self.shape(k2).to_vec(), self.shape(v2).to_vec());
            if k2s != v2s || k2s.len() != 3 || k2s[0] != qs[0] || k2s[2] != hk * d {
                bail!(Shape, "{name}: second segment k {k2s:?} v {v2s:?}");
            }
            lk += k2s[1];
            inputs.push(k2);
            inputs.push(v2);
        }
        match (cfg.mask, mask) {
            (MaskKind::None, None) => {}
            (MaskKind::Full, Some(m)) => {
                let ms = self.shape(m);
                if ms.len() != 3 || (ms[0] != 1 && ms[0] != qs[0]) || ms[1] != qs[1] || ms[2] != lk {
                    bail!(Shape, "{name}: mask {ms:?}, expected [B|1, {}, {lk}]", qs[1]);
                }
                inputs.push(m);
            }
            (MaskKind::Keys, Some(m)) => {
                if self.shape(m) != [qs[0], lk] {
                    bail!(Shape, "{name}: key mask {:?}, expected [{}, {lk}]", self.shape(m), qs[0]);
                }
                inputs.push(m);
            }
            (MaskKind::HeadBias, Some(m)) => {
                let ms = self.shape(m);
                if ms.len() != 4 || (ms[0] != 1 && ms[0] != qs[0]) || ms[1] != h || ms[2] != qs[1] || ms[3] != lk {
                    bail!(Shape, "{name}: head bias {ms:?}, expected [B|1, {h}, {}, {lk}]", qs[1]);
                }
                inputs.push(m);
            }
            (MaskKind::HeadBiasKeys, _) => bail!(Shape, "{name}: a head bias with a key mask takes two inputs; use attention_biased"),
            _ => bail!(Shape, "{name}: mask kind {:?} does not match the mask given", cfg.mask),
        }
        Ok(self.push(Op::Attention(cfg), inputs, qs, DType::F32))
    }

    pub fn softmax(&mut self, x: Var) -> Var {
        let s = self.shape(x).to_vec();
        self.push(Op::Softmax, vec![x], s, DType::F32)
    }

    /// RMSNorm over groups of `group` trailing values; weight `w` [group] if given.
    pub fn rms_norm(&mut self, x: Var, w: Option<Var>, group: usize, eps: f32, plus_one: bool) -> Result<Var> {
        let s = self.shape(x).to_vec();
        if group == 0 || s.last().map(|l| l % group) != Some(0) {
            bail!(Shape, "{}: rms_norm group {group} does not divide the last dim of {s:?}", self.scoped_name("rms_norm"));
        }
        let mut inputs = vec![x];
        if let Some(w) = w {
            // One weight row, or several (`weight_rows`) that the rows take in turn.
            let rows: usize = s.iter().product::<usize>() / group;
            let w_rows = match self.shape(w) {
                [n] if n % group == 0 => n / group,
                _ => 0,
            };
            if w_rows == 0 || !rows.is_multiple_of(w_rows) {
                bail!(
                    Shape,
                    "{}: rms_norm weight {:?}, expected [{group}] or [n·{group}] for n dividing the {rows} rows",
                    self.scoped_name("rms_norm"),
                    self.shape(w)
                );
            }
            inputs.push(w);
        }
        Ok(self.push(Op::RmsNorm { eps, plus_one, group, affine: w.is_some() }, inputs, s, DType::F32))
    }

    pub fn layer_norm(&mut self, x: Var, wb: Option<(Var, Var)>, eps: f32) -> Result<Var> {
        let s = self.shape(x).to_vec();
        let d = *s.last().unwrap_or(&0);
        let mut inputs = vec![x];
        if let Some((w, b)) = wb {
            if self.shape(w) != [d] || self.shape(b) != [d] {
                bail!(Shape, "{}: layer_norm affine {:?} {:?} for dim {d}", self.scoped_name("layer_norm"), self.shape(w), self.shape(b));
            }
            inputs.push(w);
            inputs.push(b);
        }
        Ok(self.push(Op::LayerNorm { eps, affine: wb.is_some() }, inputs, s, DType::F32))
    }

    /// Checks `m` broadcasts as [B|1, R|1, D] against x viewed as [B, R, D].
    fn check_row_broadcast(&self, what: &str, x: Var, m: Var) -> Result<()> {
        let (xs, ms) = (self.shape(x), self.shape(m));
        let ok = xs.len() == 3 && ms.len() == 3 && (ms[0] == 1 || ms[0] == xs[0]) && (ms[1] == 1 || ms[1] == xs[1]) && ms[2] == xs[2];
        if !ok {
            bail!(Shape, "{}: {what} {ms:?} does not broadcast as [B|1, R|1, D] to x {xs:?}", self.scoped_name(what));
        }
        Ok(())
    }

    pub fn modulate(&mut self, x: Var, scale: Var, shift: Var, norm: NormKind, eps: f32) -> Result<Var> {
        self.check_row_broadcast("modulate", x, scale)?;
        self.check_row_broadcast("modulate", x, shift)?;
        let s = self.shape(x).to_vec();
        Ok(self.push(Op::Modulate { norm, eps }, vec![x, scale, shift], s, DType::F32))
    }

    pub fn gated_residual(&mut self, x: Var, g: Var, y: Var) -> Result<Var> {
        self.check_row_broadcast("gated_residual", x, g)?;
        if self.shape(x) != self.shape(y) {
            bail!(Shape, "{}: x {:?} vs y {:?}", self.scoped_name("gated_residual"), self.shape(x), self.shape(y));
        }
        let s = self.shape(x).to_vec();
        Ok(self.push(Op::GatedResidual, vec![x, g, y], s, DType::F32))
    }

    pub fn unary(&mut self, x: Var, u: Unary) -> Var {
        let s = self.shape(x).to_vec();
        self.push(Op::Unary(u), vec![x], s, DType::F32)
    }

    pub fn glu(&mut self, a: Var, b: Var, act: Unary) -> Result<Var> {
        if self.shape(a) != self.shape(b) {
            bail!(Shape, "{}: {:?} vs {:?}", self.scoped_name("glu"), self.shape(a), self.shape(b));
        }
        let s = self.shape(a).to_vec();
        Ok(self.push(Op::Glu(act), vec![a, b], s, DType::F32))
    }

    pub fn binary(&mut self, a: Var, b: Var, op: Binary) -> Result<Var> {
        let s = broadcast_shape(self.shape(a), self.shape(b)).ok_or_else(|| {
            crate::error::Error::Shape(format!(
                "{}: {:?} and {:?} do not broadcast",
                self.scoped_name("binary"),
                self.shape(a),
                self.shape(b)
            ))
        })?;
        Ok(self.push(Op::Binary(op), vec![a, b], s, DType::F32))
    }
    pub fn add(&mut self, a: Var, b: Var) -> Result<Var> {
        self.binary(a, b, Binary::Add)
    }
    pub fn mul(&mut self, a: Var, b: Var) -> Result<Var> {
        self.binary(a, b, Binary::Mul)
    }

    pub fn affine(&mut self, x: Var, mul: f32, add: f32) -> Var {
        let s = self.shape(x).to_vec();
        self.push(Op::Affine { mul, add }, vec![x], s, DType::F32)
    }

    pub fn rope(&mut self, x: Var, cos: Var, sin: Var, cfg: RopeCfg) -> Result<Var> {
        let name = self.scoped_name("rope");
        let xs = self.shape(x).to_vec();
        let cs = self.shape(cos).to_vec();
        if xs.len() != 3 || xs[2] != cfg.n_heads * cfg.head_dim {
            bail!(Shape, "{name}: x {xs:?} is not [B, L, {}·{}]", cfg.n_heads, cfg.head_dim);
        }
        if !cfg.rot_dims.is_multiple_of(2) || cfg.rot_offset + cfg.rot_dims > cfg.head_dim {
            bail!(Shape, "{name}: rotated dims {}..{} do not fit head_dim {}", cfg.rot_offset, cfg.rot_offset + cfg.rot_dims, cfg.head_dim);
        }
        if cs.len() != 3
            || (cs[0] != 1 && cs[0] != xs[0])
            || cs[1] != xs[1]
            || cs[2] != cfg.rot_dims / 2
            || self.shape(sin) != cs.as_slice()
        {
            bail!(Shape, "{name}: cos/sin {cs:?} {:?}, expected [B|1, {}, {}]", self.shape(sin), xs[1], cfg.rot_dims / 2);
        }
        Ok(self.push(Op::Rope(cfg), vec![x, cos, sin], xs, DType::F32))
    }

    /// Rows of `table` [V, D] at `ids` (i32).
    pub fn gather(&mut self, table: Var, ids: Var) -> Result<Var> {
        let ts = self.shape(table).to_vec();
        if ts.len() != 2 || self.dtype(ids) != DType::I32 {
            bail!(Shape, "{}: gather needs a [V, D] table and i32 ids, got {ts:?} and {:?}", self.scoped_name("gather"), self.dtype(ids));
        }
        let mut s = self.shape(ids).to_vec();
        s.push(ts[1]);
        Ok(self.push(Op::Gather, vec![table, ids], s, DType::F32))
    }

    pub fn reshape(&mut self, x: Var, shape: &[usize]) -> Result<Var> {
        if numel(shape) != numel(self.shape(x)) {
            bail!(Shape, "{}: cannot reshape {:?} to {shape:?}", self.scoped_name("reshape"), self.shape(x));
        }
        let dt = self.dtype(x);
        Ok(self.push(Op::Reshape, vec![x], shape.to_vec(), dt))
    }

    pub fn permute(&mut self, x: Var, perm: &[usize]) -> Result<Var> {
        let s = self.shape(x).to_vec();
        let mut seen = vec![false; s.len()];
        if perm.len() != s.len() || perm.iter().any(|&p| p >= s.len() || std::mem::replace(&mut seen[p], true)) {
            bail!(Shape, "{}: {perm:?} is not a permutation of rank {}", self.scoped_name("permute"), s.len());
        }
        let out: Vec<usize> = perm.iter().map(|&p| s[p]).collect();
        Ok(self.push(Op::Permute { perm: perm.to_vec() }, vec![x], out, DType::F32))
    }

    pub fn slice(&mut self, x: Var, axis: usize, start: usize, len: usize) -> Result<Var> {
        let mut s = self.shape(x).to_vec();
        if axis >= s.len() || start + len > s[axis] || len == 0 {
            bail!(Shape, "{}: slice [{start}, {}) of axis {axis} of {s:?}", self.scoped_name("slice"), start + len);
        }
        s[axis] = len;
        Ok(self.push(Op::Slice { axis, start, len }, vec![x], s, DType::F32))
    }

    pub fn concat(&mut self, xs: &[Var], axis: usize) -> Result<Var> {
        let first = self.shape(xs[0]).to_vec();
        let mut out = first.clone();
        if axis >= first.len() {
            bail!(Shape, "{}: axis {axis} of rank {}", self.scoped_name("concat"), first.len());
        }
        out[axis] = 0;
        for &x in xs {
            let s = self.shape(x);
            if s.len() != first.len() || s.iter().enumerate().any(|(i, &d)| i != axis && d != first[i]) {
                bail!(Shape, "{}: {:?} vs {first:?} along axis {axis}", self.scoped_name("concat"), s);
            }
            out[axis] += s[axis];
        }
        Ok(self.push(Op::Concat { axis }, xs.to_vec(), out, DType::F32))
    }

    /// Causal depthwise conv1d over x [B, L, C] with kernel `w` (C·K values, K last:
    /// [C, K] or the checkpoint's [C, 1, K]), SiLU fused when `silu`.
    pub fn causal_conv1d(&mut self, x: Var, w: Var, silu: bool) -> Result<Var> {
        let name = self.scoped_name("causal_conv1d");
        let (xs, ws) = (self.shape(x).to_vec(), self.shape(w).to_vec());
        if xs.len() != 3 {
            bail!(Shape, "{name}: x {xs:?} is not [B, L, C]");
        }
        let c = xs[2];
        let k = *ws.last().unwrap_or(&0);
        if ws.len() < 2 || ws[0] != c || k == 0 || numel(&ws) != c * k {
            bail!(Shape, "{name}: kernel {ws:?} is not [{c}, (1,) K] for {c} channels");
        }
        Ok(self.push(Op::CausalConv1d { silu }, vec![x, w], xs, DType::F32))
    }

    /// The gated delta rule (see `Op::GatedDeltaRule`): qkv [B, L, 2·nk·dk + nv·dv],
    /// a and b [B, L, nv], a_log and dt_bias [nv] → [B, L, nv·dv].
    pub fn gated_delta_rule(&mut self, qkv: Var, a: Var, b: Var, a_log: Var, dt_bias: Var, cfg: DeltaCfg) -> Result<Var> {
        let name = self.scoped_name("gated_delta_rule");
        let qs = self.shape(qkv).to_vec();
        let (nk, nv) = (cfg.n_k_heads, cfg.n_v_heads);
        if nk == 0 || nv == 0 || nv % nk != 0 || cfg.k_dim == 0 || cfg.v_dim == 0 {
            bail!(Shape, "{name}: {nv} value heads must be a positive multiple of {nk} key heads (dims {} / {})", cfg.k_dim, cfg.v_dim);
        }
        if qs.len() != 3 || qs[2] != cfg.channels() {
            bail!(Shape, "{name}: qkv {qs:?} is not [B, L, {}] (2·{nk}·{} + {nv}·{})", cfg.channels(), cfg.k_dim, cfg.v_dim);
        }
        let gate_shape = [qs[0], qs[1], nv];
        for (what, v) in [("a", a), ("b", b)] {
            if self.shape(v) != gate_shape {
                bail!(Shape, "{name}: {what} {:?}, expected {gate_shape:?}", self.shape(v));
            }
        }
        for (what, v) in [("A_log", a_log), ("dt_bias", dt_bias)] {
            if self.shape(v) != [nv] {
                bail!(Shape, "{name}: {what} {:?}, expected [{nv}]", self.shape(v));
            }
        }
        let out = vec![qs[0], qs[1], nv * cfg.v_dim];
        Ok(self.push(Op::GatedDeltaRule(cfg), vec![qkv, a, b, a_log, dt_bias], out, DType::F32))
    }

    /// Attention with a per-head additive bias [B|1, H, Lq, Lk_total] and, optionally, a key
    /// mask [B, Lk_total] added on top (T5: relative position bias + key padding).
    /// `cfg.mask` is set here (`HeadBias` or `HeadBiasKeys`).
    // `attention`'s operands plus the bias and the key mask.
    #[allow(clippy::too_many_arguments)]
    pub fn attention_biased(
        &mut self,
        q: Var,
        k: Var,
        v: Var,
        kv2: Option<(Var, Var)>,
        bias: Var,
        key_mask: Option<Var>,
        cfg: AttnCfg,
    ) -> Result<Var> {
        let y = self.attention(q, k, v, kv2, Some(bias), AttnCfg { mask: MaskKind::HeadBias, ..cfg })?;
        if let Some(m) = key_mask {
            let (bq, lk) = (self.shape(q)[0], self.shape(bias)[3]);
            if self.shape(m) != [bq, lk] {
                bail!(Shape, "{}: key mask {:?}, expected [{bq}, {lk}]", self.graph.nodes[y.0].name, self.shape(m));
            }
            let node = &mut self.graph.nodes[y.0];
            node.inputs.push(m.0);
            node.op = Op::Attention(AttnCfg { mask: MaskKind::HeadBiasKeys, ..cfg });
        }
        Ok(y)
    }

    /// 3-D convolution of a channels-last x [F, H, W, C_in] with the checkpoint weight
    /// `{prefix}.weight` [c_out, C_in, kt, kh, kw] (+ `{prefix}.bias` when `cfg.bias`).
    pub fn conv3d(&mut self, x: Var, prefix: &str, c_out: usize, cfg: Conv3dCfg, residual: Option<Var>) -> Result<Var> {
        let cin = *self.shape(x).last().unwrap_or(&0);
        let [kt, kh, kw] = cfg.kernel;
        let w = self.weight_node(&format!("{prefix}.weight"), Some(&[c_out, cin, kt, kh, kw]), true)?;
        let b = if cfg.bias { Some(self.weight(&format!("{prefix}.bias"), &[c_out])?) } else { None };
        self.conv3d_w(x, w, b, residual, cfg)
    }

    pub fn conv3d_w(&mut self, x: Var, w: Var, b: Option<Var>, residual: Option<Var>, cfg: Conv3dCfg) -> Result<Var> {
        let name = self.scoped_name("conv3d");
        let (xs, ws) = (self.shape(x).to_vec(), self.shape(w).to_vec());
        if xs.len() != 4 || ws.len() != 5 || ws[1] != xs[3] || ws[2..] != cfg.kernel {
            bail!(Shape, "{name}: x {xs:?} must be [F, H, W, C_in] and the weight {ws:?} [C_out, C_in, {:?}]", cfg.kernel);
        }
        if cfg.bias != b.is_some() || cfg.residual != residual.is_some() {
            bail!(Shape, "{name}: bias/residual flags {}/{} do not match the operands given", cfg.bias, cfg.residual);
        }
        let Some([fo, ho, wo]) = cfg.out_dims(xs[0], xs[1], xs[2]) else {
            bail!(
                Shape,
                "{name}: kernel {:?} stride {:?} pads t{:?} h{:?} w{:?} leave no output for x {xs:?}",
                cfg.kernel,
                cfg.stride,
                cfg.pad_t,
                cfg.pad_h,
                cfg.pad_w
            );
        };
        let out = vec![fo, ho, wo, ws[0]];
        let mut inputs = vec![x, w];
        if let Some(b) = b {
            if self.shape(b) != [ws[0]] {
                bail!(Shape, "{name}: bias {:?} for {} output channels", self.shape(b), ws[0]);
            }
            inputs.push(b);
        }
        if let Some(r) = residual {
            if self.shape(r) != out.as_slice() {
                bail!(Shape, "{name}: residual {:?} vs output {out:?}", self.shape(r));
            }
            inputs.push(r);
        }
        Ok(self.push(Op::Conv3d(cfg), inputs, out, DType::F32))
    }

    /// Space-to-depth of a channels-last x [F, H, W, C] (see `Op::SpaceToDepth`).
    pub fn space_to_depth(&mut self, x: Var, stride: [usize; 3], group: usize, pad_t: usize) -> Result<Var> {
        let xs = self.shape(x).to_vec();
        let s = stride;
        let ok = xs.len() == 4
            && s.iter().all(|&v| v > 0)
            && (xs[0] + pad_t).is_multiple_of(s[0])
            && xs[1].is_multiple_of(s[1])
            && xs[2].is_multiple_of(s[2])
            && group > 0
            && (xs[3] * s[0] * s[1] * s[2]).is_multiple_of(group);
        if !ok {
            bail!(
                Shape,
                "{}: space_to_depth of {xs:?} (+{pad_t} frames) by {s:?} with channel groups of {group}",
                self.scoped_name("space_to_depth")
            );
        }
        let out = vec![(xs[0] + pad_t) / s[0], xs[1] / s[1], xs[2] / s[2], xs[3] * s[0] * s[1] * s[2] / group];
        Ok(self.push(Op::SpaceToDepth { stride, group, pad_t }, vec![x], out, DType::F32))
    }

    /// Depth-to-space of a channels-last x [F, H, W, C·s0s1s2] (see `Op::DepthToSpace`).
    pub fn depth_to_space(&mut self, x: Var, stride: [usize; 3], drop_t: usize) -> Result<Var> {
        let xs = self.shape(x).to_vec();
        let s = stride;
        let prod = s[0] * s[1] * s[2];
        if xs.len() != 4 || prod == 0 || !xs[3].is_multiple_of(prod) || xs[0] * s[0] <= drop_t {
            bail!(Shape, "{}: depth_to_space of {xs:?} by {s:?} dropping {drop_t} frames", self.scoped_name("depth_to_space"));
        }
        let out = vec![xs[0] * s[0] - drop_t, xs[1] * s[1], xs[2] * s[2], xs[3] / prod];
        Ok(self.push(Op::DepthToSpace { stride, drop_t }, vec![x], out, DType::F32))
    }

    /// One Euler step of the flow-matching sampler with the CFG combine fused (see
    /// `Op::EulerStep`): `x` [R, ..], `v` [G·R, ..] with G = 2 (guided rows first) when the
    /// scale `w` [1] is given, else 1; `sigmas` [S] with S ≥ step + 2.
    pub fn euler_step(&mut self, x: Var, v: Var, sigmas: Var, w: Option<Var>, step: usize) -> Result<Var> {
        let name = self.scoped_name("euler_step");
        let (xs, vs, ss) = (self.shape(x).to_vec(), self.shape(v).to_vec(), self.shape(sigmas).to_vec());
        let g = if w.is_some() { 2 } else { 1 };
        let mut want = xs.clone();
        if let Some(r) = want.first_mut() {
            *r *= g;
        }
        if xs.is_empty() || vs != want {
            bail!(Shape, "{name}: velocity {vs:?}, expected {want:?} ({g} branch(es) of the state {xs:?})");
        }
        if ss.len() != 1 || ss[0] < step + 2 {
            bail!(Shape, "{name}: step {step} needs a σ table of at least {} values, got {ss:?}", step + 2);
        }
        let mut inputs = vec![x, v, sigmas];
        if let Some(w) = w {
            if self.shape(w) != [1] {
                bail!(Shape, "{name}: the guidance scale is {:?}, expected [1]", self.shape(w));
            }
            inputs.push(w);
        }
        Ok(self.push(Op::EulerStep { step, cfg: w.is_some() }, inputs, xs, DType::F32))
    }

    /// The timestep sinusoid of step `step` (see `Op::TimestepSinusoid`): `[rows, tokens, 2h]`
    /// from `sigmas` [S] (S > step) and `freqs` [h]; the first `clean` tokens of a row get t = 0.
    pub fn timestep_sinusoid(
        &mut self,
        sigmas: Var,
        freqs: Var,
        step: usize,
        scale: f32,
        [rows, tokens]: [usize; 2],
        clean: usize,
    ) -> Result<Var> {
        let name = self.scoped_name("timestep_sinusoid");
        let ss = self.shape(sigmas).to_vec();
        if ss.len() != 1 || ss[0] <= step {
            bail!(Shape, "{name}: step {step} is past the σ table {ss:?}");
        }
        let h = self.sinusoid_freqs(&name, freqs)?;
        if rows == 0 || tokens == 0 || clean > tokens || !scale.is_finite() {
            bail!(Shape, "{name}: {rows} rows of {tokens} tokens with {clean} clean, scale {scale}");
        }
        let op = Op::TimestepSinusoid { step, scale, clean, row_steps: false };
        Ok(self.push(op, vec![sigmas, freqs], vec![rows, tokens, 2 * h], DType::F32))
    }

    /// h of the sinusoid frequencies `freqs` [h], h > 0.
    fn sinusoid_freqs(&self, name: &str, freqs: Var) -> Result<usize> {
        match self.shape(freqs) {
            &[h] if h > 0 => Ok(h),
            fs => bail!(Shape, "{name}: frequencies {fs:?}, expected [h] with h > 0"),
        }
    }

    /// The timestep sinusoids of steps `first .. first + steps`, one row each: `[steps, 1, 2h]`,
    /// row b that of `σ[first + b]` (`Op::TimestepSinusoid` with `row_steps`).
    pub fn timestep_sinusoid_steps(&mut self, sigmas: Var, freqs: Var, first: usize, steps: usize, scale: f32) -> Result<Var> {
        let name = self.scoped_name("timestep_sinusoid");
        let ss = self.shape(sigmas).to_vec();
        if ss.len() != 1 || steps == 0 || ss[0] < first + steps {
            bail!(Shape, "{name}: steps {first}..{} are past the σ table {ss:?}", first + steps);
        }
        let h = self.sinusoid_freqs(&name, freqs)?;
        if !scale.is_finite() {
            bail!(Shape, "{name}: scale {scale}");
        }
        let op = Op::TimestepSinusoid { step: first, scale, clean: 0, row_steps: true };
        Ok(self.push(op, vec![sigmas, freqs], vec![steps, 1, 2 * h], DType::F32))
    }
}

/// numpy broadcasting of two shapes.
pub fn broadcast_shape(a: &[usize], b: &[usize]) -> Option<Vec<usize>> {
    let r = a.len().max(b.len());
    let mut out = vec![0; r];
    for i in 0..r {
        let da = if i + a.len() >= r { a[i + a.len() - r] } else { 1 };
        let db = if i + b.len() >= r { b[i + b.len() - r] } else { 1 };
        out[i] = if da == db || db == 1 {
            da
        } else if da == 1 {
            db
        } else {
            return None;
        };
    }
    Some(out)
}

/// Strides (in elements) of `shape` read as broadcast to `out` (0 on broadcast axes).
pub fn broadcast_strides(shape: &[usize], out: &[usize]) -> Vec<usize> {
    let r = out.len();
    let mut strides = vec![0; r];
    let mut acc = 1;
    for i in (0..shape.len()).rev() {
        let oi = i + r - shape.len();
        strides[oi] = if shape[i] == 1 && out[oi] != 1 { 0 } else { acc };
        acc *= shape[i];
    }
    strides
}

/// Row-major contiguous strides.
pub fn contiguous_strides(shape: &[usize]) -> Vec<usize> {
    let mut s = vec![1; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        s[i] = s[i + 1] * shape[i + 1];
    }
    s
}
