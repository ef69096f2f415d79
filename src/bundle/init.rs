//! Random-init bundles (`weights_tool init`): plausible values for every parameter from its
//! name, written tensor by tensor in fixed-size chunks (a few tens of MB resident whatever the
//! preset), generated in parallel but bit-identical for every thread count.
//!
//! `RULES` is the one table of init rules (first match wins); docs/bundle.md reproduces it.

use std::collections::BTreeMap;
use std::path::Path;

use super::manifest::{Component, ComponentEntry, Manifest, FORMAT_VERSION};
use super::presets::ComponentSpec;
use super::stats::{NormStats, Normalization};
use super::writer::{encode_f32, plan_shards, prepare_out_dir, shard_names, write_json, write_manifest, SafetensorsWriter, TensorMeta};
use crate::bail;
use crate::error::{Error, Result};
use crate::progress::Progress;
use crate::sampler::Noise;
use crate::tensor::{numel, DType, Rng};

/// How a tensor's values are drawn.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Init {
    /// N(mean, std²).
    Normal {
        mean: f32,
        std: f32,
    },
    /// U(lo, hi).
    Uniform {
        lo: f32,
        hi: f32,
    },
    /// N(0, 1/fan_in), fan_in = product of all dims but the first (Linear `[out, in]`, conv
    /// `[out, in, k…]`).
    FanIn,
    /// N(0, 1/last dim) (diffusers' `scale_shift_table` init).
    FanInLast,
    Const(f32),
    /// ln(U(lo, hi)) (Gated DeltaNet `A_log`: A ∈ [1, 16]).
    LogUniform {
        lo: f32,
        hi: f32,
    },
    /// softplus⁻¹(dt), dt = exp(U(ln lo, ln hi)) (Mamba / DeltaNet `dt_bias`).
    InvSoftplusDt {
        lo: f32,
        hi: f32,
    },
}

/// One init rule: tensors whose name matches `pattern` (`*` = any run of characters) and whose
/// rank lies in `ranks` get `init`; `keep_f32` keeps them in f32 whatever `--dtype` says (as
/// upstream Qwen3.5 checkpoints store `A_log` and the DeltaNet norm).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rule {
    pub pattern: &'static str,
    pub ranks: (usize, usize),
    pub init: Init,
    pub keep_f32: bool,
    pub why: &'static str,
}

const ANY: (usize, usize) = (0, usize::MAX);

const fn r(pattern: &'static str, ranks: (usize, usize), init: Init, keep_f32: bool, why: &'static str) -> Rule {
    Rule { pattern, ranks, init, keep_f32, why }
}

/// The init rules, first match wins.
pub static RULES: &[Rule] = &[
    r("*.A_log", ANY, Init::LogUniform { lo: 1.0, hi: 16.0 }, true, "DeltaNet decay: A = exp(A_log) in [1, 16]"),
    r("*.dt_bias", ANY, Init::InvSoftplusDt { lo: 1e-3, hi: 0.1 }, false, "softplus(dt_bias) in [1e-3, 0.1]"),
    r("*linear_attn.norm.weight", ANY, Init::Normal { mean: 1.0, std: 0.02 }, true, "DeltaNet output norm scales by plain w"),
    r(
        "model.language_model.*layernorm.weight",
        ANY,
        Init::Normal { mean: 0.0, std: 0.02 },
        false,
        "Qwen3.5 decoder norms scale by (1 + w)",
    ),
    r("model.language_model.norm.weight", ANY, Init::Normal { mean: 0.0, std: 0.02 }, false, "Qwen3.5 final norm scales by (1 + w)"),
    r("*self_attn.q_norm.weight", ANY, Init::Normal { mean: 0.0, std: 0.02 }, false, "Qwen3.5 q_norm scales by (1 + w)"),
    r("*self_attn.k_norm.weight", ANY, Init::Normal { mean: 0.0, std: 0.02 }, false, "Qwen3.5 k_norm scales by (1 + w)"),
    r("*timestep_scale_multiplier", ANY, Init::Const(1000.0), false, "LTX VAE decoder: t times ~1000"),
    r("latents_std", ANY, Init::Uniform { lo: 0.5, hi: 1.5 }, false, "VAE latent statistics: positive std"),
    r("latents_mean", ANY, Init::Normal { mean: 0.0, std: 0.1 }, false, "VAE latent statistics"),
    r("*per_channel_scale*", ANY, Init::Normal { mean: 0.0, std: 0.02 }, false, "VAE decoder noise injection (zeros upstream)"),
    r("*scale_shift_table", ANY, Init::FanInLast, false, "AdaLN tables: randn/sqrt(width) as diffusers"),
    r("sgwam.fusion.gate", ANY, Init::Uniform { lo: -1.5, hi: 1.5 }, false, "sigmoid(gate) in (0.18, 0.82)"),
    r("sgwam.queries.*", ANY, Init::Normal { mean: 0.0, std: 1.0 }, false, "query tokens are input embeddings"),
    r("sgwam.resampler_*.queries", ANY, Init::Normal { mean: 0.0, std: 1.0 }, false, "resampler grid queries"),
    r("*embed_tokens.weight", ANY, Init::Normal { mean: 0.0, std: 1.0 }, false, "token embeddings std 1"),
    r("shared.weight", ANY, Init::Normal { mean: 0.0, std: 1.0 }, false, "T5 token embeddings std 1"),
    r("*pos_embed.weight", ANY, Init::Normal { mean: 0.0, std: 0.02 }, false, "ViT learned position embedding"),
    r("*relative_attention_bias.weight", ANY, Init::Normal { mean: 0.0, std: 0.1 }, false, "T5 relative position bias"),
    r("*.bias", ANY, Init::Normal { mean: 0.0, std: 0.02 }, false, "biases small"),
    r("*norm*.weight", (1, 1), Init::Normal { mean: 1.0, std: 0.02 }, false, "norm scales ~ 1"),
    r("*", (2, usize::MAX), Init::FanIn, false, "weights std 1/sqrt(fan_in)"),
    r("*", (0, 1), Init::Normal { mean: 0.0, std: 0.02 }, false, "other vectors/scalars small"),
];

/// `*`-glob match (`*` matches any run, including an empty one).
pub fn glob(pattern: &str, name: &str) -> bool {
    let parts: Vec<&str> = pattern.split('*').collect();
    if parts.len() == 1 {
        return pattern == name;
    }
    let (first, last) = (parts[0], parts[parts.len() - 1]);
    if !name.starts_with(first) || !name[first.len()..].ends_with(last) || name.len() < first.len() + last.len() {
        return false;
    }
    let mut rest = &name[first.len()..name.len() - last.len()];
    for mid in &parts[1..parts.len() - 1] {
        match rest.find(mid) {
            Some(i) => rest = &rest[i + mid.len()..],
            None => return false,
        }
    }
    true
}

/// The rule for a tensor (the table ends with catch-alls, so there always is one).
pub fn rule_for(name: &str, shape: &[usize]) -> &'static Rule {
    let rank = shape.len();
    RULES.iter().find(|r| rank >= r.ranks.0 && rank <= r.ranks.1 && glob(r.pattern, name)).expect("RULES ends with catch-alls")
}

/// Elements generated per chunk (each chunk has its own RNG stream).
pub const CHUNK: usize = 1 << 20;

fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// The RNG seed of chunk `chunk` of tensor `name` of `component` for bundle seed `seed`.
pub fn chunk_seed(seed: u64, component: &str, name: &str, chunk: u64) -> u64 {
    let mut r = Rng::new(seed ^ fnv1a(component.as_bytes()).rotate_left(17) ^ fnv1a(name.as_bytes()));
    for _ in 0..2 {
        r.next_u64();
    }
    r.next_u64() ^ chunk.wrapping_mul(0x9E37_79B9_7F4A_7C15)
}

/// Fills `out` (elements `start .. start + out.len()` of a tensor of `shape`) with `init`.
pub fn fill(init: Init, shape: &[usize], seed: u64, out: &mut [f32]) {
    let fan_in: usize = shape.iter().skip(1).product::<usize>().max(1);
    let last = shape.last().copied().unwrap_or(1).max(1);
    let mut noise = Noise::new(seed);
    let mut rng = Rng::new(seed.rotate_left(29) ^ 0xA5A5_A5A5_5A5A_5A5A);
    for v in out.iter_mut() {
        *v = match init {
            Init::Normal { mean, std } => mean + std * noise.normal(),
            Init::Uniform { lo, hi } => lo + (hi - lo) * rng.uniform(),
            Init::FanIn => noise.normal() / (fan_in as f32).sqrt(),
            Init::FanInLast => noise.normal() / (last as f32).sqrt(),
            Init::Const(c) => c,
            Init::LogUniform { lo, hi } => (lo + (hi - lo) * rng.uniform()).ln(),
            Init::InvSoftplusDt { lo, hi } => {
                let dt = (lo.ln() + (hi.ln() - lo.ln()) * rng.uniform()).exp() as f64;
                // softplus⁻¹(dt) = dt + ln(1 − e^{−dt})
                (dt + (-(-dt).exp_m1()).ln()) as f32
            }
        };
    }
}

/// Generates tensor `name` chunk by chunk (in parallel on `threads` threads) and hands the
/// encoded bytes to `sink` in order. The values do not depend on `threads`.
pub fn generate_tensor(
    component: &str,
    name: &str,
    shape: &[usize],
    dtype: DType,
    seed: u64,
    threads: usize,
    mut sink: impl FnMut(&[u8]) -> Result<()>,
) -> Result<()> {
    let init = rule_for(name, shape).init;
    let n = numel(shape);
    let chunks = n.div_ceil(CHUNK);
    let threads = threads.max(1);
    let mut c0 = 0;
    while c0 < chunks {
        let batch: Vec<usize> = (c0..(c0 + threads).min(chunks)).collect();
        let encoded: Vec<Vec<u8>> = std::thread::scope(|s| {
            let handles: Vec<_> = batch
                .iter()
                .map(|&c| {
                    s.spawn(move || {
                        let start = c * CHUNK;
                        let len = CHUNK.min(n - start);
                        let mut vals = vec![0f32; len];
                        fill(init, shape, chunk_seed(seed, component, name, c as u64), &mut vals);
                        let mut bytes = Vec::with_capacity(len * dtype.size());
                        encode_f32(&vals, dtype, &mut bytes);
                        bytes
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().expect("init worker panicked")).collect()
        });
        for b in &encoded {
            sink(b)?;
        }
        c0 += batch.len();
    }
    Ok(())
}

/// Options of `write_random_bundle`.
#[derive(Clone, Debug)]
pub struct InitOptions {
    pub seed: u64,
    /// Storage dtype of every tensor except `keep_f32` rules.
    pub dtype: DType,
    /// Largest safetensors shard.
    pub shard_bytes: u64,
    pub threads: usize,
    pub cameras: Vec<String>,
    pub preset: String,
    pub created_by: String,
    /// Overwrite a non-empty output directory.
    pub force: bool,
    /// Show a progress bar from this many bytes on.
    pub progress_min_bytes: u64,
}

impl Default for InitOptions {
    fn default() -> Self {
        InitOptions {
            seed: 0,
            dtype: DType::BF16,
            shard_bytes: 5_000_000_000,
            threads: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1).min(8),
            cameras: vec!["image".into(), "wrist_image".into()],
            preset: String::new(),
            created_by: "weights_tool init".into(),
            force: false,
            progress_min_bytes: 256 << 20,
        }
    }
}

/// The dtype `init` stores a tensor in.
pub fn storage_dtype(name: &str, shape: &[usize], requested: DType) -> DType {
    if rule_for(name, shape).keep_f32 {
        DType::F32
    } else {
        requested
    }
}

fn wam_dim(specs: &[ComponentSpec], key: &str) -> Result<usize> {
    let wam = specs.iter().find(|s| s.component == Component::Wam).ok_or_else(|| Error::Input("init: no wam component spec".into()))?;
    wam.config
        .get("action_expert")
        .and_then(|a| a.get(key))
        .and_then(|v| v.as_u64())
        .map(|v| v as usize)
        .ok_or_else(|| Error::Input(format!("init: wam config has no action_expert.{key}")))
}

/// Writes a complete random-init bundle for `specs` into `out` (identity normalization
/// statistics, the configs and tokenizers of the specs); `sgwam.json` is written last.
pub fn write_random_bundle(out: &Path, specs: &[ComponentSpec], opts: &InitOptions) -> Result<Manifest> {
    if !matches!(opts.dtype, DType::F32 | DType::F16 | DType::BF16) {
        bail!(Input, "init: --dtype must be f32, f16 or bf16");
    }
    for c in Component::ALL {
        if !specs.iter().any(|s| s.component == c) {
            bail!(Input, "init: the spec list has no {c} component");
        }
    }
    let a = wam_dim(specs, "action_dim")?;
    let s = wam_dim(specs, "state_dim")?;
    prepare_out_dir(out, opts.force)?;
    let total: u64 =
        specs.iter().flat_map(|c| c.params.iter().map(|(n, sh)| (numel(sh) * storage_dtype(n, sh, opts.dtype).size()) as u64)).sum();
    let mut bar = Progress::new("init", total, opts.progress_min_bytes);
    let mut components = BTreeMap::new();
    for spec in specs {
        let cname = spec.component.name();
        let mut seen = std::collections::BTreeSet::new();
        let mut metas = vec![];
        for (n, sh) in &spec.params {
            if !seen.insert(n.as_str()) {
                bail!(Input, "init: {cname} lists tensor {n} twice");
            }
            metas.push(TensorMeta::new(n.clone(), storage_dtype(n, sh, opts.dtype), sh));
        }
        let shards = plan_shards(metas, opts.shard_bytes);
        let names = shard_names("model", shards.len());
        let mut files = vec![];
        let shape_of: BTreeMap<&str, &[usize]> = spec.params.iter().map(|(n, s)| (n.as_str(), s.as_slice())).collect();
        for (shard, fname) in shards.into_iter().zip(&names) {
            let rel = format!("{cname}/{fname}");
            let mut meta = BTreeMap::new();
            meta.insert("format".to_string(), "pt".to_string());
            meta.insert("sgwam_init_seed".to_string(), opts.seed.to_string());
            let mut w = SafetensorsWriter::create(&out.join(&rel), shard, &meta)?;
            let order = w.order().to_vec();
            for t in &order {
                bar.set_message(&format!("{cname}: {}", t.name));
                generate_tensor(cname, &t.name, shape_of[t.name.as_str()], t.dtype, opts.seed, opts.threads, |b| {
                    bar.inc(b.len() as u64);
                    w.write(b)
                })?;
            }
            w.finish()?;
            files.push(rel);
        }
        let tokenizer = match &spec.tokenizer {
            Some(t) => {
                let rel = format!("{cname}/tokenizer.json");
                write_json(&out.join(&rel), t)?;
                Some(rel)
            }
            None => None,
        };
        components.insert(
            cname.to_string(),
            ComponentEntry {
                config: spec.config.clone(),
                weights: files,
                tokenizer,
                preprocessor: spec.preprocessor.clone(),
                scheduler: spec.scheduler.clone(),
                files: vec![],
                source: Some(format!("random init, seed {}", opts.seed)),
            },
        );
    }
    bar.finish();
    let manifest = Manifest {
        format_version: FORMAT_VERSION,
        preset: (!opts.preset.is_empty()).then(|| opts.preset.clone()),
        created_by: Some(opts.created_by.clone()),
        components,
        normalization: Normalization { action: NormStats::identity(a), state: NormStats::identity(s) },
        cameras: opts.cameras.clone(),
        serve_keys: None,
        vae_frame: Some(super::presets::vae_frame(&opts.preset)),
    };
    write_manifest(out, &manifest)?;
    Ok(manifest)
}
