//! `weights_tool init`: random-init bundles.

use std::path::PathBuf;

use sgwam::bundle::init::{write_random_bundle, InitOptions};
use sgwam::bundle::presets::ComponentSpec;
use sgwam::bundle::writer::{check_out_against_inputs, Staging};
use sgwam::bundle::{Bundle, Component, LoadOptions};
use sgwam::error::{Error, Result};
use sgwam::policy::params::{component_params, param_specs};
use sgwam::tensor::DType;

#[derive(clap::Args)]
pub struct Args {
    /// tiny, small or sgwam-2b (SPEC §9).
    #[arg(long, required_unless_present = "spec")]
    preset: Option<String>,
    /// A JSON spec file instead of a preset: {"preset": name, "components": {"planner": {"config": {…},
    /// "params": [["name", [shape…]], …] (omit "params" to derive them from the config),
    /// "tokenizer": {…}, "preprocessor": {…}, "scheduler": {…}}, …}}.
    #[arg(long, conflicts_with = "preset")]
    spec: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long)]
    out: PathBuf,
    /// Storage dtype: bf16, f16 or f32 (A_log and the DeltaNet norm stay f32).
    #[arg(long, default_value = "bf16")]
    dtype: String,
    /// Largest safetensors shard, in GB (10⁹ bytes).
    #[arg(long, default_value_t = 5.0)]
    shard_size_gb: f64,
    /// Generator threads (default: available cores, at most 8). Values do not depend on it.
    #[arg(long)]
    threads: Option<usize>,
    /// Camera view names, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "image,wrist_image")]
    cameras: Vec<String>,
    /// Replace an existing bundle at --out (only a directory holding sgwam.json; the old
    /// bundle is removed only after the new one is complete and valid).
    #[arg(long)]
    force: bool,
    /// Skip checking the tensors against the model's expected lists (names and shapes), for
    /// spec files with hand-made "params"; every other check still runs. `sgwam run` refuses
    /// such a bundle.
    #[arg(long)]
    no_validate: bool,
}

pub fn parse_dtype(s: &str) -> Result<DType> {
    match s {
        "bf16" => Ok(DType::BF16),
        "f16" => Ok(DType::F16),
        "f32" => Ok(DType::F32),
        other => Err(Error::Input(format!("--dtype {other:?}: want bf16, f16 or f32"))),
    }
}

/// Reads a spec file (see `Args::spec`).
fn read_spec(path: &std::path::Path) -> Result<(String, Vec<ComponentSpec>)> {
    let v = sgwam::model::config::read_json(path)?;
    let p = path.display();
    let preset = v.get("preset").and_then(|x| x.as_str()).unwrap_or("custom").to_string();
    let comps = v.get("components").and_then(|c| c.as_object()).ok_or_else(|| Error::Input(format!("{p}: no \"components\" object")))?;
    let mut out = vec![];
    for (name, c) in comps {
        let component = Component::parse(name).ok_or_else(|| Error::Input(format!("{p}: unknown component {name:?}")))?;
        let config = c.get("config").cloned().ok_or_else(|| Error::Input(format!("{p}: components.{name}.config is missing")))?;
        let params = match c.get("params") {
            None => component_params(component, &config)?,
            Some(list) => {
                let arr = list.as_array().ok_or_else(|| Error::Input(format!("{p}: components.{name}.params must be a list")))?;
                let mut ps = vec![];
                for (i, e) in arr.iter().enumerate() {
                    let bad = || Error::Input(format!("{p}: components.{name}.params[{i}] must be [\"name\", [dims…]]"));
                    let pair = e.as_array().filter(|a| a.len() == 2).ok_or_else(bad)?;
                    let n = pair[0].as_str().ok_or_else(bad)?.to_string();
                    let shape = pair[1]
                        .as_array()
                        .and_then(|a| a.iter().map(|d| d.as_u64().map(|d| d as usize)).collect::<Option<Vec<_>>>())
                        .ok_or_else(bad)?;
                    ps.push((n, shape));
                }
                ps
            }
        };
        out.push(ComponentSpec {
            component,
            config,
            params,
            tokenizer: c.get("tokenizer").cloned(),
            preprocessor: c.get("preprocessor").cloned(),
            scheduler: c.get("scheduler").cloned(),
        });
    }
    Ok((preset, out))
}

pub fn run(a: Args) -> Result<()> {
    let inputs: Vec<(&str, &std::path::Path)> = a.spec.iter().map(|p| ("--spec", p.as_path())).collect();
    check_out_against_inputs(&a.out, &inputs)?;
    let (preset, specs) = match (&a.preset, &a.spec) {
        (Some(p), _) => (p.clone(), param_specs(p)?),
        (None, Some(s)) => read_spec(s)?,
        (None, None) => return Err(Error::Input("pass --preset or --spec".into())),
    };
    if a.shard_size_gb.is_nan() || a.shard_size_gb <= 0.0 {
        return Err(Error::Input("--shard-size-gb must be > 0".into()));
    }
    let mut opts = InitOptions {
        seed: a.seed,
        dtype: parse_dtype(&a.dtype)?,
        shard_bytes: (a.shard_size_gb * 1e9) as u64,
        cameras: a.cameras.clone(),
        preset: preset.clone(),
        created_by: format!("weights_tool init --preset {preset} --seed {} --dtype {}", a.seed, a.dtype),
        // the staging directory is new and empty
        force: false,
        ..InitOptions::default()
    };
    if let Some(t) = a.threads {
        opts.threads = t.max(1);
    }
    let t0 = std::time::Instant::now();
    let staging = Staging::begin(&a.out, a.force, &inputs)?;
    let m = write_random_bundle(staging.path(), &specs, &opts)?;
    // refuse what `sgwam run` would refuse: the same checks as Policy::load's bundle load
    let expect = |c: Component, cfg: &serde_json::Value| component_params(c, cfg);
    let lo = LoadOptions { check_finite: true, expected: if a.no_validate { None } else { Some(&expect) }, ..LoadOptions::default() };
    if let Err(e) = Bundle::load(staging.path(), &lo) {
        return Err(Error::Input(format!("the bundle for {} would not load, so nothing was written:\n{e}", a.out.display())));
    }
    staging.commit()?;
    let params: usize = specs.iter().flat_map(|s| s.params.iter().map(|(_, sh)| sh.iter().product::<usize>())).sum();
    eprintln!(
        "wrote {} ({} components, {:.3} M parameters, {} files) in {:.1}s",
        a.out.display(),
        m.components.len(),
        params as f64 / 1e6,
        m.components.values().map(|c| c.weights.len()).sum::<usize>(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
