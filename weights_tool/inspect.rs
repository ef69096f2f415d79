//! `weights_tool inspect`: what a bundle holds.

use std::collections::BTreeMap;
use std::path::PathBuf;

use sgwam::bundle::{Bundle, Component, LoadOptions, NormStats};
use sgwam::error::Result;
use sgwam::policy::params::component_params;

#[derive(clap::Args)]
pub struct Args {
    dir: PathBuf,
    /// List every tensor (name, dtype, shape, file).
    #[arg(long)]
    tensors: bool,
    /// Also scan for NaN/Inf and check names/shapes against the expected lists.
    #[arg(long)]
    check: bool,
    /// Follow symbolic links that lead out of the bundle directory (refused by default).
    #[arg(long)]
    allow_links_outside: bool,
}

fn human(n: usize) -> String {
    let n = n as f64;
    if n >= 1e9 {
        format!("{:.3} B", n / 1e9)
    } else if n >= 1e6 {
        format!("{:.3} M", n / 1e6)
    } else if n >= 1e3 {
        format!("{:.1} K", n / 1e3)
    } else {
        format!("{n}")
    }
}

fn stats_line(s: &NormStats) -> String {
    format!("{:?}, {} dims{}", s.mode, s.dim(), if s.eps != 0.0 { format!(", eps {}", s.eps) } else { String::new() })
}

/// The group a tensor counts under: the first dotted part, or the first two (without layer
/// indices) under container prefixes.
fn group(name: &str) -> String {
    let parts: Vec<&str> = name.split('.').filter(|p| p.parse::<usize>().is_err()).collect();
    match parts.as_slice() {
        [first, second, ..] if ["model", "encoder", "decoder", "action_expert", "sgwam"].contains(first) => format!("{first}.{second}"),
        [first, ..] => first.to_string(),
        [] => name.to_string(),
    }
}

pub fn run(a: Args) -> Result<()> {
    let expect = |c: Component, cfg: &serde_json::Value| component_params(c, cfg);
    let mut opts = LoadOptions { check_finite: a.check, expected: if a.check { Some(&expect) } else { None }, ..LoadOptions::default() };
    opts.allow_links_outside |= a.allow_links_outside;
    let b = Bundle::load(&a.dir, &opts)?;
    let m = &b.manifest;
    println!("bundle {} (format {}, preset {})", a.dir.display(), m.format_version, m.preset.as_deref().unwrap_or("-"));
    if let Some(c) = &m.created_by {
        println!("created by: {c}");
    }
    println!("cameras: {}", m.cameras.join(", "));
    let s = &b.sampler;
    println!(
        "sampler: mode {}, {} steps, action shift {}, guidance scale {}, seed {}",
        s.mode, s.num_steps, s.action_shift, s.guidance_scale, s.seed
    );
    println!("actions: H = {} × A = {}, state S = {}", b.dims.action_horizon, b.dims.action_dim, b.dims.state_dim);
    println!("normalization: action {}; state {}", stats_line(&m.normalization.action), stats_line(&m.normalization.state));
    println!();
    println!("{:<13} {:>8} {:>14} {:>12}  {:<26} files", "component", "tensors", "parameters", "bytes", "dtypes");
    let mut total = (0usize, 0usize, 0usize);
    for c in Component::ALL {
        let store = b.store(c);
        let mut dtypes: BTreeMap<&str, usize> = BTreeMap::new();
        let (mut n, mut bytes) = (0usize, 0usize);
        for (_, w) in store.iter() {
            *dtypes.entry(w.dtype.name()).or_default() += w.numel();
            n += w.numel();
            bytes += w.nbytes();
        }
        let dt: Vec<String> = dtypes.iter().map(|(d, k)| format!("{d} {:.0}%", 100.0 * *k as f64 / n.max(1) as f64)).collect();
        println!(
            "{:<13} {:>8} {:>14} {:>12}  {:<26} {}",
            c.name(),
            store.len(),
            human(n),
            format!("{:.3} GB", bytes as f64 / 1e9),
            dt.join(", "),
            b.entry(c).weights.join(", ")
        );
        total = (total.0 + store.len(), total.1 + n, total.2 + bytes);
    }
    println!("{:<13} {:>8} {:>14} {:>12}", "total", total.0, human(total.1), format!("{:.3} GB", total.2 as f64 / 1e9));
    for c in Component::ALL {
        let mut groups: BTreeMap<String, (usize, usize)> = BTreeMap::new();
        for (name, w) in b.store(c).iter() {
            let g = groups.entry(group(name)).or_default();
            g.0 += 1;
            g.1 += w.numel();
        }
        println!("\n{c}:");
        for (g, (k, n)) in &groups {
            println!("  {g:<48} {k:>6} tensors {:>12}", human(*n));
        }
        if a.tensors {
            for (name, w) in b.store(c).iter() {
                println!("    {name} {} {:?} ({})", w.dtype.name(), w.shape, w.origin);
            }
        }
    }
    if a.check {
        println!("\ncheck: tensors match the expected lists, no NaN/Inf");
    }
    Ok(())
}
