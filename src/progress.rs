//! A byte-count progress bar on stderr for long weight reads and writes.
//!
//! On a terminal it is an `indicatif` bar (rate-limited redraws, ETA, the current tensor or
//! component as its message): `convert [#####.....]  50%  1.20 GiB/2.40 GiB  310 MiB/s  ETA 4s
//! planner`. Elsewhere (logs, CI) indicatif draws nothing, so a plain line is printed at every
//! 10 %. Jobs under `min_bytes` stay quiet; `Progress::hidden()` prints nothing.

use std::io::{IsTerminal, Write};
use std::time::Instant;

use indicatif::{HumanBytes, ProgressBar, ProgressDrawTarget, ProgressStyle};

pub struct Progress {
    label: String,
    total: u64,
    done: u64,
    message: String,
    start: Instant,
    /// The terminal bar; None when stderr is not a terminal or the bar is disabled.
    bar: Option<ProgressBar>,
    last_decile: u64,
    enabled: bool,
    finished: bool,
}

impl Progress {
    /// A bar for `total` bytes; drawn only when `total >= min_bytes` (small jobs stay quiet).
    pub fn new(label: &str, total: u64, min_bytes: u64) -> Self {
        let enabled = total >= min_bytes && total > 0;
        let bar = (enabled && std::io::stderr().is_terminal()).then(|| {
            let b = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
            let style =
                ProgressStyle::with_template("{prefix} [{bar:24}] {percent:>3}%  {bytes}/{total_bytes}  {bytes_per_sec}  ETA {eta}  {msg}")
                    .unwrap_or_else(|_| ProgressStyle::default_bar())
                    .progress_chars("#>.");
            b.set_style(style);
            b.set_prefix(label.to_string());
            b
        });
        Progress {
            label: label.to_string(),
            total,
            done: 0,
            message: String::new(),
            start: Instant::now(),
            bar,
            last_decile: 0,
            enabled,
            finished: false,
        }
    }

    pub fn hidden() -> Self {
        let mut p = Self::new("", 0, 1);
        p.enabled = false;
        p
    }

    pub fn is_enabled(&self) -> bool {
        self.enabled
    }

    pub fn done(&self) -> u64 {
        self.done
    }

    /// Text shown after the numbers (e.g. the tensor or component being written).
    pub fn set_message(&mut self, m: &str) {
        self.message = m.to_string();
        if let Some(b) = &self.bar {
            b.set_message(m.to_string());
        }
    }

    pub fn inc(&mut self, bytes: u64) {
        self.done += bytes;
        if !self.enabled {
            return;
        }
        match &self.bar {
            Some(b) => b.set_position(self.done),
            None => {
                let decile = (self.done * 10).checked_div(self.total).unwrap_or(10);
                if decile > self.last_decile {
                    self.last_decile = decile;
                    self.log_line(false);
                }
            }
        }
    }

    /// The plain line printed where stderr is not a terminal.
    fn log_line(&self, last: bool) {
        let frac = (self.done as f64 / self.total.max(1) as f64).min(1.0);
        let secs = self.start.elapsed().as_secs_f64().max(1e-9);
        let rate = self.done as f64 / secs;
        let tail = if last {
            format!("{secs:.1}s")
        } else {
            let eta = if rate > 0.0 { self.total.saturating_sub(self.done) as f64 / rate } else { 0.0 };
            format!("ETA {eta:.0}s")
        };
        let line = format!(
            "{} {:3.0}%  {}/{}  {}/s  {tail}  {}",
            self.label,
            frac * 100.0,
            HumanBytes(self.done),
            HumanBytes(self.total),
            HumanBytes(rate as u64),
            self.message
        );
        let mut e = std::io::stderr().lock();
        let _ = writeln!(e, "{line}");
        let _ = e.flush();
    }

    /// Draws the final state (and ends the line on a terminal).
    pub fn finish(&mut self) {
        if self.enabled && !self.finished {
            self.finished = true;
            match &self.bar {
                Some(b) => b.finish(),
                None => self.log_line(true),
            }
        }
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        if let Some(b) = &self.bar {
            if !self.finished {
                b.abandon();
            }
        }
    }
}
