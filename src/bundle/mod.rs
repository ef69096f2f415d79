//! Model bundles: one directory with `sgwam.json` (configs of every component,
//! weight and tokenizer file lists, normalization statistics, camera names,
//! sampler defaults) plus the safetensors and tokenizer files it names.
//! docs/bundle.md documents the format.
//!
//! `Bundle::load` validates everything up front — manifest fields, files,
//! tensor names/shapes/dtypes against the model's expected lists, NaN/Inf in
//! weights, statistics against the action/state dimensions, cross-component
//! widths — and reports every problem at once, each naming the file, tensor or
//! field.

pub mod bounds;
pub mod init;
pub mod manifest;
pub mod presets;
pub mod stats;
pub mod synthetic_tokenizer;
pub mod validate;
pub mod writer;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub use manifest::{Component, ComponentEntry, Manifest, ResizeMode, VaeFrame, FORMAT_VERSION, MANIFEST_FILE};
pub use presets::ComponentSpec;
pub use stats::{NormMode, NormStats, Normalization};

use crate::error::{Error, Result};
use crate::sampler::{FlowMatchConfig, Mode};
use crate::weights::WeightStore;

/// Most values of one action chunk (action_horizon × action_dim) a bundle may declare.
pub const MAX_ACTION_CHUNK: usize = 1 << 20;

/// (tensor name, shape) pairs: what a component's model code reads.
pub type ParamList = Vec<(String, Vec<usize>)>;

/// Expected tensors per component (from the model code: `policy::params::component_params`).
pub type Expected = BTreeMap<Component, ParamList>;

/// The model's expected tensors of a component, given the component's config.
pub type ExpectFn<'a> = &'a dyn Fn(Component, &serde_json::Value) -> Result<ParamList>;

/// Sampler defaults (`components.wam.config.sampler`).
#[derive(Clone, Debug, PartialEq)]
pub struct SamplerDefaults {
    pub mode: Mode,
    pub num_steps: usize,
    pub action_shift: f64,
    pub guidance_scale: f32,
    pub seed: u64,
}

impl Default for SamplerDefaults {
    fn default() -> Self {
        SamplerDefaults { mode: Mode::Fast, num_steps: 10, action_shift: 5.0, guidance_scale: 1.0, seed: 0 }
    }
}

/// Action-chunk geometry (`components.wam.config.action_expert`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dims {
    /// A: action dimensions.
    pub action_dim: usize,
    /// S: state dimensions.
    pub state_dim: usize,
    /// H: actions per chunk.
    pub action_horizon: usize,
}

/// How thoroughly `Bundle::load` checks.
#[derive(Clone, Copy)]
pub struct LoadOptions<'a> {
    /// Scan every weight for NaN/Inf (reads all weight bytes once; streaming), and 16-bit
    /// tensors for data of the other 16-bit dtype.
    pub check_finite: bool,
    /// Expected tensors of a component given its config; `None` skips the name/shape check.
    pub expected: Option<ExpectFn<'a>>,
    /// Follow symlinks that lead out of the bundle directory. Off by default: a bundle is a
    /// trust boundary, and a link inside it must not make the engine read arbitrary files.
    /// `LoadOptions::default()` turns it on when `ALLOW_LINKS_ENV` is `1`.
    pub allow_links_outside: bool,
}

/// The environment variable that lets `LoadOptions::default()` follow symlinks out of a bundle.
pub const ALLOW_LINKS_ENV: &str = "SGWAM_ALLOW_LINKS_OUTSIDE_BUNDLE";

impl Default for LoadOptions<'_> {
    fn default() -> Self {
        LoadOptions { check_finite: true, expected: None, allow_links_outside: std::env::var(ALLOW_LINKS_ENV).is_ok_and(|v| v == "1") }
    }
}

/// A loaded bundle: manifest plus one memory-mapped `WeightStore` per component.
pub struct Bundle {
    pub dir: PathBuf,
    pub manifest: Manifest,
    /// Tensors of each component, memory-mapped (names as in the files).
    pub weights: BTreeMap<Component, WeightStore>,
    pub dims: Dims,
    pub sampler: SamplerDefaults,
    /// The video schedule of `joint` mode (`components.wam.scheduler`, default LTX-Video 0.9.1).
    pub scheduler: FlowMatchConfig,
    /// How camera frames become VAE input (`vae_frame`, default `VaeFrame::default()`).
    pub vae_frame: VaeFrame,
}

impl std::fmt::Debug for Bundle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Bundle({}, {:?}, {:?})", self.dir.display(), self.dims, self.sampler)
    }
}

/// Walks a JSON object along a dotted path.
fn at<'a>(v: &'a serde_json::Value, path: &str) -> Option<&'a serde_json::Value> {
    path.split('.').try_fold(v, |cur, k| cur.get(k))
}

fn rel_path_ok(p: &str) -> bool {
    let path = Path::new(p);
    !p.is_empty() && path.is_relative() && path.components().all(|c| matches!(c, std::path::Component::Normal(_)))
}

/// A file the manifest names, as a regular file inside the bundle directory `root` (already
/// canonical) once symlinks are resolved; the problem otherwise, naming `what` and `rel`.
fn bundle_file(root: &Path, rel: &str, what: &str, allow_outside: bool) -> std::result::Result<PathBuf, String> {
    let p = root.join(rel);
    let real = match std::fs::canonicalize(&p) {
        Ok(r) => r,
        Err(_) if std::fs::symlink_metadata(&p).is_ok() => return Err(format!("{what} {rel} is a broken symbolic link")),
        Err(_) => return Err(format!("{what} {rel} is missing")),
    };
    if !allow_outside && !real.starts_with(root) {
        return Err(format!(
            "{what} {rel} resolves to {}, outside the bundle directory (symbolic link?); set {ALLOW_LINKS_ENV}=1 to allow it",
            real.display()
        ));
    }
    match std::fs::metadata(&real) {
        Ok(m) if m.is_file() => Ok(p),
        Ok(_) => Err(format!("{what} {rel} is not a regular file")),
        Err(e) => Err(format!("{what} {rel}: {e}")),
    }
}

/// Whether a tokenizer.json fits the component it serves, told by its special tokens: the
/// planner's (Qwen3.5) has the chat and vision tokens, T5's has `</s>` and `<pad>` and none of
/// Qwen's. The problem otherwise, naming the file.
fn tokenizer_identity(c: Component, file: &str, v: &serde_json::Value) -> Option<String> {
    let added: std::collections::BTreeSet<&str> =
        v.get("added_tokens").and_then(|a| a.as_array()).into_iter().flatten().filter_map(|t| t.get("content")?.as_str()).collect();
    let has_vocab = |tok: &str| v["model"].get("vocab").and_then(|m| m.as_object()).is_some_and(|m| m.contains_key(tok));
    let has = |tok: &str| added.contains(tok) || has_vocab(tok);
    let qwen = ["<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|image_pad|>"];
    match c {
        Component::Planner => {
            let kind = v["model"].get("type").and_then(|k| k.as_str()).unwrap_or("?");
            let missing: Vec<&str> = qwen.iter().copied().filter(|t| !has(t)).collect();
            if kind != "BPE" || !missing.is_empty() {
                return Some(format!(
                    "tokenizer file {file} is not Qwen3.5's (a {kind} model{}); the planner needs Qwen's byte-level BPE tokenizer.json (is this T5's?)",
                    if missing.is_empty() { String::new() } else { format!(" without {}", missing.join(", ")) }
                ));
            }
        }
        _ => {
            if qwen.iter().any(|t| has(t)) {
                return Some(format!("tokenizer file {file} has Qwen's chat tokens: it is the planner's, not T5's"));
            }
            if !has("</s>") {
                return Some(format!("tokenizer file {file} has no </s> token; the text encoder needs T5's tokenizer.json"));
            }
        }
    }
    None
}

impl Bundle {
    /// Loads and validates a bundle with the default options but no expected tensor lists
    /// (structure, files, statistics, NaN/Inf).
    pub fn open(dir: &Path) -> Result<Bundle> {
        Self::load(dir, &LoadOptions::default())
    }

    /// Loads `dir` and validates everything `opts` asks for; all problems are reported in
    /// one `Error::Weights`, one line each.
    pub fn load(dir: &Path, opts: &LoadOptions) -> Result<Bundle> {
        let d = dir.display();
        if !dir.is_dir() {
            return Err(Error::Weights(format!("{d}: bundle directory does not exist")));
        }
        let root = std::fs::canonicalize(dir).map_err(|e| Error::io(dir, e))?;
        let mpath = dir.join(MANIFEST_FILE);
        if !mpath.is_file() {
            return Err(Error::Weights(format!(
                "{d}: not an sgwam bundle: no {MANIFEST_FILE} (weights_tool writes it last, so an interrupted init/convert leaves none)"
            )));
        }
        bundle_file(&root, MANIFEST_FILE, "manifest", opts.allow_links_outside).map_err(|e| Error::Weights(format!("{d}: {e}")))?;
        let text = crate::io_limits::read_text_bounded(&mpath, crate::io_limits::MAX_JSON_BYTES, "manifest")?;
        let raw: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| Error::Weights(format!("{}: invalid JSON: {e}", mpath.display())))?;
        if let Some(v) = raw.get("format_version").and_then(|v| v.as_u64()) {
            if v > FORMAT_VERSION as u64 {
                return Err(Error::Weights(format!(
                    "{}: format_version {v} is newer than this engine reads ({FORMAT_VERSION}); update sgwam",
                    mpath.display()
                )));
            }
        }
        let manifest: Manifest = serde_json::from_value(raw).map_err(|e| Error::Weights(format!("{}: {e}", mpath.display())))?;
        let mut problems: Vec<String> = vec![];
        if manifest.format_version == 0 {
            problems.push(format!("{MANIFEST_FILE}: format_version 0 is not valid (current: {FORMAT_VERSION})"));
        }
        for name in manifest.components.keys() {
            if Component::parse(name).is_none() {
                problems.push(format!(
                    "{MANIFEST_FILE}: unknown component components.{name} (known: {})",
                    Component::ALL.map(|c| c.name()).join(", ")
                ));
            }
        }

        // components: files, headers, stores
        let mut weights = BTreeMap::new();
        // components whose config breaks a sanity bound: no tensor list is derived from it
        let mut unbounded = std::collections::BTreeSet::new();
        for c in Component::ALL {
            let key = format!("components.{c}");
            let Some(entry) = manifest.component(c) else {
                problems.push(format!("{MANIFEST_FILE}: {key} is missing"));
                continue;
            };
            if !entry.config.is_object() {
                problems.push(format!("{MANIFEST_FILE}: {key}.config must be a JSON object"));
            }
            if entry.weights.is_empty() {
                problems.push(format!("{MANIFEST_FILE}: {key}.weights lists no file"));
            }
            let mut files_ok = true;
            let mut headers = vec![];
            for f in &entry.weights {
                if !rel_path_ok(f) {
                    problems.push(format!("{MANIFEST_FILE}: {key}.weights entry {f:?} must be a relative path inside the bundle"));
                    files_ok = false;
                    continue;
                }
                let p = match bundle_file(&root, f, "weight file", opts.allow_links_outside) {
                    Ok(p) => p,
                    Err(e) => {
                        problems.push(format!("{c}: {e}"));
                        files_ok = false;
                        continue;
                    }
                };
                match validate::read_header(&p) {
                    Ok(h) => {
                        for e in &h.entries {
                            if e.dtype().is_none() {
                                problems
                                    .push(format!("{c}: {f}: tensor {} has dtype {}; weights must be F32, F16 or BF16", e.name, e.dtype));
                                files_ok = false;
                            }
                        }
                        headers.push((f.clone(), h));
                    }
                    Err(e) => {
                        problems.push(format!("{c}: {e}"));
                        files_ok = false;
                    }
                }
            }
            let refs: Vec<(String, &validate::Header)> = headers.iter().map(|(f, h)| (f.clone(), h)).collect();
            let dups = validate::duplicate_names(&refs);
            if !dups.is_empty() {
                files_ok = false;
                problems.extend(dups.into_iter().map(|x| format!("{c}: duplicate tensor {x}")));
            }
            if files_ok {
                let mut store = WeightStore::new();
                let mut ok = true;
                for f in &entry.weights {
                    if let Err(e) = store.load_safetensors(&dir.join(f)) {
                        problems.push(format!("{c}: {e}"));
                        ok = false;
                    }
                }
                if ok {
                    weights.insert(c, store);
                }
            }
            if c.has_tokenizer() {
                match &entry.tokenizer {
                    None => problems.push(format!("{MANIFEST_FILE}: {key}.tokenizer is missing (a tokenizer.json path)")),
                    Some(t) if !rel_path_ok(t) => problems.push(format!("{MANIFEST_FILE}: {key}.tokenizer {t:?} must be a relative path")),
                    Some(t) => match bundle_file(&root, t, "tokenizer file", opts.allow_links_outside).and_then(|p| {
                        crate::io_limits::read_bounded(&p, crate::io_limits::MAX_JSON_BYTES, "tokenizer file").map_err(|e| e.to_string())
                    }) {
                        Err(e) => problems.push(format!("{c}: {e}")),
                        Ok(b) => match serde_json::from_slice::<serde_json::Value>(&b) {
                            Err(e) => problems.push(format!("{c}: tokenizer file {t} is not valid JSON: {e}")),
                            Ok(v) if v.get("model").is_none() => {
                                problems.push(format!("{c}: tokenizer file {t} has no \"model\" (not a Hugging Face tokenizer.json)"))
                            }
                            Ok(v) => problems.extend(tokenizer_identity(c, t, &v).map(|p| format!("{c}: {p}"))),
                        },
                    },
                }
            } else if entry.tokenizer.is_some() {
                problems.push(format!("{MANIFEST_FILE}: {key}.tokenizer is not used by this component"));
            }
            let table = match c {
                Component::Planner => bounds::PLANNER,
                Component::TextEncoder => bounds::TEXT_ENCODER,
                Component::Vae => bounds::VAE,
                Component::Wam => bounds::WAM,
            };
            let out_of_bounds = bounds::problems(MANIFEST_FILE, &format!("{key}.config"), &entry.config, table);
            if !out_of_bounds.is_empty() {
                unbounded.insert(c);
                problems.extend(out_of_bounds);
            }
            if c == Component::Planner {
                match &entry.preprocessor {
                    None => problems.push(format!("{MANIFEST_FILE}: {key}.preprocessor is missing (the preprocessor_config.json content)")),
                    Some(p) => {
                        for k in ["image_mean", "image_std", "patch_size", "merge_size"] {
                            if p.get(k).is_none() {
                                problems.push(format!("{MANIFEST_FILE}: {key}.preprocessor.{k} is missing"));
                            }
                        }
                        problems.extend(bounds::problems(MANIFEST_FILE, &format!("{key}.preprocessor"), p, bounds::PREPROCESSOR));
                    }
                }
            } else if entry.preprocessor.is_some() {
                problems.push(format!("{MANIFEST_FILE}: {key}.preprocessor is only for the planner"));
            }
            if c != Component::Wam && entry.scheduler.is_some() {
                problems.push(format!("{MANIFEST_FILE}: {key}.scheduler is only for wam"));
            }
            for f in &entry.files {
                if !rel_path_ok(f) {
                    problems.push(format!("{MANIFEST_FILE}: {key}.files entry {f:?} must be a relative path"));
                } else if let Err(e) = bundle_file(&root, f, "file", opts.allow_links_outside) {
                    problems.push(format!("{c}: {e}"));
                }
            }
        }

        // wam config: dims, sampler, scheduler
        let wam = manifest.component(Component::Wam);
        let wcfg = wam.map(|e| &e.config);
        let num = |path: &str, problems: &mut Vec<String>| -> Option<usize> {
            let v = wcfg.and_then(|c| at(c, path));
            match v.map(|v| v.as_u64()) {
                Some(Some(x)) if x > 0 => Some(x as usize),
                Some(_) => {
                    problems.push(format!("{MANIFEST_FILE}: components.wam.config.{path} must be a positive integer"));
                    None
                }
                None => {
                    if wcfg.is_some() {
                        problems.push(format!("{MANIFEST_FILE}: components.wam.config.{path} is missing"));
                    }
                    None
                }
            }
        };
        let a = num("action_expert.action_dim", &mut problems);
        let s = num("action_expert.state_dim", &mut problems);
        let h = num("action_expert.action_horizon", &mut problems);
        let dims = Dims { action_dim: a.unwrap_or(0), state_dim: s.unwrap_or(0), action_horizon: h.unwrap_or(0) };
        if dims.action_horizon.saturating_mul(dims.action_dim) > MAX_ACTION_CHUNK {
            problems.push(format!(
                "{MANIFEST_FILE}: components.wam.config.action_expert: action_horizon × action_dim = {} × {} is above the sane maximum of {MAX_ACTION_CHUNK} values per chunk",
                dims.action_horizon, dims.action_dim
            ));
        }
        let sampler = match wcfg.and_then(|c| c.get("sampler")) {
            None => SamplerDefaults::default(),
            Some(sv) => parse_sampler(sv, &mut problems),
        };
        let scheduler = match wam.and_then(|e| e.scheduler.as_ref()) {
            None => FlowMatchConfig::ltx_video(),
            Some(v) => match FlowMatchConfig::from_json(v, &format!("{MANIFEST_FILE}: components.wam.scheduler")) {
                Ok(c) => c,
                Err(e) => {
                    problems.push(e.to_string());
                    FlowMatchConfig::ltx_video()
                }
            },
        };
        if let (Some(a), Some(s)) = (a, s) {
            problems.extend(manifest.normalization.problems(a, s));
        }

        // cameras
        if manifest.cameras.is_empty() {
            problems.push(format!("{MANIFEST_FILE}: cameras lists no camera view"));
        }
        if manifest.cameras.len() > bounds::MAX_CAMERAS {
            problems.push(format!(
                "{MANIFEST_FILE}: cameras lists {} views, above the sane maximum of {}",
                manifest.cameras.len(),
                bounds::MAX_CAMERAS
            ));
        }
        let mut seen = std::collections::BTreeSet::new();
        for (i, cam) in manifest.cameras.iter().enumerate() {
            if cam.trim().is_empty() {
                problems.push(format!("{MANIFEST_FILE}: cameras[{i}] is empty"));
            } else if !seen.insert(cam) {
                problems.push(format!("{MANIFEST_FILE}: camera {cam:?} is listed twice"));
            }
        }

        let vae_frame = manifest.vae_frame.unwrap_or_default();
        problems.extend(bounds::vae_frame_problems(MANIFEST_FILE, &vae_frame));

        // cross-component widths
        let cfg = |c: Component| manifest.component(c).map(|e| &e.config);
        let cross = [
            ("planner", "text_config.hidden_size", Component::Planner, "planner.hidden_size"),
            ("text_encoder", "d_model", Component::TextEncoder, "transformer.caption_channels"),
            ("vae", "latent_channels", Component::Vae, "transformer.in_channels"),
        ];
        for (cname, field, comp, wfield) in cross {
            if let (Some(x), Some(w)) = (cfg(comp).and_then(|c| at(c, field)), wcfg.and_then(|c| at(c, wfield))) {
                if x != w {
                    problems.push(format!(
                        "components.{cname}.config.{field} = {x} but components.wam.config.{wfield} = {w}: the components do not fit together"
                    ));
                }
            }
        }

        // tensors against the model's lists
        if let Some(expect) = opts.expected {
            for c in Component::ALL {
                let (Some(entry), Some(store)) = (manifest.component(c), weights.get(&c)) else { continue };
                if unbounded.contains(&c) {
                    continue;
                }
                match expect(c, &entry.config) {
                    Ok(list) => problems.extend(validate::tensor_problems(c.name(), store, &list)),
                    Err(e) => problems.push(format!("components.{c}.config: {e}")),
                }
            }
        }

        // NaN / Inf
        if opts.check_finite {
            // Reading every weight byte once takes a while on multi-GB bundles: show a bar (stderr)
            // past 512 MiB.
            let total: u64 = Component::ALL
                .iter()
                .filter_map(|&c| manifest.component(c).filter(|_| weights.contains_key(&c)))
                .flat_map(|e| e.weights.iter())
                .filter_map(|f| std::fs::metadata(dir.join(f)).ok().map(|m| m.len()))
                .sum();
            let mut bar = crate::progress::Progress::new("load (NaN/Inf scan)", total, 512 << 20);
            for c in Component::ALL {
                let Some(entry) = manifest.component(c) else { continue };
                if !weights.contains_key(&c) {
                    continue;
                }
                for f in &entry.weights {
                    bar.set_message(f);
                    match validate::scan_file_finite(&dir.join(f), |n| bar.inc(n)) {
                        Ok(bad) => problems.extend(bad.into_iter().map(|b| format!("{c}: {b}"))),
                        Err(e) => problems.push(format!("{c}: {e}")),
                    }
                    match validate::dtype_mislabels(&dir.join(f)) {
                        Ok(bad) => problems.extend(bad.into_iter().map(|b| format!("{c}: {f}: {b}"))),
                        Err(e) => problems.push(format!("{c}: {e}")),
                    }
                }
            }
            bar.finish();
        }

        if !problems.is_empty() {
            return Err(validate::problems_error(&format!("bundle {d}"), &problems));
        }
        Ok(Bundle { dir: dir.to_path_buf(), manifest, weights, dims, sampler, scheduler, vae_frame })
    }

    /// Checks the loaded tensors against `expected` lists (components absent from the map are
    /// not checked); every problem in one error.
    pub fn validate(&self, expected: &Expected) -> Result<()> {
        let mut problems = vec![];
        for (c, list) in expected {
            match self.weights.get(c) {
                Some(store) => problems.extend(validate::tensor_problems(c.name(), store, list)),
                None => problems.push(format!("{c}: no weights loaded")),
            }
        }
        if problems.is_empty() {
            Ok(())
        } else {
            Err(validate::problems_error(&format!("bundle {}", self.dir.display()), &problems))
        }
    }

    pub fn entry(&self, c: Component) -> &ComponentEntry {
        self.manifest.component(c).expect("a loaded bundle has every component")
    }

    /// A component's upstream config (see `ComponentEntry::config`).
    pub fn config(&self, c: Component) -> &serde_json::Value {
        &self.entry(c).config
    }

    /// A component's tensors.
    pub fn store(&self, c: Component) -> &WeightStore {
        self.weights.get(&c).expect("a loaded bundle has every component's weights")
    }

    /// Absolute path of a component's `tokenizer.json` (planner, text_encoder).
    pub fn tokenizer_path(&self, c: Component) -> Option<PathBuf> {
        self.entry(c).tokenizer.as_ref().map(|t| self.dir.join(t))
    }

    /// The planner's `preprocessor_config.json` content.
    pub fn preprocessor(&self) -> &serde_json::Value {
        self.entry(Component::Planner).preprocessor.as_ref().expect("validated at load")
    }

    pub fn normalization(&self) -> &Normalization {
        &self.manifest.normalization
    }

    pub fn cameras(&self) -> &[String] {
        &self.manifest.cameras
    }

    /// Model-space actions `[H, A]` (or any `[…, A]`) → robot actions.
    pub fn unnormalize_actions(&self, x: &[f32]) -> Result<Vec<f32>> {
        if self.dims.action_dim == 0 || !x.len().is_multiple_of(self.dims.action_dim) {
            return Err(Error::Shape(format!("actions: {} values are not rows of A = {}", x.len(), self.dims.action_dim)));
        }
        self.manifest.normalization.action.unnormalize(x)
    }

    /// Robot state `[S]` → model-space state.
    pub fn normalize_state(&self, s: &[f32]) -> Result<Vec<f32>> {
        if s.len() != self.dims.state_dim {
            return Err(Error::Input(format!("state has {} values, the bundle's state_dim is {}", s.len(), self.dims.state_dim)));
        }
        self.manifest.normalization.state.normalize(s)
    }

    /// Number of scalar parameters of a component.
    pub fn param_count(&self, c: Component) -> usize {
        self.weights.get(&c).map_or(0, |s| s.iter().map(|(_, w)| w.numel()).sum())
    }
}

fn parse_sampler(v: &serde_json::Value, problems: &mut Vec<String>) -> SamplerDefaults {
    let mut s = SamplerDefaults::default();
    let key = format!("{MANIFEST_FILE}: components.wam.config.sampler");
    let Some(o) = v.as_object() else {
        problems.push(format!("{key} must be a JSON object"));
        return s;
    };
    for k in o.keys() {
        if !["mode", "num_steps", "action_shift", "guidance_scale", "seed"].contains(&k.as_str()) {
            problems.push(format!("{key}.{k} is not a sampler setting (mode, num_steps, action_shift, guidance_scale, seed)"));
        }
    }
    if let Some(m) = o.get("mode") {
        match m.as_str().and_then(|m| m.parse::<Mode>().ok()) {
            Some(m) => s.mode = m,
            None => problems.push(format!("{key}.mode must be \"fast\" or \"joint\", got {m}")),
        }
    }
    if let Some(n) = o.get("num_steps") {
        match n.as_u64() {
            Some(n) if n >= 1 => match crate::limits::check_steps(&format!("{key}.num_steps"), n.min(usize::MAX as u64) as usize) {
                Ok(()) => s.num_steps = n as usize,
                Err(e) => problems.push(e.to_string()),
            },
            _ => problems.push(format!("{key}.num_steps must be an integer >= 1, got {n}")),
        }
    }
    if let Some(x) = o.get("action_shift") {
        match x.as_f64() {
            Some(x) if x.is_finite() && x > 0.0 => s.action_shift = x,
            _ => problems.push(format!("{key}.action_shift must be a number > 0, got {x}")),
        }
    }
    if let Some(x) = o.get("guidance_scale") {
        match x.as_f64() {
            Some(x) => match crate::limits::check_guidance(&format!("{key}.guidance_scale"), x) {
                Ok(()) => s.guidance_scale = x as f32,
                Err(e) => problems.push(e.to_string()),
            },
            _ => problems.push(format!("{key}.guidance_scale must be a finite number, got {x}")),
        }
    }
    if let Some(x) = o.get("seed") {
        match x.as_u64() {
            Some(x) => s.seed = x,
            None => problems.push(format!("{key}.seed must be a non-negative integer, got {x}")),
        }
    }
    s
}
