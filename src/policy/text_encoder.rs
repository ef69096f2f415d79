//! The instruction encoder at run time: T5's tokenizer, weights and its [1, max_length] graph
//! (built by `model::t5`) compiled on a backend, with the encoded instructions cached by string,
//! since a robot repeats one instruction for many control steps.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use crate::backend::{Backend, BackendKind, Executable};
use crate::bail;
use crate::error::{Error, Result};
use crate::graph::{Graph, GraphBuilder};
use crate::model::t5::{build_graph, graph_inputs, random_weights, T5Config, T5Tokenizer, OUTPUT};
use crate::tensor::{DType, Tensor};
use crate::weights::WeightStore;

/// Encoded instructions by string, least recently used evicted first.
pub struct TextEncoderCache {
    cap: usize,
    /// Most recent first.
    entries: VecDeque<(String, (Tensor, Tensor))>,
    pub hits: u64,
    pub misses: u64,
}

impl TextEncoderCache {
    pub const DEFAULT_CAPACITY: usize = 16;

    pub fn new(cap: usize) -> Self {
        TextEncoderCache { cap: cap.max(1), entries: VecDeque::new(), hits: 0, misses: 0 }
    }
    /// The cached (hidden state, mask) of `key`, marked most recently used.
    pub fn get(&mut self, key: &str) -> Option<(Tensor, Tensor)> {
        match self.entries.iter().position(|(k, _)| k == key) {
            Some(i) => {
                let e = self.entries.remove(i).expect("index in range");
                let v = e.1.clone();
                self.entries.push_front(e);
                self.hits += 1;
                Some(v)
            }
            None => {
                self.misses += 1;
                None
            }
        }
    }
    pub fn insert(&mut self, key: &str, value: (Tensor, Tensor)) {
        self.entries.retain(|(k, _)| k != key);
        self.entries.push_front((key.to_string(), value));
        self.entries.truncate(self.cap);
    }
    pub fn contains(&self, key: &str) -> bool {
        self.entries.iter().any(|(k, _)| k == key)
    }
    pub fn len(&self) -> usize {
        self.entries.len()
    }
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
    pub fn clear(&mut self) {
        self.entries.clear();
    }
}

/// Tokenizer + weights + a compiled graph for [1, max_length] + the instruction cache.
pub struct TextEncoder {
    pub cfg: T5Config,
    pub weights: WeightStore,
    pub tokenizer: T5Tokenizer,
    pub cache: TextEncoderCache,
    graph: Graph,
    /// The executable, compiled on first use for the backend kind it was compiled on.
    exec: Option<(BackendKind, Box<dyn Executable>)>,
    runs: u64,
}

impl TextEncoder {
    /// Loads a checkpoint directory (`config.json`, safetensors) with its `tokenizer.json`
    /// from the same directory or from a sibling `tokenizer/` (diffusers layout:
    /// `text_encoder/` next to `tokenizer/`).
    pub fn load(dir: &Path) -> Result<TextEncoder> {
        let candidates: Vec<PathBuf> =
            vec![dir.join("tokenizer.json"), dir.parent().map(|p| p.join("tokenizer").join("tokenizer.json")).unwrap_or_default()];
        let Some(tok) = candidates.iter().find(|p| p.is_file()) else {
            bail!(
                Weights,
                "T5 tokenizer: none of {} exists",
                candidates.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
            );
        };
        Self::load_with_tokenizer(dir, tok)
    }

    /// As `load`, with an explicit tokenizer.json path.
    pub fn load_with_tokenizer(dir: &Path, tokenizer_json: &Path) -> Result<TextEncoder> {
        let cfg = T5Config::from_file(&dir.join("config.json"))?;
        let mut weights = WeightStore::new();
        weights.load_dir(dir)?;
        let tok = T5Tokenizer::from_file(tokenizer_json, &cfg)?;
        Self::from_parts(cfg, weights, tok)
    }

    /// The built-in `tiny` preset: random weights (seeded) and the tiny tokenizer.
    pub fn tiny(seed: u64) -> Result<TextEncoder> {
        let cfg = T5Config::tiny();
        let weights = random_weights(&cfg, seed, DType::F32)?;
        let tok = T5Tokenizer::tiny(&cfg)?;
        Self::from_parts(cfg, weights, tok)
    }

    /// Builds (and shape-checks) the [1, max_length] graph.
    pub fn from_parts(cfg: T5Config, weights: WeightStore, tokenizer: T5Tokenizer) -> Result<TextEncoder> {
        let graph = {
            let mut b = GraphBuilder::new(&weights);
            build_graph(&mut b, &cfg, 1, cfg.max_length)?;
            b.finish()
        };
        Ok(TextEncoder {
            cfg,
            weights,
            tokenizer,
            cache: TextEncoderCache::new(TextEncoderCache::DEFAULT_CAPACITY),
            graph,
            exec: None,
            runs: 0,
        })
    }

    pub fn graph(&self) -> &Graph {
        &self.graph
    }

    /// Drops the compiled graph and its device weights (`Backend::release_weights`); the
    /// instruction cache stays, and the next new instruction compiles and uploads again.
    /// Returns whether anything was resident.
    pub fn evict(&mut self, backend: &dyn Backend) -> bool {
        let resident = self.exec.take().is_some();
        if resident {
            backend.release_weights(&self.weights);
        }
        resident
    }

    /// Whether the graph is compiled (its weights on the device).
    pub fn is_resident(&self) -> bool {
        self.exec.is_some()
    }

    /// How many times the graph has run (cache hits do not run it).
    pub fn runs(&self) -> u64 {
        self.runs
    }

    /// Runs the graph on padded ids / mask of length `max_length`; returns [1, L, d_model].
    pub fn encode_ids(&mut self, backend: &dyn Backend, ids: &[i32], mask: &[f32]) -> Result<Tensor> {
        if ids.len() != self.cfg.max_length {
            bail!(Input, "t5: {} ids, the encoder graph takes max_length = {}", ids.len(), self.cfg.max_length);
        }
        let inputs = graph_inputs(&self.cfg, 1, ids, mask)?;
        let kind = backend.kind();
        if self.exec.as_ref().map(|(k, _)| *k != kind).unwrap_or(true) {
            self.exec = Some((kind, backend.compile(&self.graph, &self.weights)?));
        }
        let (_, exec) = self.exec.as_mut().expect("compiled above");
        let mut out = exec.run(&inputs)?;
        self.runs += 1;
        out.remove(OUTPUT).ok_or_else(|| Error::Device(format!("t5: the graph returned no {OUTPUT}")))
    }

    /// The instruction's hidden states [1, L, d_model] and its mask [1, L] (1 = token incl.
    /// EOS, 0 = pad) for the DiT cross-attention; cached by instruction string.
    pub fn encode(&mut self, backend: &dyn Backend, instruction: &str) -> Result<(Tensor, Tensor)> {
        if let Some(v) = self.cache.get(instruction) {
            return Ok(v);
        }
        let (ids, mask) = self.tokenizer.encode(instruction)?;
        let hidden = self.encode_ids(backend, &ids, &mask)?;
        let v = (hidden, Tensor::new(&[1, mask.len()], mask)?);
        self.cache.insert(instruction, v.clone());
        Ok(v)
    }
}
