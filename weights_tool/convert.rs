//! `weights_tool convert`: assembles a bundle from upstream checkpoint directories.
//!
//! Every input file is memory-mapped; tensors are copied one at a time in 64 MiB chunks
//! (optionally converting the dtype), checked for NaN/Inf on the way, and each chunk's source
//! pages are handed back to the OS right after, so resident memory stays near 100 MB whatever
//! the checkpoint sizes. `sgwam.json` is written last, then the bundle is validated.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use sgwam::bundle::init::rule_for;
use sgwam::bundle::manifest::{Component, ComponentEntry, Manifest, VaeFrame, FORMAT_VERSION, MANIFEST_FILE};
use sgwam::bundle::presets::ltx_scheduler_config;
use sgwam::bundle::stats::{NormMode, Normalization};
use sgwam::bundle::validate::{non_finite_in, read_header, Header, HeaderEntry};
use sgwam::bundle::writer::{
    check_out_against_inputs, convert_bytes, plan_shards, shard_names, write_manifest, SafetensorsWriter, Staging, TensorMeta,
};
use sgwam::bundle::{Bundle, LoadOptions};
use sgwam::error::{Error, Result};
use sgwam::model::config::read_json;
use sgwam::policy::params::component_params;
use sgwam::progress::Progress;
use sgwam::sampler::FlowMatchConfig;
use sgwam::tensor::DType;

#[derive(clap::Args)]
pub struct Args {
    /// Qwen3.5 checkpoint directory (config.json, preprocessor_config.json, tokenizer.json, safetensors).
    #[arg(long)]
    qwen: PathBuf,
    /// T5 v1.1 encoder directory (config.json + safetensors), e.g. LTX-Video's text_encoder/.
    #[arg(long)]
    t5: PathBuf,
    /// LTX-Video transformer directory (config.json + diffusion_pytorch_model*.safetensors), or
    /// the diffusers repository root holding transformer/ (and scheduler/).
    #[arg(long)]
    ltx: PathBuf,
    /// LTX-Video VAE directory, or the repository root holding vae/.
    #[arg(long)]
    vae: PathBuf,
    /// SG-WAM heads safetensors: sgwam.*, transformer_blocks.*.attn_guid.*, action_expert.*;
    /// any LTX tensor it also holds (a fine-tuned video expert) replaces the --ltx one.
    #[arg(long)]
    heads: PathBuf,
    /// The SG-WAM config (docs/sgwam_heads.md §1). Default: the heads file's "sgwam_config"
    /// metadata, else <heads>.json, else config.json next to the heads file.
    #[arg(long)]
    heads_config: Option<PathBuf>,
    /// Normalization statistics: {"normalization": {...}, "cameras": [...]}, a bare
    /// {"action": ..., "state": ...}, or openpi's norm_stats.json (then --norm-mode).
    /// Default: the heads config's "normalization".
    #[arg(long)]
    stats: Option<PathBuf>,
    /// quantile or mean_std, for openpi statistics.
    #[arg(long)]
    norm_mode: Option<String>,
    /// Camera view names, comma-separated (default: the stats file's or heads config's "cameras").
    #[arg(long, value_delimiter = ',')]
    cameras: Vec<String>,
    /// T5 tokenizer.json (default: <t5>/tokenizer.json or <t5>/../tokenizer/tokenizer.json).
    #[arg(long)]
    t5_tokenizer: Option<PathBuf>,
    /// Output dtype: keep, bf16, f16 or f32 (A_log and the DeltaNet norm stay f32 if they are).
    #[arg(long, default_value = "keep")]
    dtype: String,
    /// Largest output shard, in GB (10⁹ bytes).
    #[arg(long, default_value_t = 5.0)]
    shard_size_gb: f64,
    #[arg(long)]
    out: PathBuf,
    /// Replace an existing bundle at --out (only a directory holding sgwam.json, never an
    /// input or a directory holding one; the old bundle is removed only after the new one is
    /// complete).
    #[arg(long)]
    force: bool,
    /// Skip checking the tensors against the expected lists (names and shapes) after writing.
    #[arg(long)]
    no_validate: bool,
}

/// One memory-mapped input file.
struct Source {
    path: PathBuf,
    map: memmap2::Mmap,
    header: Header,
}

/// A tensor to copy: from source `file`, entry `entry`, into the output as `name`.
struct Item {
    file: usize,
    entry: HeaderEntry,
    from: DType,
    to: DType,
}

fn open_source(path: &Path) -> Result<Source> {
    let header = read_header(path)?;
    let f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    // SAFETY: read-only map; the input is not modified while we copy.
    let map = unsafe { memmap2::Mmap::map(&f) }.map_err(|e| Error::io(path, e))?;
    let _ = map.advise(memmap2::Advice::Sequential);
    Ok(Source { path: path.to_path_buf(), map, header })
}

/// The safetensors files of a checkpoint directory: the shards of a `*.safetensors.index.json`,
/// else every `*.safetensors` (sorted).
fn checkpoint_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    let mut index = None;
    let mut files = vec![];
    for e in rd {
        let p = e.map_err(|e| Error::io(dir, e))?.path();
        let n = p.file_name().unwrap_or_default().to_string_lossy().to_string();
        if n.ends_with(".safetensors.index.json") {
            index = Some(p);
        } else if n.ends_with(".safetensors") && !n.starts_with("golden") {
            files.push(p);
        }
    }
    if let Some(ix) = index {
        let v = read_json(&ix)?;
        let wm =
            v.get("weight_map").and_then(|m| m.as_object()).ok_or_else(|| Error::Weights(format!("{}: no weight_map", ix.display())))?;
        let mut shards: Vec<String> = wm.values().filter_map(|s| s.as_str().map(String::from)).collect();
        shards.sort();
        shards.dedup();
        let mut out = vec![];
        for s in shards {
            let p = dir.join(&s);
            if !p.is_file() {
                return Err(Error::Weights(format!("{}: shard {s} listed in the index is missing", dir.display())));
            }
            out.push(p);
        }
        return Ok(out);
    }
    if files.is_empty() {
        return Err(Error::Weights(format!("{}: no .safetensors file", dir.display())));
    }
    files.sort();
    Ok(files)
}

/// `dir/sub` when `dir` is a repository root holding `sub/config.json`, else `dir`.
fn subdir(dir: &Path, sub: &str) -> PathBuf {
    if dir.join(sub).join("config.json").is_file() {
        dir.join(sub)
    } else {
        dir.to_path_buf()
    }
}

fn need(path: PathBuf, what: &str) -> Result<PathBuf> {
    if path.is_file() {
        Ok(path)
    } else {
        Err(Error::Input(format!("{what}: {} is missing", path.display())))
    }
}

/// Drops fields that describe the Python class, not the model.
fn strip_class_keys(mut v: serde_json::Value) -> serde_json::Value {
    if let Some(o) = v.as_object_mut() {
        for k in ["_class_name", "_diffusers_version", "_name_or_path"] {
            o.remove(k);
        }
    }
    v
}

fn out_dtype(name: &str, shape: &[usize], from: DType, req: Option<DType>) -> DType {
    match req {
        None => from,
        Some(_) if from == DType::F32 && rule_for(name, shape).keep_f32 => DType::F32,
        Some(d) => d,
    }
}

struct Plan {
    component: Component,
    items: BTreeMap<String, Item>,
    sources: Vec<Source>,
    dropped: Vec<String>,
}

fn plan_component(
    component: Component,
    files: &[PathBuf],
    req: Option<DType>,
    drop: &dyn Fn(&str, &BTreeMap<String, ()>) -> bool,
) -> Result<Plan> {
    let mut sources = vec![];
    for f in files {
        sources.push(open_source(f)?);
    }
    let mut all: BTreeMap<String, ()> = BTreeMap::new();
    for s in &sources {
        for e in &s.header.entries {
            all.insert(e.name.clone(), ());
        }
    }
    let mut items = BTreeMap::new();
    let mut dropped = vec![];
    for (i, s) in sources.iter().enumerate() {
        for e in &s.header.entries {
            if drop(&e.name, &all) {
                dropped.push(e.name.clone());
                continue;
            }
            let from = e.dtype().filter(|d| *d != DType::I32).ok_or_else(|| {
                Error::Weights(format!("{}: tensor {} has dtype {}; weights must be F32, F16 or BF16", s.path.display(), e.name, e.dtype))
            })?;
            let to = out_dtype(&e.name, &e.shape, from, req);
            if items.insert(e.name.clone(), Item { file: i, entry: e.clone(), from, to }).is_some() {
                return Err(Error::Weights(format!("{component}: tensor {} appears in more than one input file", e.name)));
            }
        }
    }
    Ok(Plan { component, items, sources, dropped })
}

const COPY_CHUNK: usize = 64 << 20;

/// Copies every planned tensor into shards under `out/<component>/`; returns the relative file
/// names and the non-finite findings.
fn write_component(out: &Path, plan: &Plan, shard_bytes: u64, bar: &mut Progress) -> Result<(Vec<String>, Vec<String>)> {
    let cname = plan.component.name();
    let metas: Vec<TensorMeta> = plan.items.iter().map(|(n, it)| TensorMeta::new(n.clone(), it.to, &it.entry.shape)).collect();
    let shards = plan_shards(metas, shard_bytes);
    let names = shard_names("model", shards.len());
    let mut files = vec![];
    let mut bad = vec![];
    let mut buf = Vec::with_capacity(COPY_CHUNK * 2);
    for (shard, fname) in shards.into_iter().zip(names) {
        let rel = format!("{cname}/{fname}");
        let mut meta = BTreeMap::new();
        meta.insert("format".to_string(), "pt".to_string());
        let mut w = SafetensorsWriter::create(&out.join(&rel), shard, &meta)?;
        let order = w.order().to_vec();
        for t in &order {
            let it = &plan.items[&t.name];
            let src = &plan.sources[it.file];
            let start = src.header.data_start + it.entry.begin;
            let end = src.header.data_start + it.entry.end;
            bar.set_message(&format!("{cname}: {}", t.name));
            let esz = it.from.size();
            let (mut count, mut first) = (0usize, None);
            let mut off = start;
            while off < end {
                let stop = (off + COPY_CHUNK).min(end);
                let bytes = &src.map[off..stop];
                let (c, f) = non_finite_in(bytes, it.from);
                if first.is_none() {
                    first = f.map(|(i, _)| (off - start) / esz + i);
                }
                count += c;
                if it.from == it.to {
                    w.write(bytes)?;
                } else {
                    buf.clear();
                    convert_bytes(bytes, it.from, it.to, &mut buf)?;
                    w.write(&buf)?;
                }
                // SAFETY: DONTNEED on a private read-only file mapping only drops resident pages.
                unsafe {
                    let _ = src.map.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, off, stop - off);
                }
                bar.inc((stop - off) as u64);
                off = stop;
            }
            if let Some(i) = first {
                bad.push(format!(
                    "{cname}: tensor {} (from {}) has {count} non-finite value(s), the first at flat index {i}",
                    t.name,
                    src.path.display()
                ));
            }
        }
        w.finish()?;
        files.push(rel);
    }
    Ok((files, bad))
}

fn copy_file(src: &Path, out: &Path, rel: &str) -> Result<String> {
    let dst = out.join(rel);
    if let Some(p) = dst.parent() {
        std::fs::create_dir_all(p).map_err(|e| Error::io(p, e))?;
    }
    std::fs::copy(src, &dst).map_err(|e| Error::io(src, e))?;
    Ok(rel.to_string())
}

/// Finds the SG-WAM config for the heads file.
fn heads_config(a: &Args, heads: &Source) -> Result<(serde_json::Value, String)> {
    if let Some(p) = &a.heads_config {
        return Ok((read_json(p)?, p.display().to_string()));
    }
    if let Some(s) = heads.header.metadata.get("sgwam_config") {
        let v = serde_json::from_str(s)
            .map_err(|e| Error::Weights(format!("{}: metadata sgwam_config is not valid JSON: {e}", a.heads.display())))?;
        return Ok((v, format!("{} metadata", a.heads.display())));
    }
    let sib = a.heads.with_extension("json");
    if sib.is_file() {
        return Ok((read_json(&sib)?, sib.display().to_string()));
    }
    if let Some(dir) = a.heads.parent() {
        let c = dir.join("config.json");
        if c.is_file() {
            return Ok((read_json(&c)?, c.display().to_string()));
        }
    }
    Err(Error::Input(format!(
        "no SG-WAM config for {}: pass --heads-config, or ship it as the file's sgwam_config metadata, {}, or config.json beside it",
        a.heads.display(),
        sib.display()
    )))
}

/// Normalization statistics and cameras from --stats / the heads config.
fn stats_and_cameras(a: &Args, hcfg: &serde_json::Value) -> Result<(Normalization, Vec<String>)> {
    let mut cams: Vec<String> = a.cameras.clone();
    let from_value = |v: &serde_json::Value, what: &str| -> Result<Normalization> {
        if v.get("norm_stats").is_some() {
            let mode = match a.norm_mode.as_deref() {
                Some("quantile") => NormMode::Quantile,
                Some("mean_std") => NormMode::MeanStd,
                Some(o) => return Err(Error::Input(format!("--norm-mode {o:?}: want quantile or mean_std"))),
                None => {
                    return Err(Error::Input(format!(
                        "{what} is openpi's norm_stats.json, which carries both mean/std and q01/q99: pass --norm-mode quantile|mean_std"
                    )))
                }
            };
            return Normalization::from_openpi(v, mode, what);
        }
        let n = v.get("normalization").unwrap_or(v);
        serde_json::from_value(n.clone()).map_err(|e| Error::Input(format!("{what}: normalization statistics: {e}")))
    };
    let norm = if let Some(p) = &a.stats {
        let v = read_json(p)?;
        if cams.is_empty() {
            if let Some(c) = v.get("cameras") {
                cams = serde_json::from_value(c.clone()).map_err(|e| Error::Input(format!("{}: cameras: {e}", p.display())))?;
            }
        }
        from_value(&v, &p.display().to_string())?
    } else if let Some(n) = hcfg.get("normalization") {
        from_value(n, "heads config normalization")?
    } else {
        return Err(Error::Input(
            "no normalization statistics: pass --stats FILE (sgwam normalization JSON or openpi norm_stats.json) or put \"normalization\" in the heads config".into(),
        ));
    };
    if cams.is_empty() {
        if let Some(c) = hcfg.get("cameras") {
            cams = serde_json::from_value(c.clone()).map_err(|e| Error::Input(format!("heads config cameras: {e}")))?;
        }
    }
    if cams.is_empty() {
        return Err(Error::Input("no camera names: pass --cameras a,b or put \"cameras\" in the stats file or heads config".into()));
    }
    Ok((norm, cams))
}

fn is_heads_name(n: &str) -> bool {
    n.starts_with("sgwam.") || n.starts_with("action_expert.") || n.contains(".attn_guid.")
}

pub fn run(a: Args) -> Result<()> {
    let t0 = std::time::Instant::now();
    let req = match a.dtype.as_str() {
        "keep" => None,
        d => Some(crate::init::parse_dtype(d)?),
    };
    if a.shard_size_gb.is_nan() || a.shard_size_gb <= 0.0 {
        return Err(Error::Input("--shard-size-gb must be > 0".into()));
    }
    let shard_bytes = (a.shard_size_gb * 1e9) as u64;
    let mut inputs: Vec<(&str, &Path)> =
        vec![("--qwen", &a.qwen), ("--t5", &a.t5), ("--ltx", &a.ltx), ("--vae", &a.vae), ("--heads", &a.heads)];
    for (what, p) in [("--heads-config", &a.heads_config), ("--stats", &a.stats), ("--t5-tokenizer", &a.t5_tokenizer)] {
        if let Some(p) = p {
            inputs.push((what, p));
        }
    }
    check_out_against_inputs(&a.out, &inputs)?;

    // --- inputs: configs, tokenizers, tensor plans (nothing written yet) ---
    let qwen_cfg = read_json(&need(a.qwen.join("config.json"), "--qwen")?)?;
    let qwen_pre = read_json(&need(a.qwen.join("preprocessor_config.json"), "--qwen")?)?;
    let qwen_tok = need(a.qwen.join("tokenizer.json"), "--qwen")?;
    let t5_cfg = read_json(&need(a.t5.join("config.json"), "--t5")?)?;
    let t5_tok = match &a.t5_tokenizer {
        Some(p) => need(p.clone(), "--t5-tokenizer")?,
        None => {
            let cands = [a.t5.join("tokenizer.json"), a.t5.join("..").join("tokenizer").join("tokenizer.json")];
            cands.iter().find(|p| p.is_file()).cloned().ok_or_else(|| {
                Error::Input(format!(
                    "--t5: no tokenizer.json in {} or its sibling tokenizer/ directory; pass --t5-tokenizer FILE",
                    a.t5.display()
                ))
            })?
        }
    };
    let ltx_dir = subdir(&a.ltx, "transformer");
    let ltx_cfg = strip_class_keys(read_json(&need(ltx_dir.join("config.json"), "--ltx")?)?);
    let sched_cands =
        [a.ltx.join("scheduler").join("scheduler_config.json"), ltx_dir.join("..").join("scheduler").join("scheduler_config.json")];
    let (scheduler, sched_src) = match sched_cands.iter().find(|p| p.is_file()) {
        Some(p) => (read_json(p)?, p.display().to_string()),
        None => (ltx_scheduler_config(), "LTX-Video 0.9.1 defaults (no scheduler/scheduler_config.json found)".to_string()),
    };
    FlowMatchConfig::from_json(&scheduler, &sched_src)?;
    let vae_dir = subdir(&a.vae, "vae");
    let vae_cfg = strip_class_keys(read_json(&need(vae_dir.join("config.json"), "--vae")?)?);

    let heads_src = open_source(&need(a.heads.clone(), "--heads")?)?;
    let (mut wam_cfg, hsrc) = heads_config(&a, &heads_src)?;
    let (normalization, cameras) = stats_and_cameras(&a, &wam_cfg)?;
    {
        let o = wam_cfg.as_object_mut().ok_or_else(|| Error::Input(format!("{hsrc}: the SG-WAM config must be a JSON object")))?;
        o.remove("normalization");
        o.remove("cameras");
        o.remove("golden");
        if let Some(t) = o.get("transformer").and_then(|t| t.as_object()) {
            let l = ltx_cfg.as_object().expect("LTX config is an object");
            for (k, v) in t {
                if let Some(lv) = l.get(k) {
                    if lv != v {
                        return Err(Error::Input(format!(
                            "{hsrc}: transformer.{k} = {v} but the LTX checkpoint's config.json has {lv}: heads and video expert do not match"
                        )));
                    }
                }
            }
        }
        o.insert("transformer".into(), ltx_cfg.clone());
    }

    let planner =
        plan_component(Component::Planner, &checkpoint_files(&a.qwen)?, req, &|n, _| n.starts_with("lm_head.") || n.starts_with("mtp."))?;
    let t5 = plan_component(Component::TextEncoder, &checkpoint_files(&a.t5)?, req, &|n, all| {
        n.starts_with("decoder.") || n.starts_with("lm_head.") || (n == "encoder.embed_tokens.weight" && all.contains_key("shared.weight"))
    })?;
    let vae = plan_component(Component::Vae, &checkpoint_files(&vae_dir)?, req, &|_, _| false)?;
    let mut wam = plan_component(Component::Wam, &checkpoint_files(&ltx_dir)?, req, &|_, _| false)?;
    // merge the heads file into the wam plan (heads tensors override base LTX tensors)
    let hidx = wam.sources.len();
    let mut replaced = 0;
    let mut heads_n = 0;
    for e in &heads_src.header.entries {
        let from = e.dtype().filter(|d| *d != DType::I32).ok_or_else(|| {
            Error::Weights(format!("{}: tensor {} has dtype {}; weights must be F32, F16 or BF16", a.heads.display(), e.name, e.dtype))
        })?;
        if !is_heads_name(&e.name) && !wam.items.contains_key(&e.name) {
            return Err(Error::Weights(format!(
                "{}: tensor {} is neither an SG-WAM head (sgwam.*, action_expert.*, *.attn_guid.*) nor an LTX transformer tensor",
                a.heads.display(),
                e.name
            )));
        }
        let to = out_dtype(&e.name, &e.shape, from, req);
        if wam.items.insert(e.name.clone(), Item { file: hidx, entry: e.clone(), from, to }).is_some() {
            replaced += 1;
        }
        heads_n += 1;
    }
    wam.sources.push(heads_src);

    // --- output: written into a staging directory beside --out, moved into place when valid ---
    let derived = [
        ("the T5 tokenizer", t5_tok.as_path()),
        ("the LTX transformer directory", ltx_dir.as_path()),
        ("the VAE directory", vae_dir.as_path()),
    ];
    inputs.extend(derived);
    let staging = Staging::begin(&a.out, a.force, &inputs)?;
    let out = staging.path().to_path_buf();
    let plans = [&planner, &t5, &vae, &wam];
    let total: u64 = plans.iter().flat_map(|p| p.items.values().map(|i| (i.entry.end - i.entry.begin) as u64)).sum();
    let mut bar = Progress::new("convert", total, 64 << 20);
    let mut components = BTreeMap::new();
    let mut bad = vec![];
    for p in plans {
        let (files, b) = write_component(&out, p, shard_bytes, &mut bar)?;
        bad.extend(b);
        let c = p.component;
        let mut entry = ComponentEntry {
            config: serde_json::Value::Null,
            weights: files,
            tokenizer: None,
            preprocessor: None,
            scheduler: None,
            files: vec![],
            source: None,
        };
        match c {
            Component::Planner => {
                entry.config = qwen_cfg.clone();
                entry.tokenizer = Some(copy_file(&qwen_tok, &out, "planner/tokenizer.json")?);
                entry.preprocessor = Some(qwen_pre.clone());
                for extra in ["tokenizer_config.json", "chat_template.jinja", "generation_config.json"] {
                    let src = a.qwen.join(extra);
                    if src.is_file() {
                        entry.files.push(copy_file(&src, &out, &format!("planner/{extra}"))?);
                    }
                }
                entry.source = Some(a.qwen.display().to_string());
            }
            Component::TextEncoder => {
                entry.config = t5_cfg.clone();
                entry.tokenizer = Some(copy_file(&t5_tok, &out, "text_encoder/tokenizer.json")?);
                entry.source = Some(a.t5.display().to_string());
            }
            Component::Vae => {
                entry.config = vae_cfg.clone();
                entry.source = Some(vae_dir.display().to_string());
            }
            Component::Wam => {
                entry.config = wam_cfg.clone();
                entry.scheduler = Some(scheduler.clone());
                entry.source = Some(format!("{} + {} (config: {hsrc}; scheduler: {sched_src})", ltx_dir.display(), a.heads.display()));
            }
        }
        components.insert(c.name().to_string(), entry);
    }
    bar.finish();
    for p in plans {
        if !p.dropped.is_empty() {
            eprintln!(
                "{}: left out {} tensor(s) the engine does not use ({}{})",
                p.component,
                p.dropped.len(),
                p.dropped[..p.dropped.len().min(4)].join(", "),
                if p.dropped.len() > 4 { ", …" } else { "" }
            );
        }
    }
    if replaced > 0 {
        eprintln!("wam: {replaced} of the heads file's {heads_n} tensors replaced the LTX checkpoint's");
    }
    if !bad.is_empty() {
        return Err(sgwam::bundle::validate::problems_error(
            &format!("{}: not written (no {MANIFEST_FILE}, nothing changed there) because the inputs hold NaN/Inf", a.out.display()),
            &bad,
        ));
    }
    let manifest = Manifest {
        format_version: FORMAT_VERSION,
        preset: wam_cfg.get("preset").and_then(|p| p.as_str()).map(String::from),
        created_by: Some("weights_tool convert".into()),
        components,
        normalization,
        cameras,
        serve_keys: None,
        vae_frame: Some(VaeFrame::default()),
    };
    write_manifest(&out, &manifest)?;
    let expect = |c: Component, cfg: &serde_json::Value| component_params(c, cfg);
    let opts = LoadOptions { check_finite: false, expected: if a.no_validate { None } else { Some(&expect) }, ..LoadOptions::default() };
    if let Err(e) = Bundle::load(&out, &opts) {
        return Err(Error::Weights(format!("the converted bundle failed validation, so nothing was written to {}:\n{e}", a.out.display())));
    }
    staging.commit()?;
    eprintln!("wrote {} ({:.2} GB) in {:.1}s", a.out.display(), total as f64 / 1e9, t0.elapsed().as_secs_f64());
    Ok(())
}
