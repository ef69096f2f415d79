//! Which tensors each component's checkpoint holds, from one source of truth: the model code
//! that builds its graphs (each model's `checkpoint_params` builds them without data and lists
//! the weights they read). `Policy::load` checks bundles against these lists, `weights_tool
//! init` writes them, `convert` and `inspect --check` check against them: adding a parameter to
//! a graph needs no second edit anywhere.

use serde_json::Value;

use crate::bundle::presets::{preset_configs, ComponentSpec};
use crate::bundle::{Component, ParamList};
use crate::error::{Error, Result};
use crate::model::config::parse;
use crate::model::heads::config::HeadsConfig;
use crate::model::ltx_vae::{LtxVae, LtxVaeConfig};
use crate::model::qwen3_5::{self, Qwen35Config};
use crate::model::t5::{self, T5Config};
use crate::model::wam::{self, WamConfig};

/// Every tensor (name, shape) the checkpoint of component `c` with upstream-format `config` holds.
pub fn component_params(c: Component, config: &Value) -> Result<ParamList> {
    match c {
        Component::Planner => qwen3_5::checkpoint_params(&Qwen35Config::from_json(config, "planner config")?),
        Component::TextEncoder => {
            let cfg: T5Config = parse(config, "text_encoder config")?;
            cfg.validate()?;
            t5::parameter_shapes(&cfg)
        }
        Component::Vae => LtxVae::checkpoint_params(&parse::<LtxVaeConfig>(config, "vae config")?),
        Component::Wam => {
            wam::checkpoint_params(&WamConfig::from_json(config, "wam config")?, &HeadsConfig::from_json(config, "wam config")?)
        }
    }
}

/// What `weights_tool init --preset P` writes: each component's preset config, tokenizer,
/// preprocessor / scheduler config, and its parameter list from `component_params`.
pub fn param_specs(preset: &str) -> Result<Vec<ComponentSpec>> {
    let cfg = preset_configs(preset)?;
    let mut out = vec![];
    for c in Component::ALL {
        let config = cfg.config(c).clone();
        let params = component_params(c, &config).map_err(|e| Error::Weights(format!("preset {preset}, {c}: {e}")))?;
        out.push(ComponentSpec {
            component: c,
            tokenizer: match c {
                Component::Planner => Some(cfg.planner_tokenizer.clone()),
                Component::TextEncoder => Some(cfg.t5_tokenizer.clone()),
                _ => None,
            },
            preprocessor: (c == Component::Planner).then(|| cfg.preprocessor.clone()),
            scheduler: (c == Component::Wam).then(|| cfg.scheduler.clone()),
            config,
            params,
        });
    }
    Ok(out)
}
