//! What `sgwam run`, `graph` and `serve` use when the user gives no bundle or image: a
//! random-init `tiny` bundle written once under the user's cache directory, and a synthetic
//! table-top test frame per view.

use std::path::PathBuf;

use crate::error::Result;
use crate::rgb_image::RgbImage;

/// Bumped whenever what `weights_tool init` writes for a preset changes, so that the cached
/// built-in and bench bundles of an older sgwam are written anew instead of silently used
/// (2: the manifest's `vae_frame`, without which tiny would encode 256 × 256 frames).
pub const CACHED_BUNDLE_REVISION: u32 = 2;

/// The built-in tiny bundle, written once (random init, seed 0) under the user's cache dir.
pub fn tiny_bundle() -> Result<PathBuf> {
    let base = std::env::var_os("XDG_CACHE_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
        .unwrap_or_else(std::env::temp_dir);
    let dir = base.join("sgwam").join(format!("builtin-tiny-v{}-r{CACHED_BUNDLE_REVISION}", env!("CARGO_PKG_VERSION")));
    if dir.join(crate::bundle::manifest::MANIFEST_FILE).is_file() {
        return Ok(dir);
    }
    eprintln!("sgwam: writing the built-in tiny bundle (random init, seed 0) to {}", dir.display());
    let specs = crate::policy::params::param_specs("tiny")?;
    let opts = crate::bundle::init::InitOptions {
        preset: "tiny".into(),
        created_by: "sgwam run (built-in tiny bundle)".into(),
        force: true,
        ..Default::default()
    };
    crate::bundle::init::write_random_bundle(&dir, &specs, &opts)?;
    Ok(dir)
}

/// A built-in 96×128 test frame: a table-top gradient with two coloured blocks.
pub fn test_image(view: usize) -> RgbImage {
    let (h, w) = (96usize, 128usize);
    let mut d = Vec::with_capacity(h * w * 3);
    for y in 0..h {
        for x in 0..w {
            let (mut r, mut g, mut b) = (90 + (y * 80 / h) as u8, 70 + (x * 60 / w) as u8, 50u8);
            if (20..44).contains(&y) && (30 + 10 * view..54 + 10 * view).contains(&x) {
                (r, g, b) = (200, 30, 30);
            }
            if (60..84).contains(&y) && (80..110).contains(&x) {
                (r, g, b) = (30, 60, 190);
            }
            d.extend_from_slice(&[r, g, b]);
        }
    }
    RgbImage::new(h, w, d).expect("sizes match")
}
