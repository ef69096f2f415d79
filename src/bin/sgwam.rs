//! The sgwam command line.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use sgwam::backend::cpu::CpuBackend;
use sgwam::backend::{Backend, BackendChoice};

#[derive(Parser)]
#[command(name = "sgwam", version, about = "SG-WAM inference engine: a world-action model for robot manipulation on wgpu")]
struct Cli {
    /// GPU adapter by index or name substring (see `sgwam devices`); also SGWAM_DEVICE.
    #[arg(long, global = true)]
    device: Option<String>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(clap::Args)]
struct RunArgs {
    /// Bundle directory (see docs/bundle.md); default: the built-in tiny bundle.
    #[arg(long)]
    bundle: Option<PathBuf>,
    /// A camera frame, VIEW=PATH (PNG/JPEG), once per view; default: a built-in test image.
    #[arg(long = "image")]
    images: Vec<String>,
    /// Robot state, comma- or space-separated (raw units); default: zeros.
    #[arg(long)]
    state: Option<String>,
    #[arg(long, default_value = "put the red block in the bowl")]
    instruction: String,
    /// auto (wgpu if an adapter opens, else cpu), wgpu or cpu.
    #[arg(long, default_value = "auto")]
    backend: BackendChoice,
    /// fast (video once at t = 0, cached K/V, then the action steps) or joint (video and actions
    /// denoised together); default: the bundle's (joint if --save-video is given).
    #[arg(long)]
    mode: Option<String>,
    /// Denoising steps (default: the bundle's).
    #[arg(long)]
    steps: Option<usize>,
    /// CFG scale on the semantic guidance (1 = no unguided pass).
    #[arg(long)]
    cfg: Option<f32>,
    #[arg(long)]
    seed: Option<u64>,
    /// Write the chunk as JSON here (and the actions as .npy beside it).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write each keyframe's F_tg / F_spa as PCA-to-RGB PNGs into this folder.
    #[arg(long)]
    save_foresight: Option<PathBuf>,
    /// joint mode: write the decoded future frames (PNGs) and an animated GIF per view here.
    #[arg(long)]
    save_video: Option<PathBuf>,
    /// Text encoder residency: auto (evict T5 after each new instruction where the device
    /// shares host memory and the bundle's weights exceed half of it), keep or evict.
    #[arg(long, default_value = "auto")]
    text_encoder: sgwam::policy::TextEncoderResidency,
}

#[derive(clap::Args)]
struct ServeArgs {
    /// Bundle directory (see docs/bundle.md); default: the built-in tiny bundle.
    #[arg(long)]
    bundle: Option<PathBuf>,
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// 0 picks a free port (the ready line names it).
    #[arg(long, default_value_t = 8000)]
    port: u16,
    /// auto (wgpu if an adapter opens, else cpu), wgpu or cpu.
    #[arg(long, default_value = "auto")]
    backend: BackendChoice,
    /// fast or joint (default: the bundle's).
    #[arg(long)]
    mode: Option<String>,
    /// Denoising steps (default: the bundle's).
    #[arg(long)]
    steps: Option<usize>,
    /// CFG scale on the semantic guidance (1 = no unguided pass).
    #[arg(long)]
    cfg: Option<f32>,
    /// HxW every image is resized to; the graphs for it are compiled before the port opens.
    #[arg(long, default_value = "224x224")]
    image_size: String,
    /// Largest request accepted (a larger one gets a text error and a 1009 close).
    #[arg(long, default_value_t = sgwam::serve::DEFAULT_MAX_MESSAGE_BYTES)]
    max_message_bytes: usize,
    /// Observation key override TARGET=KEY, TARGET one of image.CAMERA, state, prompt, ignore
    /// (repeatable; docs/serve.md).
    #[arg(long = "key")]
    keys: Vec<String>,
}

#[derive(Subcommand)]
enum Cmd {
    /// One control step: images + state + instruction → an action chunk (H × A).
    /// Without --bundle, a built-in random-init tiny bundle and a built-in test image.
    Run(RunArgs),
    /// Serve the policy over openpi's WebSocket protocol (openpi-client's WebsocketClientPolicy),
    /// with GET /healthz on the same port, until SIGINT/SIGTERM (docs/serve.md).
    Serve(ServeArgs),
    /// Print the graphs a control step runs (planner, and the world-action model's graphs of the
    /// chosen mode), built for the built-in test images: op counts, or every node with its shape,
    /// dtype and inputs as JSON (one object per line: {"name", "graph"}).
    Graph {
        #[arg(long)]
        bundle: Option<PathBuf>,
        /// fast or joint (default: the bundle's).
        #[arg(long)]
        mode: Option<String>,
        /// CFG scale the graphs are built for (≠ 1 adds the batched unguided branch).
        #[arg(long)]
        cfg: Option<f32>,
        #[arg(long)]
        json: bool,
    },
    /// Load a bundle, warm up, run N inferences on the built-in test images: per-stage latency
    /// (median, p90, device time where timestamps exist), device work per chunk and per step,
    /// weight and activation memory, pipeline compile time.
    Bench {
        /// Bundle directory (default: --preset).
        #[arg(long, conflicts_with = "preset")]
        bundle: Option<PathBuf>,
        /// A random-init preset bundle, written once under the user's cache directory.
        #[arg(long, default_value = "tiny")]
        preset: String,
        /// fast or joint (default: the bundle's).
        #[arg(long)]
        mode: Option<String>,
        #[arg(long)]
        steps: Option<usize>,
        #[arg(long)]
        cfg: Option<f32>,
        /// Timed inferences after the warm-up.
        #[arg(long, default_value_t = 10)]
        iters: usize,
        /// Where the denoising loop runs: device (default on wgpu) or host.
        #[arg(long = "loop")]
        sampler_loop: Option<String>,
        /// auto, wgpu or cpu.
        #[arg(long, default_value = "auto")]
        backend: BackendChoice,
        /// Also time the CPU reference on the same bundle and observation (same process), one call
        /// right after each timed call; its ratios are medians over those back-to-back pairs.
        #[arg(long)]
        vs_cpu: bool,
        /// After the timed calls, run them again with every dispatch timed on its own (adapters
        /// with timestamp queries) and print device time per stage, op and kernel.
        #[arg(long)]
        profile: bool,
        /// One JSON object on stdout instead of the table.
        #[arg(long)]
        json: bool,
    },
    /// Summarize a bundle: components, parameter counts, dtypes, bytes on disk, views, sampler.
    Info {
        dir: PathBuf,
        /// Also load it on a backend and run one inference on the built-in test images, then
        /// print per component the bytes on disk, on the device and the peak activation bytes,
        /// and the process's peak RSS (for sgwam-2b on a CPU adapter this takes minutes).
        #[arg(long)]
        memory: bool,
        /// The backend `--memory` loads on.
        #[arg(long, default_value = "wgpu")]
        backend: BackendChoice,
    },
    /// List GPU adapters with backend, type, features, key limits and chosen kernel variants.
    Devices,
    /// Run one component on a golden file's inputs and print each output's error.
    Verify {
        #[arg(long)]
        component: String,
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long)]
        golden: PathBuf,
        /// wgpu (default: what is verified is the product), cpu or auto.
        #[arg(long, default_value = "wgpu")]
        backend: BackendChoice,
        /// Max-norm relative tolerance (default: cpu 1e-4, wgpu 1e-3).
        #[arg(long)]
        tol: Option<f64>,
    },
}

/// The backend `choice` names, saying so on stderr when `auto` falls back to the CPU reference.
fn backend(choice: BackendChoice, device: Option<&str>) -> sgwam::Result<Box<dyn Backend>> {
    let opened = sgwam::backend::open(choice, device)?;
    if let Some(why) = &opened.fallback {
        eprintln!("sgwam: {why}");
    }
    Ok(opened.backend)
}

fn devices() -> sgwam::Result<()> {
    let list = sgwam::backend::wgpu::device::list_adapters();
    if list.is_empty() {
        println!("no GPU adapters found (on CPU-only Linux: apt-get install -y mesa-vulkan-drivers libvulkan1)");
        return Ok(());
    }
    for a in &list {
        println!("[{}] {} ({}, {:?})", a.index, a.name, a.backend, a.device_type);
        println!("    driver: {}", a.driver.trim());
        println!("    features: {}", if a.features.is_empty() { "none".to_string() } else { a.features.join(", ") });
        println!(
            "    limits: max storage binding {} MiB, max buffer {} MiB, workgroup {} invocations / {} KiB shared, {} groups per dim",
            a.max_storage_binding >> 20,
            a.max_buffer >> 20,
            a.max_workgroup_invocations,
            a.max_workgroup_storage >> 10,
            a.max_workgroups_per_dim
        );
        println!("    subgroup size: {}..{}", a.subgroup_size.0, a.subgroup_size.1);
        let feats = if a.features.contains(&"SUBGROUP") { wgpu::Features::SUBGROUP } else { wgpu::Features::empty() }
            | if a.features.contains(&"SHADER_F16") { wgpu::Features::SHADER_F16 } else { wgpu::Features::empty() };
        println!("    kernel variants: {}", sgwam::backend::wgpu::Variants::choose(a, feats).describe());
    }
    Ok(())
}

fn parse_state(s: &str) -> sgwam::Result<Vec<f32>> {
    s.split(|c: char| c == ',' || c.is_whitespace())
        .filter(|t| !t.is_empty())
        .map(|t| t.parse::<f32>().map_err(|e| sgwam::Error::Input(format!("--state: {t:?} is not a number: {e}"))))
        .collect()
}

fn run(device: Option<&str>, args: RunArgs) -> sgwam::Result<()> {
    let RunArgs {
        bundle,
        images,
        state,
        instruction,
        backend: backend_kind,
        mode,
        steps,
        cfg,
        seed,
        out,
        save_foresight,
        save_video,
        text_encoder,
    } = args;
    let mode = match (mode.as_deref(), &save_video) {
        (Some(m), _) => Some(m.parse::<sgwam::sampler::Mode>()?),
        (None, Some(_)) => Some(sgwam::sampler::Mode::Joint),
        (None, None) => None,
    };
    use sgwam::policy::{InferOptions, Observation, Policy};
    let dir = match bundle {
        Some(d) => d,
        None => sgwam::policy::builtin::tiny_bundle()?,
    };
    let image_paths: Vec<&std::path::Path> =
        images.iter().filter_map(|s| s.split_once('=')).map(|(_, p)| std::path::Path::new(p)).collect();
    let out = sgwam::io_limits::check_run_outputs(out.as_deref(), save_foresight.as_deref(), save_video.as_deref(), &image_paths)?;
    let be = backend(backend_kind, device)?;
    let t = std::time::Instant::now();
    let mut policy = Policy::load(&dir, be)?.with_text_encoder_residency(text_encoder);
    let load_ms = t.elapsed().as_secs_f64() * 1e3;
    // A full-size bundle's stages run for minutes on a CPU adapter: say which one is running.
    if policy.weight_bytes() > 1 << 30 {
        let t0 = std::time::Instant::now();
        policy.on_stage(move |s| eprintln!("sgwam: {s} stage (at {:.1} s)", t0.elapsed().as_secs_f64()));
    }
    let cams = policy.bundle.cameras().to_vec();
    let mut obs_images = vec![];
    if images.is_empty() {
        for (i, c) in cams.iter().enumerate() {
            obs_images.push((c.clone(), sgwam::policy::builtin::test_image(i)));
        }
    } else {
        for spec in &images {
            let (view, path) = spec
                .split_once('=')
                .ok_or_else(|| sgwam::Error::Input(format!("--image {spec:?}: expected VIEW=PATH (views: {})", cams.join(", "))))?;
            obs_images.push((view.to_string(), sgwam::rgb_image::RgbImage::open(std::path::Path::new(path))?));
        }
    }
    let state = match state {
        Some(s) => parse_state(&s)?,
        None => vec![0.0; policy.bundle.dims.state_dim],
    };
    let obs = Observation { images: obs_images, state, instruction };
    let mode = mode.unwrap_or(policy.bundle.sampler.mode);
    if save_video.is_some() && mode != sgwam::sampler::Mode::Joint {
        return Err(sgwam::Error::Input("--save-video needs --mode joint (fast mode does not denoise the video)".into()));
    }
    let opts = InferOptions {
        mode: Some(mode),
        num_steps: steps,
        guidance_scale: cfg,
        seed,
        noise: None,
        video_noise: None,
        foresight: save_foresight.is_some(),
        decode_video: save_video.is_some(),
        sampler_loop: None,
    };
    let chunk = policy.infer(&obs, &opts)?;
    println!("bundle {} on {}", dir.display(), policy.backend_name());
    println!("action chunk {} × {}:", chunk.horizon, chunk.action_dim);
    for r in chunk.actions.chunks(chunk.action_dim) {
        println!("  [{}]", r.iter().map(|x| format!("{x:+.4}")).collect::<Vec<_>>().join(", "));
    }
    let stages: Vec<String> = chunk.timings.iter().map(|(k, v)| format!("{k} {v:.1} ms")).collect();
    println!("latency ({} mode): load {load_ms:.0} ms (once); {}", chunk.mode, stages.join(", "));
    print!("denoising ({} loop): {} passes, {} velocity evaluations", chunk.sampler_loop, chunk.action_passes, chunk.evaluations);
    match &chunk.per_step {
        Some(c) => println!(
            "; per step {} dispatches, {} submits, {} bytes uploaded, {} bytes read back",
            c.dispatches, c.submits, c.bytes_uploaded, c.bytes_downloaded
        ),
        None => println!(),
    }
    let work = |c: &sgwam::backend::DeviceCounters| {
        format!(
            "{} dispatches, {} submits, {} bytes uploaded, {} bytes read back",
            c.dispatches, c.submits, c.bytes_uploaded, c.bytes_downloaded
        )
    };
    if let (Some(d), Some(c)) = (&chunk.denoise, &chunk.per_chunk) {
        println!("device work: denoising stage {}; whole chunk {}", work(d), work(c));
    }
    let memory = policy.memory_report();
    print!(
        "memory (text encoder {} after use):\n{}",
        if policy.evicts_text_encoder() { "evicted" } else { "kept" },
        sgwam::policy::memory::format_memory_table(&memory)
    );
    if let Some(r) = sgwam::policy::memory::peak_rss_bytes() {
        println!("peak RSS {:.1} MiB", r as f64 / 1048576.0);
    }
    if let (Some(dir), Some(f)) = (&save_foresight, &chunk.foresight) {
        let n = save_foresight_pngs(dir, f, &cams)?;
        println!("wrote {n} foresight images to {}", dir.display());
    }
    if let (Some(dir), Some(v)) = (&save_video, &chunk.video) {
        let files = v.save(dir, 125)?;
        println!("wrote {} video files ({} views) to {}", files.len(), v.views.len(), dir.display());
    }
    if let Some((p, npy)) = out {
        let json = serde_json::json!({
            "actions": chunk.actions.chunks(chunk.action_dim).map(|r| r.to_vec()).collect::<Vec<_>>(),
            "horizon": chunk.horizon,
            "action_dim": chunk.action_dim,
            "timings_ms": chunk.timings.iter().map(|(k, v)| (k.to_string(), *v)).collect::<std::collections::BTreeMap<_, _>>(),
            "backend": policy.backend_name(),
            "mode": chunk.mode.to_string(),
            "passes": chunk.action_passes,
            "evaluations": chunk.evaluations,
            "sampler_loop": chunk.sampler_loop.to_string(),
            "per_step": chunk.per_step,
            "denoise": chunk.denoise,
            "per_chunk": chunk.per_chunk,
            "memory": memory,
        });
        std::fs::write(&p, serde_json::to_string_pretty(&json).unwrap()).map_err(|e| sgwam::Error::io(&p, e))?;
        sgwam::npy::write_f32(&npy, &[chunk.horizon, chunk.action_dim], &chunk.actions)?;
        println!("wrote {} and {}", p.display(), npy.display());
    }
    Ok(())
}

/// `DIR/{view}_k{k}_{tg|spa}.png` for every view and keyframe.
fn save_foresight_pngs(dir: &std::path::Path, f: &sgwam::policy::Foresight, cams: &[String]) -> sgwam::Result<usize> {
    use sgwam::policy::foresight::pca_rgb;
    std::fs::create_dir_all(dir).map_err(|e| sgwam::Error::io(dir, e))?;
    let cell = (256 / f.grid[0].max(f.grid[1])).max(1);
    let mut n = 0;
    for (tag, t) in [("tg", &f.f_tg), ("spa", &f.f_spa)] {
        let k = t.shape[1];
        for (i, img) in pca_rgb(t, f.grid, cell)?.iter().enumerate() {
            let p = dir.join(format!("{}_k{}_{tag}.png", cams[i / k], i % k));
            sgwam::policy::video::save_png(img, &p)?;
            n += 1;
        }
    }
    Ok(n)
}

fn graph(bundle: Option<PathBuf>, mode: Option<String>, cfg: Option<f32>, json: bool) -> sgwam::Result<()> {
    use sgwam::policy::{InferOptions, Observation, Policy};
    let dir = match bundle {
        Some(d) => d,
        None => sgwam::policy::builtin::tiny_bundle()?,
    };
    let mode = mode.map(|m| m.parse::<sgwam::sampler::Mode>()).transpose()?;
    let mut policy = Policy::load(&dir, Box::new(CpuBackend))?;
    let cams = policy.bundle.cameras().to_vec();
    let images = cams.iter().enumerate().map(|(i, c)| (c.clone(), sgwam::policy::builtin::test_image(i))).collect();
    let state = vec![0.0; policy.bundle.dims.state_dim];
    let obs = Observation { images, state, instruction: "put the red block in the bowl".into() };
    // The graphs are the ones a control step builds, so one step runs first, on the reference.
    eprintln!("sgwam graph: running one 2-step control step on the CPU reference backend to build its graphs (single-threaded: minutes for a full-size bundle)");
    policy.infer(&obs, &InferOptions { num_steps: Some(2), mode, guidance_scale: cfg, ..Default::default() })?;
    for (name, g) in policy.graphs() {
        if json {
            let v: serde_json::Value = serde_json::from_str(&g.to_json()).map_err(|e| sgwam::Error::Input(format!("graph json: {e}")))?;
            println!("{}", serde_json::json!({ "name": name, "graph": v }));
        } else {
            println!("{name} graph: {} nodes, outputs {:?}", g.nodes.len(), g.outputs.iter().map(|(n, _)| n).collect::<Vec<_>>());
            for (k, n) in g.op_histogram() {
                println!("  {k:<18} {n}");
            }
        }
    }
    Ok(())
}

fn info(dir: &std::path::Path, memory: Option<BackendChoice>, device: Option<&str>) -> sgwam::Result<()> {
    let b = sgwam::bundle::Bundle::open(dir)?;
    println!("bundle {} ({:?})", dir.display(), b.dims);
    for c in sgwam::bundle::manifest::Component::ALL {
        let store = b.store(c);
        let mut dtypes = std::collections::BTreeMap::new();
        for (_, w) in store.iter() {
            *dtypes.entry(w.dtype.name()).or_insert(0usize) += w.numel();
        }
        println!(
            "  {:<13} {:>12} parameters in {:>4} tensors, {:>9.1} MiB  {:?}",
            c.name(),
            b.param_count(c),
            store.len(),
            store.nbytes() as f64 / 1048576.0,
            dtypes
        );
    }
    println!("  views: {}", b.cameras().join(", "));
    println!("  sampler: {:?}", b.sampler);
    let Some(kind) = memory else { return Ok(()) };
    drop(b);
    let be = backend(kind, device)?;
    eprintln!("sgwam info: loading on {} and running one inference on the built-in test images", be.name());
    let mut policy = sgwam::policy::Policy::load(dir, be)?;
    let obs = sgwam::policy::bench::test_observation(&policy);
    policy.warm_up(&obs, &sgwam::policy::InferOptions { seed: Some(0), ..Default::default() })?;
    print!(
        "memory per component (text encoder {} after use):\n{}",
        if policy.evicts_text_encoder() { "evicted" } else { "kept" },
        sgwam::policy::memory::format_memory_table(&policy.memory_report())
    );
    if let Some(r) = sgwam::policy::memory::peak_rss_bytes() {
        println!("peak RSS {:.1} MiB", r as f64 / 1048576.0);
    }
    Ok(())
}

fn serve(device: Option<&str>, a: ServeArgs) -> sgwam::Result<()> {
    let bundle = match a.bundle {
        Some(d) => d,
        None => sgwam::policy::builtin::tiny_bundle()?,
    };
    let sampling =
        sgwam::serve::worker::Sampling { mode: a.mode.map(|m| m.parse()).transpose()?, num_steps: a.steps, guidance_scale: a.cfg };
    let image_size = sgwam::serve::parse_image_size(&a.image_size)?;
    let opts = sgwam::serve::ServeOptions {
        host: a.host,
        port: a.port,
        sampling,
        image_size,
        max_message_bytes: a.max_message_bytes,
        keys: a.keys,
    };
    sgwam::serve::run(&bundle, a.backend, device, opts)
}

fn main() -> ExitCode {
    // Before any thread and any adapter: it sets an environment variable the driver reads.
    sgwam::backend::wgpu::device::prefer_wide_cpu_vectors();
    let cli = Cli::parse();
    let r = match cli.cmd {
        Cmd::Run(args) => run(cli.device.as_deref(), args),
        Cmd::Serve(args) => serve(cli.device.as_deref(), args),
        Cmd::Info { dir, memory, backend: kind } => info(&dir, memory.then_some(kind), cli.device.as_deref()),
        Cmd::Graph { bundle, mode, cfg, json } => graph(bundle, mode, cfg, json),
        Cmd::Devices => devices(),
        Cmd::Bench { bundle, preset, mode, steps, cfg, iters, sampler_loop, backend: kind, vs_cpu, profile, json } => (|| {
            let dir = match bundle {
                Some(d) => d,
                None => sgwam::policy::bench::preset_bundle(&preset)?,
            };
            let opts = sgwam::policy::bench::BenchOptions {
                mode: mode.map(|m| m.parse()).transpose()?,
                steps,
                guidance_scale: cfg,
                sampler_loop: sampler_loop.map(|l| l.parse()).transpose()?,
                iters,
                profile,
            };
            let report = sgwam::policy::bench::bench(&dir, backend(kind, cli.device.as_deref())?, &opts, vs_cpu)?;
            if profile && report.kernels.is_none() {
                eprintln!("sgwam bench: --profile: this backend cannot time single dispatches (a wgpu adapter with TIMESTAMP_QUERY can); no kernel table");
            }
            if json {
                println!("{}", serde_json::to_string_pretty(&report).map_err(|e| sgwam::Error::Input(format!("bench json: {e}")))?);
            } else {
                report.print();
            }
            Ok(())
        })(),
        Cmd::Verify { component, checkpoint, golden, backend: kind, tol } => (|| {
            let be = backend(kind, cli.device.as_deref())?;
            let report = sgwam::verify::verify(&component, &checkpoint, &golden, be.as_ref(), tol)?;
            report.print();
            if !report.passed() {
                return Err(sgwam::Error::Input(report.failure_summary()));
            }
            Ok(())
        })(),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sgwam: {e}");
            ExitCode::FAILURE
        }
    }
}
