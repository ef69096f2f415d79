//! The one thread that owns the policy. A `Policy` is not `Send` (its backend's linked graphs
//! share host buffers through `Rc`), and one device runs one inference at a time anyway, so the
//! policy is loaded, warmed and run here; connections send [`Job`]s over a channel and the worker
//! takes them in arrival order.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender};
use std::sync::Arc;
use std::time::Instant;

use rmpv::Value;

use super::keys::KeyMap;
use super::protocol::map;
use crate::error::Result;
use crate::policy::{InferOptions, Observation, Policy};
use crate::rgb_image::RgbImage;

/// The instruction of the warm-up request (the planner compiles one graph per prompt length;
/// a LIBERO-style instruction warms the common one).
const WARM_UP_PROMPT: &str = "put the black bowl on the plate";

pub enum Msg {
    Infer(Job),
    /// Finish: sent once by `Server::shutdown`, after every job already queued.
    Stop,
}

pub struct Job {
    pub obs: Observation,
    /// When the request was decoded (queue time = start of inference − this).
    pub queued: Instant,
    pub reply: Sender<std::result::Result<Inferred, String>>,
}

/// One inference's answer.
pub struct Inferred {
    /// H × A, row-major.
    pub actions: Vec<f32>,
    pub horizon: usize,
    pub action_dim: usize,
    /// Per policy stage, ms.
    pub stages: Vec<(&'static str, f64)>,
    pub infer_ms: f64,
    pub queue_ms: f64,
}

/// What the connections need to know about the loaded policy.
pub struct Served {
    pub keys: KeyMap,
    pub state_dim: usize,
    /// The metadata map sent on connect, msgpack-encoded.
    pub metadata: Vec<u8>,
    pub load_ms: f64,
    pub warm_up_ms: f64,
    /// The second warm-up request: what a served request costs.
    pub warm_infer_ms: f64,
}

/// The server-wide sampling choices (absent: the bundle's).
#[derive(Clone, Debug, Default)]
pub struct Sampling {
    pub mode: Option<crate::sampler::Mode>,
    pub num_steps: Option<usize>,
    pub guidance_scale: Option<f32>,
}

/// A deterministic textured frame (not constant: a flat image would be an unusual input).
fn warm_up_image(h: usize, w: usize, view: usize) -> RgbImage {
    let data = (0..h * w * 3).map(|i| ((i / 3 % w) * 3 + (i / (3 * w)) * 5 + (i % 3) * 60 + view * 40) as u8).collect();
    RgbImage::new(h, w, data).expect("h·w·3 bytes")
}

/// How the worker serves.
pub struct Worker {
    pub sampling: Sampling,
    /// `--key TARGET=KEY` overrides.
    pub key_flags: Vec<String>,
    /// (height, width) requests are resized to and the warm-up runs at.
    pub image_size: (usize, usize),
    /// More entries for the connect metadata.
    pub extra_metadata: Vec<(&'static str, Value)>,
    /// Set by `Server::shutdown`: queued jobs are refused.
    pub stopping: Arc<AtomicBool>,
    /// Cleared if the policy ever panics (`/healthz` then answers 503).
    pub healthy: Arc<AtomicBool>,
    /// Set while an inference runs.
    pub busy: Arc<AtomicBool>,
}

impl Worker {
    /// Loads the policy, warms the served shapes, reports on `ready`, then serves `jobs` until
    /// `Msg::Stop`.
    pub fn run(self, load: impl FnOnce() -> Result<Policy>, ready: Sender<Result<Served>>, jobs: Receiver<Msg>) {
        let Worker { sampling, key_flags, image_size, extra_metadata, stopping, healthy, busy } = self;
        let prepared = (|| -> Result<(Policy, Served, InferOptions)> {
            let t = Instant::now();
            let mut policy = load()?;
            let load_ms = ms(t);
            let b = &policy.bundle;
            let keys = KeyMap::new(b.cameras(), b.manifest.serve_keys.as_ref(), &key_flags)?;
            let opts = InferOptions {
                mode: sampling.mode,
                num_steps: sampling.num_steps,
                guidance_scale: sampling.guidance_scale,
                ..Default::default()
            };
            let (h, w) = image_size;
            let images = b.cameras().iter().enumerate().map(|(i, c)| (c.clone(), warm_up_image(h, w, i))).collect();
            let obs = Observation { images, state: vec![0.0; b.dims.state_dim], instruction: WARM_UP_PROMPT.into() };
            let t = Instant::now();
            policy.infer(&obs, &opts)?;
            let warm_up_ms = ms(t);
            let t = Instant::now();
            policy.infer(&obs, &opts)?;
            let warm_infer_ms = ms(t);
            let metadata = metadata(&policy, &keys, &sampling, image_size, extra_metadata);
            let served = Served { keys, state_dim: policy.bundle.dims.state_dim, metadata, load_ms, warm_up_ms, warm_infer_ms };
            Ok((policy, served, opts))
        })();
        let (mut policy, opts) = match prepared {
            Ok((p, served, opts)) => {
                let _ = ready.send(Ok(served));
                (p, opts)
            }
            Err(e) => {
                let _ = ready.send(Err(e));
                return;
            }
        };
        for msg in jobs {
            let job = match msg {
                Msg::Infer(job) => job,
                Msg::Stop => break,
            };
            if stopping.load(Ordering::SeqCst) {
                let _ = job.reply.send(Err("the server is shutting down; request not run".into()));
                continue;
            }
            let queue_ms = ms(job.queued);
            let t = Instant::now();
            busy.store(true, Ordering::SeqCst);
            let result = catch_unwind(AssertUnwindSafe(|| policy.infer(&job.obs, &opts)));
            busy.store(false, Ordering::SeqCst);
            let answer = match result {
                Ok(Ok(c)) => Ok(Inferred {
                    actions: c.actions,
                    horizon: c.horizon,
                    action_dim: c.action_dim,
                    stages: c.timings,
                    infer_ms: ms(t),
                    queue_ms,
                }),
                Ok(Err(e)) => Err(format!("inference failed: {e}")),
                Err(_) => {
                    healthy.store(false, Ordering::SeqCst);
                    eprintln!("sgwam serve: the policy panicked; /healthz now answers 503");
                    Err("internal error: the policy panicked on this request (see the server log)".into())
                }
            };
            // A client gone mid-inference dropped its receiver: nothing to do.
            let _ = job.reply.send(answer);
        }
    }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// The map sent on connect: what a client needs to build observations and read actions.
fn metadata(p: &Policy, keys: &KeyMap, s: &Sampling, image_size: (usize, usize), extra: Vec<(&'static str, Value)>) -> Vec<u8> {
    let b = &p.bundle;
    let name = b.dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let mut m = vec![
        ("server", Value::from("sgwam")),
        ("version", Value::from(env!("CARGO_PKG_VERSION"))),
        ("bundle", Value::from(name)),
        ("preset", b.manifest.preset.as_deref().map_or(Value::Nil, Value::from)),
        ("backend", Value::from(p.backend_name())),
        ("cameras", Value::Array(b.cameras().iter().map(|c| Value::from(c.as_str())).collect())),
        ("action_horizon", Value::from(b.dims.action_horizon as u64)),
        ("action_dim", Value::from(b.dims.action_dim as u64)),
        ("state_dim", Value::from(b.dims.state_dim as u64)),
        ("mode", Value::from(s.mode.unwrap_or(b.sampler.mode).to_string())),
        ("num_steps", Value::from(s.num_steps.unwrap_or(b.sampler.num_steps) as u64)),
        ("guidance_scale", Value::from(s.guidance_scale.unwrap_or(b.sampler.guidance_scale) as f64)),
        ("image_size", Value::Array(vec![Value::from(image_size.0 as u64), Value::from(image_size.1 as u64)])),
        ("keys", keys.to_value()),
    ];
    m.extend(extra);
    super::protocol::encode(&map(m))
}
