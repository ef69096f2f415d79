//! Row-band tiling against the device's storage-binding limit.
//!
//! No buffer a kernel binds may exceed `max_storage_buffer_binding_size`
//! (lavapipe: 128 MiB; queried, never assumed). The VAE has no global
//! statistics (its norms are per pixel), so splitting the image into bands of
//! latent rows and giving each convolution its neighbours' halo rows computes
//! exactly the untiled result (see `blocks.rs`). The planner builds the graph
//! with 1, 2, … bands until its largest value fits the limit.

use crate::bail;
use crate::error::Result;
use crate::graph::{Graph, Op};

/// Environment override of the per-buffer limit (bytes), for experiments and tests:
/// the effective limit is the smallest of this, the caller's and the device's.
pub const LIMIT_ENV: &str = "SGWAM_VAE_MAX_BINDING";

/// How a VAE graph is split: latent rows per band (top to bottom).
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct BandPlan {
    pub latent_rows: Vec<usize>,
    /// The per-buffer limit planned against (bytes).
    pub limit: u64,
    /// The largest activation of the planned graph (bytes).
    pub max_value_bytes: u64,
    /// Its node name.
    pub max_value: String,
}

impl BandPlan {
    pub fn bands(&self) -> usize {
        self.latent_rows.len()
    }
    /// Rows per band at `ratio` rows per latent row.
    pub fn rows_at(&self, ratio: usize) -> Vec<usize> {
        self.latent_rows.iter().map(|r| r * ratio).collect()
    }
}

/// `rows` split into `n` bands as evenly as possible (larger bands first).
pub fn split_even(rows: usize, n: usize) -> Vec<usize> {
    let n = n.clamp(1, rows.max(1));
    (0..n).map(|i| rows / n + (i < rows % n) as usize).collect()
}

/// The effective limit: min(device, caller, `SGWAM_VAE_MAX_BINDING`).
pub fn effective_limit(device: Option<u64>, caller: Option<u64>) -> Result<u64> {
    let env = match std::env::var(LIMIT_ENV) {
        Ok(v) if !v.is_empty() => {
            Some(v.trim().parse::<u64>().map_err(|e| crate::Error::Input(format!("{LIMIT_ENV}={v:?} is not a byte count: {e}")))?)
        }
        _ => None,
    };
    Ok([device, caller, env].into_iter().flatten().min().unwrap_or(u64::MAX))
}

/// The largest computed value or input of `g` (bytes, as the memory plan sizes slots).
pub fn largest_value(g: &Graph) -> (u64, String) {
    let mut best = (0u64, String::new());
    for n in &g.nodes {
        if matches!(n.op, Op::Weight { .. } | Op::Constant { .. }) {
            continue;
        }
        let bytes = (n.shape.iter().product::<usize>().max(1) * 4).next_multiple_of(16) as u64;
        if bytes > best.0 {
            best = (bytes, n.name.clone());
        }
    }
    best
}

/// Finds the fewest bands of `latent_rows` rows for which the graph `build(rows per band)`
/// keeps every value within `limit` bytes; returns the plan and that graph.
pub fn plan(latent_rows: usize, limit: u64, mut build: impl FnMut(&[usize]) -> Result<Graph>) -> Result<(BandPlan, Graph)> {
    if latent_rows == 0 {
        bail!(Shape, "a VAE input with no latent rows");
    }
    let mut n = 1;
    loop {
        let rows = split_even(latent_rows, n);
        let g = build(&rows)?;
        let (bytes, name) = largest_value(&g);
        if bytes <= limit {
            return Ok((BandPlan { latent_rows: rows, limit, max_value_bytes: bytes, max_value: name }, g));
        }
        if n >= latent_rows {
            bail!(
                Device,
                "{name}: {bytes} bytes even with one latent row per band ({n} bands) exceed the storage binding limit of {limit} bytes"
            );
        }
        // Values shrink about linearly with the band height; never retry a smaller count.
        let guess = ((n as u128 * bytes as u128).div_ceil(limit.max(1) as u128)) as usize;
        n = guess.clamp(n + 1, latent_rows);
    }
}
