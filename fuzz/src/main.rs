//! sgwam's fuzz driver, on stable Rust: mutates the committed seeds of each target
//! (fuzz/corpus/<target>/) for a fixed time budget and fails on any panic or on an input that
//! takes longer than `--slow-ms` (a hang in the making). No coverage feedback: the mutators
//! know the formats' weak spots instead (lengths, offsets, shapes and numbers in JSON, cut
//! and spliced files). Findings are written to fuzz/findings/<target>-<hash>.bin.
//!
//! It is the engine's `fuzz` test target (`harness = false`), so it shares the test build:
//!
//! ```text
//! cargo test --test fuzz                                  every target for SGWAM_FUZZ_SECONDS (6) each,
//!                                                         mutation seed SGWAM_FUZZ_SEED (0): part of `cargo test`
//! cargo test --test fuzz -- <target|all> [--seconds N] [--seed N] [--slow-ms N]
//! cargo test --test fuzz -- <target> --replay FILE
//! cargo test --test fuzz -- --list | --write-seeds
//! ```

mod mutate;
mod seeds;
mod targets;

use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use targets::{Scratch, Target, TARGETS};

/// `fuzz/` of the engine's checkout (corpus, findings).
fn fuzz_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz")
}

fn seeds(t: &Target, scratch: &Scratch) -> Vec<Vec<u8>> {
    let dir = fuzz_dir().join("corpus").join(t.name);
    let mut out: Vec<Vec<u8>> = match std::fs::read_dir(&dir) {
        Ok(rd) => {
            let mut paths: Vec<PathBuf> = rd.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_file()).collect();
            paths.sort();
            paths.iter().map(|p| std::fs::read(p).expect("seed")).collect()
        }
        Err(_) => vec![],
    };
    if t.name == "manifest" {
        out.push(scratch.manifest());
    }
    if t.name == "serve_message" {
        out.push(targets::serve_message_seed());
    }
    out
}

/// One input under `catch_unwind`: its run time, or the panic message.
fn run_one(t: &Target, s: &Scratch, data: &[u8]) -> Result<Duration, String> {
    let t0 = Instant::now();
    match std::panic::catch_unwind(AssertUnwindSafe(|| (t.run)(s, data))) {
        Ok(()) => Ok(t0.elapsed()),
        Err(p) => Err(p.downcast_ref::<String>().cloned().or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string())).unwrap_or_default()),
    }
}

fn save_finding(t: &Target, data: &[u8], why: &str) -> PathBuf {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    data.hash(&mut h);
    let dir = fuzz_dir().join("findings");
    std::fs::create_dir_all(&dir).expect("findings directory");
    let p = dir.join(format!("{}-{:016x}.bin", t.name, h.finish()));
    std::fs::write(&p, data).expect("finding");
    std::fs::write(p.with_extension("txt"), why).expect("finding note");
    p
}

struct Stats {
    runs: u64,
    findings: usize,
    slowest: (Duration, usize),
}

fn fuzz(t: &Target, s: &Scratch, budget: Duration, seed: u64, slow: Duration) -> Stats {
    let corpus = seeds(t, s);
    assert!(!corpus.is_empty(), "{}: no seeds in fuzz/corpus/{}", t.name, t.name);
    let mut rng = sgwam::tensor::Rng::new(seed);
    let mut st = Stats { runs: 0, findings: 0, slowest: (Duration::ZERO, 0) };
    let t0 = Instant::now();
    let mut i = 0usize;
    while t0.elapsed() < budget {
        // the seeds as they are first, then mutants
        let input = if i < corpus.len() { corpus[i].clone() } else { mutate::mutant(&corpus, &mut rng) };
        i += 1;
        match run_one(t, s, &input) {
            Ok(d) => {
                st.runs += 1;
                if d > st.slowest.0 {
                    st.slowest = (d, input.len());
                }
                if d > slow {
                    let p = save_finding(t, &input, &format!("took {d:?} (> {slow:?})"));
                    eprintln!("{}: SLOW input ({d:?}) saved to {}", t.name, p.display());
                    st.findings += 1;
                }
            }
            Err(msg) => {
                st.runs += 1;
                let p = save_finding(t, &input, &format!("panic: {msg}"));
                eprintln!("{}: PANIC {msg:?}; input saved to {}", t.name, p.display());
                st.findings += 1;
            }
        }
    }
    st
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let flag = |name: &str| args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned();
    if args.first().map(String::as_str) == Some("--write-seeds") {
        seeds::write_all(&fuzz_dir().join("corpus"));
        let s = Scratch::new();
        std::fs::write(fuzz_dir().join("corpus/manifest/tiny.json"), s.manifest()).expect("manifest seed");
        return;
    }
    if args.first().map(String::as_str) == Some("--list") {
        for t in TARGETS {
            println!("{}", t.name);
        }
        return;
    }
    // Decoding is bounded by these limits; a smaller pixel limit keeps the runs fast (the
    // limit itself is what the target checks, not its default value).
    if std::env::var_os("SGWAM_MAX_IMAGE_PIXELS").is_none() {
        std::env::set_var("SGWAM_MAX_IMAGE_PIXELS", "1048576");
    }
    // Plain `cargo test` passes no arguments: every target, briefly.
    let which = args.first().cloned().unwrap_or_else(|| "all".into());
    let selected: Vec<&Target> = TARGETS.iter().filter(|t| which == "all" || t.name == which).collect();
    if selected.is_empty() {
        // `cargo test -- <filter>` hands its filter to every test binary: a filter that names
        // no fuzz target selects nothing here, as it would in a libtest binary.
        println!(
            "fuzz: {which:?} names no target (known: all, {}); nothing fuzzed",
            TARGETS.iter().map(|t| t.name).collect::<Vec<_>>().join(", ")
        );
        return;
    }
    let scratch = Scratch::new();
    if let Some(file) = flag("--replay") {
        let data = std::fs::read(&file).expect("replay file");
        for t in &selected {
            match run_one(t, &scratch, &data) {
                Ok(d) => println!("{}: ok in {d:?}", t.name),
                Err(m) => {
                    println!("{}: PANIC {m}", t.name);
                    std::process::exit(1);
                }
            }
        }
        return;
    }
    // Panics are findings, reported once each by the loop, not printed by the hook (a replay
    // keeps the default hook: it prints where the panic happened).
    std::panic::set_hook(Box::new(|_| {}));
    let env = |k: &str| std::env::var(k).ok();
    let secs: f64 = flag("--seconds").or_else(|| env("SGWAM_FUZZ_SECONDS")).map(|s| s.parse().expect("--seconds N")).unwrap_or(6.0);
    let seed: u64 = flag("--seed").or_else(|| env("SGWAM_FUZZ_SEED")).map(|s| s.parse().expect("--seed N")).unwrap_or(0);
    let slow = Duration::from_millis(flag("--slow-ms").map(|s| s.parse().expect("--slow-ms N")).unwrap_or(2000));
    let mut total = 0;
    for t in selected {
        let st = fuzz(t, &scratch, Duration::from_secs_f64(secs), seed, slow);
        println!(
            "{:<20} {:>8} runs in {secs:.0} s ({:.0}/s), slowest {:.1} ms ({} bytes), findings {}",
            t.name,
            st.runs,
            st.runs as f64 / secs.max(1e-9),
            st.slowest.0.as_secs_f64() * 1e3,
            st.slowest.1,
            st.findings
        );
        total += st.findings;
    }
    if total > 0 {
        eprintln!("{total} finding(s) in fuzz/findings/");
        std::process::exit(1);
    }
}
