//! A small byte-count progress bar on stderr for long weight writes (no extra crate).
//!
//! On a terminal it redraws one line at most 10 times a second:
//! `convert [##########..........]  50%  1.20/2.40 GiB  310 MiB/s  ETA 4s  planner`;
//! otherwise (logs, CI) it prints a line at every 10 %. `Progress::hidden()` prints nothing.

use std::io::{IsTerminal, Write};
use std::time::{Duration, Instant};

pub struct Progress {
    label: String,
    total: u64,
    done: u64,
    message: String,
    start: Instant,
    last_draw: Option<Instant>,
    last_decile: u64,
    tty: bool,
    enabled: bool,
    finished: bool,
}

fn gib(b: u64) -> String {
    let b = b as f64;
    if b >= (1u64 << 30) as f64 {
        format!("{:.2} GiB", b / (1u64 << 30) as f64)
    } else {
        format!("{:.1} MiB", b / (1u64 << 20) as f64)
    }
}

impl Progress {
    /// A bar for `total` bytes; drawn only when `total >= min_bytes` (small jobs stay quiet).
    pub fn new(label: &str, total: u64, min_bytes: u64) -> Self {
        Progress {
            label: label.to_string(),
            total,
            done: 0,
            message: String::new(),
            start: Instant::now(),
            last_draw: None,
            last_decile: 0,
            tty: std::io::stderr().is_terminal(),
            enabled: total >= min_bytes && total > 0,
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
    }

    pub fn inc(&mut self, bytes: u64) {
        self.done += bytes;
        if !self.enabled {
            return;
        }
        if self.tty {
            let now = Instant::now();
            if self.last_draw.is_none_or(|t| now - t >= Duration::from_millis(100)) {
                self.last_draw = Some(now);
                self.draw(false);
            }
        } else {
            let decile = (self.done * 10).checked_div(self.total).unwrap_or(10);
            if decile > self.last_decile {
                self.last_decile = decile;
                self.draw(false);
            }
        }
    }

    fn draw(&self, last: bool) {
        let frac = if self.total == 0 { 1.0 } else { (self.done as f64 / self.total as f64).min(1.0) };
        let secs = self.start.elapsed().as_secs_f64().max(1e-9);
        let rate = self.done as f64 / secs;
        let eta = if rate > 0.0 { (self.total.saturating_sub(self.done)) as f64 / rate } else { 0.0 };
        let width = 24;
        let filled = (frac * width as f64).round() as usize;
        let bar: String = "#".repeat(filled) + &".".repeat(width - filled);
        let line = format!(
            "{} [{bar}] {:3.0}%  {}/{}  {}/s  {}  {}",
            self.label,
            frac * 100.0,
            gib(self.done),
            gib(self.total),
            gib(rate as u64),
            if last { format!("{:.1}s", secs) } else { format!("ETA {:.0}s", eta) },
            self.message
        );
        let mut e = std::io::stderr().lock();
        if self.tty {
            let _ = write!(e, "\r\x1b[2K{line}");
            if last {
                let _ = writeln!(e);
            }
        } else {
            let _ = writeln!(e, "{line}");
        }
        let _ = e.flush();
    }

    /// Draws the final state (and ends the line on a terminal).
    pub fn finish(&mut self) {
        if self.enabled && !self.finished {
            self.finished = true;
            self.draw(true);
        }
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        if self.enabled && self.tty && !self.finished {
            let _ = writeln!(std::io::stderr());
        }
    }
}
