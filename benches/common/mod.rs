//! Pieces the full-size benches share (included with `mod common;`; not a bench target).

use std::time::Instant;

use sgwam::backend::wgpu::WgpuBackend;
use sgwam::backend::Backend;

/// `run` timed `$var` times (default 2) after the first run; returns the number of runs and the
/// median in seconds (`first_s` when asked for none).
pub fn median_warm_runs(var: &str, first_s: f64, mut run: impl FnMut()) -> (usize, f64) {
    let runs: usize = std::env::var(var).ok().and_then(|v| v.parse().ok()).unwrap_or(2);
    let mut times: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            run();
            t.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    (runs, times.get(times.len() / 2).copied().unwrap_or(first_s))
}

/// One more `run` with each dispatch timed alone (adapters with timestamps), under `section`:
/// the per-kernel table of `format_profile`, or None where `gpu` cannot time dispatches.
pub fn profiled_run(gpu: &WgpuBackend, section: &str, run: impl FnOnce()) -> Option<String> {
    let profile = sgwam::backend::KernelProfile::default();
    if !gpu.profile_kernels(Some(profile.clone())) {
        return None;
    }
    profile.set_section(section);
    run();
    gpu.profile_kernels(None);
    Some(sgwam::backend::profile::format_profile(&profile.take(), 1))
}
