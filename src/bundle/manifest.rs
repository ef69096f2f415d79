//! `sgwam.json`: the bundle manifest (docs/bundle.md is its full description).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::stats::Normalization;
use crate::pil_resize::Filter;

/// The manifest file name inside a bundle directory.
pub const MANIFEST_FILE: &str = "sgwam.json";
/// The newest manifest layout this engine reads and writes.
pub const FORMAT_VERSION: u32 = 1;

/// The model components of a bundle, each with its own config and weight files.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Component {
    /// Qwen3.5 VLM (vision tower + text trunk), upstream names `model.visual.*`, `model.language_model.*`.
    Planner,
    /// T5 v1.1 encoder (`shared.weight`, `encoder.*`).
    TextEncoder,
    /// LTX-Video causal VAE (`encoder.*`, `decoder.*`, `latents_mean`, `latents_std`).
    Vae,
    /// The world-action model: LTX-Video DiT (diffusers names, unprefixed) + `attn_guid`
    /// guidance branch + `action_expert.*` + the planner-side `sgwam.*` heads (query tokens,
    /// resamplers, fusion), one flat namespace as in docs/sgwam_heads.md §2.
    Wam,
}

impl Component {
    pub const ALL: [Component; 4] = [Component::Planner, Component::TextEncoder, Component::Vae, Component::Wam];

    /// The key in `sgwam.json` and the sub-directory name.
    pub fn name(self) -> &'static str {
        match self {
            Component::Planner => "planner",
            Component::TextEncoder => "text_encoder",
            Component::Vae => "vae",
            Component::Wam => "wam",
        }
    }

    pub fn parse(s: &str) -> Option<Component> {
        Component::ALL.into_iter().find(|c| c.name() == s)
    }

    /// Whether the component needs a tokenizer file.
    pub fn has_tokenizer(self) -> bool {
        matches!(self, Component::Planner | Component::TextEncoder)
    }
}

impl std::fmt::Display for Component {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// One component's entry in `components`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ComponentEntry {
    /// The upstream config, verbatim: Qwen3.5 `config.json`, T5 `config.json`, the VAE's
    /// diffusers `config.json`, or the SG-WAM config of docs/sgwam_heads.md §1 for `wam`.
    pub config: serde_json::Value,
    /// Safetensors files, relative to the bundle directory; together they hold the
    /// component's tensors (no name may appear twice).
    pub weights: Vec<String>,
    /// `tokenizer.json` (Hugging Face tokenizers format), relative path; planner and text_encoder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tokenizer: Option<String>,
    /// Planner only: the upstream `preprocessor_config.json` content.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preprocessor: Option<serde_json::Value>,
    /// Wam only: the LTX-Video `scheduler/scheduler_config.json` content (video schedule of
    /// `joint` mode). Absent: LTX-Video 0.9.1's values.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scheduler: Option<serde_json::Value>,
    /// Other files shipped with the component (e.g. `tokenizer_config.json`), relative paths;
    /// they must exist.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub files: Vec<String>,
    /// Informative: where the weights came from (a checkpoint directory, `init --seed N`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<String>,
}

/// The whole `sgwam.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format_version: u32,
    /// Informative preset name (`tiny`, `small`, `sgwam-2b`, or a checkpoint name).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preset: Option<String>,
    /// Informative: the command that wrote the bundle.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub created_by: Option<String>,
    /// `planner`, `text_encoder`, `vae`, `wam` (all four required).
    pub components: BTreeMap<String, ComponentEntry>,
    /// Action / state normalization statistics.
    pub normalization: Normalization,
    /// Camera view names, in the order the model sees the views.
    pub cameras: Vec<String>,
    /// Observation keys `sgwam serve` reads for this bundle (docs/serve.md); absent: the defaults.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub serve_keys: Option<ServeKeys>,
    /// How camera frames become VAE input (docs/bundle.md §2); absent (manifests written before
    /// the field existed): `VaeFrame::default()`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vae_frame: Option<VaeFrame>,
}

/// The VAE's input resolution and resize rule, as diffusers' LTX-Video pipelines prepare a
/// conditioning frame: `VideoProcessor(vae_scale_factor=32).preprocess(image, height, width,
/// resize_mode)` with `VaeImageProcessor`'s `resample` filter (`policy/camera.rs`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VaeFrame {
    /// Rows of the frame the VAE encodes: a positive multiple of the VAE's spatial compression (32).
    pub height: usize,
    /// Columns, likewise.
    pub width: usize,
    /// The Pillow filter (`VaeImageProcessor(resample=…)`, default `lanczos`).
    #[serde(default = "default_resample", with = "filter_name")]
    pub resample: Filter,
    /// `preprocess(…, resize_mode=…)`, default `default` (stretch to height × width).
    #[serde(default)]
    pub resize_mode: ResizeMode,
}

fn default_resample() -> Filter {
    Filter::Lanczos
}

impl Default for VaeFrame {
    /// 256 × 256, Lanczos, stretched: `sgwam-2b`'s frame (and the end-to-end golden's); SG-WAM's
    /// paper names none. `presets::vae_frame` gives each preset's.
    fn default() -> Self {
        VaeFrame { height: 256, width: 256, resample: Filter::Lanczos, resize_mode: ResizeMode::Default }
    }
}

/// diffusers' `VaeImageProcessor.resize` modes for PIL images.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ResizeMode {
    /// Resize to exactly height × width; the aspect ratio is not kept (what the LTX pipelines do).
    #[default]
    Default,
    /// Keep the aspect ratio, cover height × width, cut the overflow around the centre.
    Crop,
    /// Keep the aspect ratio, fit inside height × width, centre, and fill the margins with
    /// bands resampled from the resized image's edge rows (or columns).
    Fill,
}

impl ResizeMode {
    pub fn name(self) -> &'static str {
        match self {
            ResizeMode::Default => "default",
            ResizeMode::Crop => "crop",
            ResizeMode::Fill => "fill",
        }
    }
}

/// `resample` as its diffusers name; an unknown one is an error that names the field.
mod filter_name {
    use serde::{Deserialize, Deserializer, Serializer};

    use crate::pil_resize::Filter;

    pub fn serialize<S: Serializer>(f: &Filter, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(f.name())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Filter, D::Error> {
        let name = String::deserialize(d)?;
        Filter::parse(&name).ok_or_else(|| {
            serde::de::Error::custom(format!(
                "vae_frame.resample {name:?} is not a supported filter (known: {})",
                Filter::ALL.map(|f| f.name()).join(", ")
            ))
        })
    }
}

/// Which openpi observation keys hold each camera's image, the state and the instruction
/// (docs/serve.md §2). Every entry is optional; an absent one keeps its default.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServeKeys {
    /// Camera name → key (default `observation/<camera>`).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub images: BTreeMap<String, String>,
    /// One key, or several comma-separated whose vectors are concatenated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prompt: Option<String>,
    /// Image keys a client sends that no camera reads (otherwise an unmapped image is an error).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub ignore: Vec<String>,
}

impl Manifest {
    pub fn component(&self, c: Component) -> Option<&ComponentEntry> {
        self.components.get(c.name())
    }

    /// Pretty JSON as written to `sgwam.json`.
    pub fn to_json(&self) -> String {
        let mut s = serde_json::to_string_pretty(self).expect("a manifest always serializes");
        s.push('\n');
        s
    }
}
