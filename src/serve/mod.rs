//! `sgwam serve`: the policy behind openpi's WebSocket protocol (SPEC §10, docs/serve.md), so
//! `openpi_client.websocket_client_policy.WebsocketClientPolicy` and the evaluation loops built
//! on it run against sgwam unchanged.
//!
//! Threads: one worker owns the policy ([`worker`]) and runs one inference at a time in arrival
//! order; one accept loop; one thread per connection ([`connection`]) that decodes requests
//! ([`protocol`], [`observation`], [`keys`]), queues them on the worker and writes the replies.
//! Nothing is kept between requests, so replicas behind a TCP load balancer serve more robots.

pub mod connection;
pub mod http;
pub mod keys;
pub mod observation;
pub mod protocol;
pub mod worker;

use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr, TcpListener, TcpStream};
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc};
use std::thread::JoinHandle;
use std::time::Duration;

use rmpv::Value;

use crate::backend::{Backend, BackendChoice};
use crate::bail;
use crate::error::{Error, Result};
use crate::policy::Policy;
use connection::Shared;
use worker::{Msg, Sampling, Worker};

/// Default `--max-message-bytes`: a request of four 1280×720 frames fits (LIBERO's two 224×224
/// frames are 0.3 MB).
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 16 << 20;

/// How `sgwam serve` serves.
#[derive(Clone, Debug)]
pub struct ServeOptions {
    pub host: String,
    /// 0: any free port (see [`Server::local_addr`]).
    pub port: u16,
    pub sampling: Sampling,
    /// (height, width) every image is resized to; the graphs for it are compiled at warm-up.
    pub image_size: (usize, usize),
    pub max_message_bytes: usize,
    /// `TARGET=KEY` observation-key overrides (docs/serve.md §2).
    pub keys: Vec<String>,
}

impl Default for ServeOptions {
    fn default() -> Self {
        ServeOptions {
            host: "127.0.0.1".into(),
            port: 8000,
            sampling: Sampling::default(),
            image_size: (224, 224),
            max_message_bytes: DEFAULT_MAX_MESSAGE_BYTES,
            keys: vec![],
        }
    }
}

/// `HxW` (e.g. `224x224`) as (height, width).
pub fn parse_image_size(s: &str) -> Result<(usize, usize)> {
    let parsed = s.split_once(['x', 'X', '×']).and_then(|(h, w)| Some((h.trim().parse().ok()?, w.trim().parse().ok()?)));
    match parsed {
        Some((h, w)) if (1..=observation::MAX_IMAGE_SIDE).contains(&h) && (1..=observation::MAX_IMAGE_SIDE).contains(&w) => Ok((h, w)),
        _ => bail!(Input, "--image-size {s:?}: expected HxW with sides 1..={}, e.g. 224x224", observation::MAX_IMAGE_SIDE),
    }
}

/// The backend `choice` names (`backend::open`, as every command picks it), saying so on
/// stderr when `auto` falls back to the CPU reference.
fn open_backend(choice: BackendChoice, device: Option<&str>) -> Result<Box<dyn Backend>> {
    let opened = crate::backend::open(choice, device)?;
    if let Some(why) = &opened.fallback {
        eprintln!("sgwam serve: {why}");
    }
    Ok(opened.backend)
}

/// A running server: the policy loaded and warmed, the port open.
pub struct Server {
    addr: SocketAddr,
    shared: Arc<Shared>,
    busy: Arc<AtomicBool>,
    accept: Option<JoinHandle<Vec<JoinHandle<()>>>>,
    worker: Option<JoinHandle<()>>,
}

impl Server {
    /// Runs `load` on the worker thread (a policy is not `Send`), warms the served shapes, then
    /// opens the port. Returns once requests can be served.
    pub fn start(load: impl FnOnce() -> Result<Policy> + Send + 'static, opts: ServeOptions) -> Result<Server> {
        if opts.max_message_bytes == 0 {
            bail!(Input, "--max-message-bytes must be at least 1");
        }
        // A bad host or a port in use fails now, not after a long warm-up; the port opens after.
        let bind = || {
            TcpListener::bind((opts.host.as_str(), opts.port))
                .map_err(|e| Error::Input(format!("cannot listen on {}:{}: {e}", opts.host, opts.port)))
        };
        drop(bind()?);
        let stopping = Arc::new(AtomicBool::new(false));
        let healthy = Arc::new(AtomicBool::new(true));
        let busy = Arc::new(AtomicBool::new(false));
        let (jobs, queue) = mpsc::channel();
        let (ready, is_ready) = mpsc::channel();
        let w = Worker {
            sampling: opts.sampling.clone(),
            key_flags: opts.keys.clone(),
            image_size: opts.image_size,
            extra_metadata: vec![("max_message_bytes", Value::from(opts.max_message_bytes as u64))],
            stopping: stopping.clone(),
            healthy: healthy.clone(),
            busy: busy.clone(),
        };
        let worker = std::thread::Builder::new()
            .name("sgwam-policy".into())
            .spawn(move || w.run(load, ready, queue))
            .map_err(|e| Error::Device(format!("cannot start the policy thread: {e}")))?;
        let served = match is_ready.recv() {
            Ok(r) => r?,
            Err(_) => bail!(Device, "the policy thread panicked while loading or warming up (see above)"),
        };
        let listener = bind()?;
        let addr = listener.local_addr().map_err(|e| Error::Input(format!("listening socket: {e}")))?;
        let shared = Arc::new(Shared {
            served,
            image_size: opts.image_size,
            max_message_bytes: opts.max_message_bytes,
            jobs,
            stopping,
            healthy,
            decode: Default::default(),
            requests: AtomicU64::new(0),
        });
        let s = shared.clone();
        let accept = std::thread::Builder::new()
            .name("sgwam-accept".into())
            .spawn(move || accept_loop(listener, s))
            .map_err(|e| Error::Device(format!("cannot start the accept thread: {e}")))?;
        Ok(Server { addr, shared, busy, accept: Some(accept), worker: Some(worker) })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// (load, first warm-up request with its compiles, second warm-up request) in ms.
    pub fn warm_up_ms(&self) -> (f64, f64, f64) {
        let s = &self.shared.served;
        (s.load_ms, s.warm_up_ms, s.warm_infer_ms)
    }

    /// Whether an inference is running now.
    pub fn busy(&self) -> bool {
        self.busy.load(Ordering::SeqCst)
    }

    /// Requests answered with actions so far.
    pub fn requests(&self) -> u64 {
        self.shared.requests.load(Ordering::Relaxed)
    }

    /// Stops accepting, lets the inference in flight finish and its reply go out, refuses what
    /// is still queued, closes every connection (1001) and joins all threads. Returns the
    /// requests answered with actions.
    pub fn shutdown(mut self) -> u64 {
        self.stop();
        self.requests()
    }

    fn stop(&mut self) {
        self.shared.stopping.store(true, Ordering::SeqCst);
        // Wake the accept loop with a connection of our own.
        let ip = match self.addr.ip() {
            IpAddr::V4(a) if a.is_unspecified() => IpAddr::V4(Ipv4Addr::LOCALHOST),
            IpAddr::V6(a) if a.is_unspecified() => IpAddr::V6(Ipv6Addr::LOCALHOST),
            ip => ip,
        };
        let _ = TcpStream::connect_timeout(&SocketAddr::new(ip, self.addr.port()), Duration::from_secs(1));
        let connections = self.accept.take().and_then(|a| a.join().ok()).unwrap_or_default();
        let _ = self.shared.jobs.send(Msg::Stop);
        if let Some(w) = self.worker.take() {
            let _ = w.join();
        }
        for c in connections {
            let _ = c.join();
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        if self.accept.is_some() {
            self.stop();
        }
    }
}

/// Accepts until the server stops; returns the connection threads still running.
fn accept_loop(listener: TcpListener, shared: Arc<Shared>) -> Vec<JoinHandle<()>> {
    let mut connections: Vec<JoinHandle<()>> = vec![];
    for stream in listener.incoming() {
        if shared.stopping.load(Ordering::SeqCst) {
            break;
        }
        connections.retain(|c| !c.is_finished());
        match stream {
            Ok(stream) => {
                let s = shared.clone();
                match std::thread::Builder::new().name("sgwam-conn".into()).spawn(move || connection::serve(stream, &s)) {
                    Ok(c) => connections.push(c),
                    Err(e) => eprintln!("sgwam serve: cannot start a connection thread: {e}"),
                }
            }
            // Out of file descriptors and the like: wait instead of spinning.
            Err(e) => {
                eprintln!("sgwam serve: accept failed: {e}");
                std::thread::sleep(Duration::from_millis(100));
            }
        }
    }
    connections
}

/// `sgwam serve`: loads `bundle` on `backend`, serves until SIGINT or SIGTERM, then finishes the
/// inference in flight and returns. A second signal exits at once (status 1).
pub fn run(bundle: &Path, backend: BackendChoice, device: Option<&str>, opts: ServeOptions) -> Result<()> {
    use signal_hook::consts::{SIGINT, SIGTERM};
    let (dir, choice, device) = (bundle.to_path_buf(), backend, device.map(String::from));
    eprintln!("sgwam serve: loading {} and warming up {}×{} requests", dir.display(), opts.image_size.0, opts.image_size.1);
    let server = Server::start(move || Policy::load(&dir, open_backend(choice, device.as_deref())?), opts)?;
    let (load, first, warm) = server.warm_up_ms();
    eprintln!(
        "sgwam serve: ready on ws://{} (load {load:.0} ms, warm-up {:.0} ms: first request {first:.0} ms, then {warm:.0} ms); GET /healthz for health",
        server.local_addr(),
        first + warm
    );
    let signal_err = |e: std::io::Error| Error::Device(format!("cannot install signal handlers: {e}"));
    let again = Arc::new(AtomicBool::new(false));
    for sig in [SIGINT, SIGTERM] {
        signal_hook::flag::register_conditional_shutdown(sig, 1, again.clone()).map_err(signal_err)?;
        signal_hook::flag::register(sig, again.clone()).map_err(signal_err)?;
    }
    let mut signals = signal_hook::iterator::Signals::new([SIGINT, SIGTERM]).map_err(signal_err)?;
    let sig = signals.forever().next();
    let name = if sig == Some(SIGINT) { "SIGINT" } else { "SIGTERM" };
    eprintln!("sgwam serve: {name}: finishing the inference in flight (again to exit at once)");
    let n = server.shutdown();
    eprintln!("sgwam serve: stopped after {n} requests");
    Ok(())
}
