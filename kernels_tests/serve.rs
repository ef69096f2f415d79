//! `sgwam serve` driven over real sockets (SPEC §10, docs/serve.md): a tungstenite client gets
//! the metadata, actions equal to `Policy::infer` on the same observation, a text-frame error
//! naming the key for every bad input and then a good answer on the same connection; two
//! clients at once; a client gone mid-inference; `/healthz`; graceful shutdown with a request in
//! flight; the wgpu backend once; and the published openpi-client against the `sgwam` binary.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use rmpv::Value;
use sgwam::backend::cpu::CpuBackend;
use sgwam::policy::{InferOptions, Observation, Policy};
use sgwam::rgb_image::RgbImage;
use sgwam::serve::protocol::{decode, encode, get, map, ndarray};
use sgwam::serve::worker::Sampling;
use sgwam::serve::{ServeOptions, Server};
use sgwam::tensor::{compare, Rng};
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};

type Ws = WebSocket<MaybeTlsStream<TcpStream>>;

/// Frames as served: no resize, so the server's actions must equal `Policy::infer`'s.
const SIZE: (usize, usize) = (64, 64);
const STEPS: usize = 2;

fn tiny_bundle() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("sgwam-test-serve-{}", std::process::id()));
        let specs = sgwam::policy::params::param_specs("tiny").unwrap();
        let opts = sgwam::bundle::init::InitOptions { preset: "tiny".into(), force: true, seed: 11, ..Default::default() };
        sgwam::bundle::init::write_random_bundle(&dir, &specs, &opts).unwrap();
        dir
    })
}

fn options() -> ServeOptions {
    ServeOptions {
        port: 0,
        image_size: SIZE,
        sampling: Sampling { num_steps: Some(STEPS), ..Default::default() },
        max_message_bytes: 256 << 10,
        ..Default::default()
    }
}

fn start_cpu() -> Server {
    let dir = tiny_bundle().clone();
    Server::start(move || Policy::load(&dir, Box::new(CpuBackend)), options()).unwrap()
}

/// A LIBERO-style observation (two random uint8 frames, float64 state, prompt).
struct Obs {
    images: Vec<(String, Vec<u8>)>,
    state: Vec<f64>,
    prompt: String,
}

fn obs(seed: u64) -> Obs {
    let mut rng = Rng::new(seed);
    let n = SIZE.0 * SIZE.1 * 3;
    let images = ["image", "wrist_image"].map(|c| (c.to_string(), (0..n).map(|_| rng.below(256) as u8).collect())).into();
    let state = rng.normal_vec(8, 0.5).into_iter().map(f64::from).collect();
    Obs { images, state, prompt: "put the black bowl on the plate".into() }
}

fn nd(dtype: &str, shape: &[u64], data: Vec<u8>) -> Value {
    let bin = |k: &str| Value::Binary(k.as_bytes().to_vec());
    Value::Map(vec![
        (bin("__ndarray__"), Value::Boolean(true)),
        (bin("data"), Value::Binary(data)),
        (bin("dtype"), Value::from(dtype)),
        (bin("shape"), Value::Array(shape.iter().map(|&d| Value::from(d)).collect())),
    ])
}

fn image_value(data: &[u8]) -> Value {
    nd("|u1", &[SIZE.0 as u64, SIZE.1 as u64, 3], data.to_vec())
}

fn state_value(s: &[f64]) -> Value {
    nd("<f8", &[s.len() as u64], s.iter().flat_map(|x| x.to_le_bytes()).collect())
}

/// The request's entries, keyed as openpi's LIBERO client sends them.
fn entries(o: &Obs) -> Vec<(String, Value)> {
    let mut e: Vec<(String, Value)> = o.images.iter().map(|(c, d)| (format!("observation/{c}"), image_value(d))).collect();
    e.push(("observation/state".into(), state_value(&o.state)));
    e.push(("prompt".into(), Value::from(o.prompt.as_str())));
    e
}

fn pack(entries: Vec<(String, Value)>) -> Vec<u8> {
    encode(&Value::Map(entries.into_iter().map(|(k, v)| (Value::from(k), v)).collect()))
}

/// `Policy::infer` on the same observation, on the CPU reference.
fn expected(o: &Obs) -> Vec<f32> {
    let mut p = Policy::load(tiny_bundle(), Box::new(CpuBackend)).unwrap();
    let images = o.images.iter().map(|(c, d)| (c.clone(), RgbImage::new(SIZE.0, SIZE.1, d.clone()).unwrap())).collect();
    let ob = Observation { images, state: o.state.iter().map(|&x| x as f32).collect(), instruction: o.prompt.clone() };
    p.infer(&ob, &InferOptions { num_steps: Some(STEPS), ..Default::default() }).unwrap().actions
}

/// Connects and reads the metadata map.
fn connect(addr: SocketAddr) -> (Ws, Value) {
    let (mut ws, _) = tungstenite::connect(format!("ws://{addr}")).unwrap();
    let Message::Binary(b) = ws.read().unwrap() else { panic!("metadata is not a binary frame") };
    let meta = rmpv::decode::read_value(&mut &b[..]).unwrap();
    (ws, meta)
}

fn ask(ws: &mut Ws, bytes: Vec<u8>) -> Message {
    ws.send(Message::binary(bytes)).unwrap();
    ws.read().unwrap()
}

/// The H × A float32 actions of a reply (bin keys, as openpi's client decodes them); every
/// value finite.
fn actions(reply: Message) -> Vec<f32> {
    let b = match reply {
        Message::Binary(b) => b,
        Message::Text(t) => panic!("expected actions, got the error {t:?}"),
        m => panic!("expected actions, got {m:?}"),
    };
    let v = decode(&b).unwrap();
    let rmpv::ValueRef::Map(m) = &v else { panic!("reply is not a map") };
    let Some(rmpv::ValueRef::Map(timing)) = get(m, "server_timing") else { panic!("no server_timing map") };
    assert!(matches!(get(timing, "infer_ms"), Some(rmpv::ValueRef::F64(x)) if *x > 0.0), "infer_ms");
    let a = ndarray(get(m, "actions").expect("actions"), "actions").unwrap();
    assert!(m.iter().any(|(k, _)| matches!(k, rmpv::ValueRef::String(s) if s.as_str() == Some("actions"))), "actions under a str key");
    let rmpv::ValueRef::Map(am) = get(m, "actions").unwrap() else { unreachable!() };
    assert!(am.iter().all(|(k, _)| matches!(k, rmpv::ValueRef::Binary(_))), "ndarray fields must be bin keys");
    assert_eq!((a.dtype, &a.shape[..]), ("<f4", &[8usize, 7][..]));
    let xs: Vec<f32> = a.data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    assert!(xs.iter().all(|x| x.is_finite()), "non-finite actions {xs:?}");
    xs
}

fn text(reply: Message) -> String {
    match reply {
        Message::Text(t) => t.to_string(),
        m => panic!("expected a text-frame error, got {m:?}"),
    }
}

fn http_get(addr: SocketAddr, path: &str) -> String {
    let mut s = TcpStream::connect(addr).unwrap();
    write!(s, "GET {path} HTTP/1.1\r\nHost: localhost\r\n\r\n").unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    out
}

#[test]
fn serve_metadata_actions_and_every_bad_input_then_a_good_one() {
    let server = start_cpu();
    let addr = server.local_addr();
    let good_obs = obs(1);
    let want = expected(&good_obs);
    let (mut ws, meta) = connect(addr);

    let Value::Map(m) = &meta else { panic!("metadata is not a map") };
    let field = |k: &str| m.iter().find(|(key, _)| key.as_str() == Some(k)).map(|(_, v)| v.clone()).unwrap_or(Value::Nil);
    assert_eq!(field("server").as_str(), Some("sgwam"));
    assert_eq!(field("preset").as_str(), Some("tiny"));
    assert_eq!((field("action_horizon").as_u64(), field("action_dim").as_u64(), field("state_dim").as_u64()), (Some(8), Some(7), Some(8)));
    assert_eq!((field("mode").as_str(), field("num_steps").as_u64()), (Some("fast"), Some(STEPS as u64)));
    assert_eq!(field("cameras"), Value::Array(vec!["image".into(), "wrist_image".into()]));
    let keys = field("keys");
    let key = |k: &str| keys.as_map().unwrap().iter().find(|(x, _)| x.as_str() == Some(k)).map(|(_, v)| v.clone()).unwrap();
    assert_eq!(key("state").as_str(), Some("observation/state"));
    assert_eq!(key("images"), map(vec![("image", "observation/image".into()), ("wrist_image", "observation/wrist_image".into())]));

    let good = || pack(entries(&good_obs));
    let got = actions(ask(&mut ws, good()));
    assert_eq!(got, want, "the server's actions differ from Policy::infer on the same observation (same backend and seed)");

    let with = |key: &str, v: Value| {
        let mut e = entries(&good_obs);
        e.iter_mut().find(|(k, _)| k == key).unwrap().1 = v;
        pack(e)
    };
    let without = |key: &str| pack(entries(&good_obs).into_iter().filter(|(k, _)| k != key).collect());
    let n = SIZE.0 * SIZE.1 * 3;
    let mut nan_state = good_obs.state.clone();
    nan_state[2] = f64::NAN;
    let mut inf_state = good_obs.state.clone();
    inf_state[0] = f64::INFINITY;
    let mut extra = entries(&good_obs);
    extra.push(("observation/side_image".into(), image_value(&good_obs.images[0].1)));
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("malformed msgpack", vec![0x92, 0x01], "malformed msgpack"),
        ("non-map message", encode(&Value::Array(vec![1.into(), 2.into()])), "expected a msgpack map of observations, got an array"),
        ("missing image", without("observation/wrist_image"), "missing key \"observation/wrist_image\" (camera wrist_image)"),
        ("missing state", without("observation/state"), "missing key \"observation/state\""),
        ("missing prompt", without("prompt"), "missing key \"prompt\""),
        ("image dtype", with("observation/image", nd("<f4", &[64, 64, 3], vec![0; n * 4])), "observation/image: image dtype is <f4"),
        ("image rank", with("observation/image", nd("|u1", &[64, 192], vec![0; n])), "observation/image: image shape [64, 192]"),
        ("CHW image", with("observation/image", nd("|u1", &[3, 64, 64], vec![0; n])), "observation/image: image shape [3, 64, 64]"),
        (
            "data size",
            with("observation/image", nd("|u1", &[64, 64, 3], vec![0; n - 1])),
            "observation/image: shape [64, 64, 3] of dtype |u1 needs",
        ),
        ("shape overflow", with("observation/image", nd("|u1", &[1 << 62, 1 << 62, 3], vec![0; 3])), "observation/image: shape"),
        (
            "not an array",
            with("observation/wrist_image", Value::from("pixels")),
            "observation/wrist_image: expected a numpy array, got a string",
        ),
        ("empty image", with("observation/wrist_image", nd("|u1", &[0, 64, 3], vec![])), "observation/wrist_image: empty image"),
        (
            "oversize image",
            with("observation/image", nd("|u1", &[8193, 1, 3], vec![7; 8193 * 3])),
            "observation/image: image 8193×1 is larger than",
        ),
        ("unknown camera", pack(extra), "observation/side_image: an image for an unknown camera"),
        ("state length", with("observation/state", state_value(&[0.1; 5])), "observation/state: state has 5 values, the bundle expects 8"),
        ("state dtype", with("observation/state", nd("<i8", &[8], vec![0; 64])), "observation/state: dtype <i8 is not float32 or float64"),
        ("state NaN", with("observation/state", state_value(&nan_state)), "observation/state[2] is NaN"),
        ("state Inf", with("observation/state", state_value(&inf_state)), "observation/state[0] is inf"),
        ("prompt type", with("prompt", Value::from(3)), "prompt: expected a string, got an integer"),
        ("empty prompt", with("prompt", Value::from("  ")), "prompt: empty instruction"),
    ];
    for (name, bad, want_text) in cases {
        let t = text(ask(&mut ws, bad));
        assert!(t.contains(want_text), "{name}: error {t:?} does not say {want_text:?}");
        assert_eq!(actions(ask(&mut ws, good())), want, "{name}: the next good request on the connection");
    }
    ws.send(Message::text("hello")).unwrap();
    assert!(text(ws.read().unwrap()).contains("expected a binary msgpack message"));
    assert_eq!(actions(ask(&mut ws, good())), want, "after a text frame");

    // Larger than --max-message-bytes: a text error, then a 1009 close (its frames cannot be
    // skipped); the server goes on.
    let (mut big, _) = connect(addr);
    let t = text(ask(&mut big, vec![0x80; 300 << 10]));
    assert!(t.contains("message too large") && t.contains("at most 262144 bytes"), "{t}");
    match big.read() {
        Ok(Message::Close(Some(f))) => assert_eq!(f.code, CloseCode::Size),
        other => panic!("expected a 1009 close after an oversize message, got {other:?}"),
    }
    assert_eq!(actions(ask(&mut ws, good())), want, "after another client's oversize message");
    let (mut again, _) = connect(addr);
    assert_eq!(actions(ask(&mut again, good())), want, "a new connection after the oversize one");
    assert!(server.requests() >= 23);
}

#[test]
fn serve_two_clients_at_once_and_one_leaving_mid_inference() {
    let server = start_cpu();
    let addr = server.local_addr();
    let (a, b) = (obs(2), obs(3));
    let (want_a, want_b) = (expected(&a), expected(&b));
    std::thread::scope(|s| {
        for (o, want) in [(&a, &want_a), (&b, &want_b)] {
            s.spawn(move || {
                let (mut ws, _) = connect(addr);
                for _ in 0..3 {
                    assert_eq!(&actions(ask(&mut ws, pack(entries(o)))), want, "concurrent client got another's actions");
                }
            });
        }
    });
    assert_eq!(server.requests(), 6);

    // A sends and leaves while its inference runs; B, queued behind it, is served; so is a new
    // client after.
    let (mut gone, _) = connect(addr);
    gone.send(Message::binary(pack(entries(&a)))).unwrap();
    let t = Instant::now();
    while !server.busy() && t.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(1));
    }
    let (mut ws, _) = connect(addr);
    ws.send(Message::binary(pack(entries(&b)))).unwrap();
    drop(gone);
    assert_eq!(actions(ws.read().unwrap()), want_b, "the client queued behind a departed one");
    let (mut later, _) = connect(addr);
    assert_eq!(actions(ask(&mut later, pack(entries(&a)))), want_a);

    let health = http_get(addr, "/healthz");
    assert!(health.starts_with("HTTP/1.1 200") && health.ends_with("ok\n"), "{health}");
    let other = http_get(addr, "/");
    assert!(other.starts_with("HTTP/1.1 426"), "{other}");
}

#[test]
fn serve_shutdown_finishes_the_inference_in_flight() {
    let server = start_cpu();
    let addr = server.local_addr();
    let o = obs(4);
    let want = expected(&o);
    let (mut ws, _) = connect(addr);
    ws.send(Message::binary(pack(entries(&o)))).unwrap();
    let t = Instant::now();
    while !server.busy() && t.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(1));
    }
    let stopping = std::thread::spawn(move || server.shutdown());
    assert_eq!(actions(ws.read().unwrap()), want, "the reply of the inference in flight at shutdown");
    match ws.read() {
        Ok(Message::Close(Some(f))) => assert_eq!(f.code, CloseCode::Away),
        other => panic!("expected a 1001 close after the last reply, got {other:?}"),
    }
    assert_eq!(stopping.join().unwrap(), 1);
    assert!(TcpStream::connect_timeout(&addr, Duration::from_secs(1)).is_err(), "the port is still open after shutdown");
}

#[test]
fn serve_on_wgpu_matches_the_cpu_reference() {
    let dir = tiny_bundle().clone();
    let gpu = crate::harness::gpu().clone();
    let server = Server::start(move || Policy::load(&dir, Box::new(gpu)), options()).unwrap();
    let o = obs(5);
    let want = expected(&o);
    let (mut ws, meta) = connect(server.local_addr());
    let backend = meta.as_map().unwrap().iter().find(|(k, _)| k.as_str() == Some("backend")).map(|(_, v)| v.to_string());
    assert!(backend.as_deref().is_some_and(|b| b.contains("wgpu")), "metadata backend {backend:?}");
    let got = actions(ask(&mut ws, pack(entries(&o))));
    let s = compare(&got, &want);
    assert!(s.max_rel <= 1e-3, "wgpu server vs cpu policy: {s:?}");
    assert!(text(ask(&mut ws, vec![0x92, 0x01])).contains("malformed msgpack"));
    assert_eq!(actions(ask(&mut ws, pack(entries(&o)))), got, "wgpu: the good request after a bad one repeats bit for bit");
}

/// The published openpi-client (PyPI 0.1.2) against the `sgwam serve` binary: an episode loop
/// (kernels_tests/openpi_client_episode.py), then SIGTERM and a clean exit.
#[test]
fn serve_published_openpi_client_episode() {
    let Some(py) = std::env::var_os("SGWAM_OPENPI_PYTHON") else {
        panic!("SGWAM_OPENPI_PYTHON is not set: run `bash .ci/run` (it installs openpi-client==0.1.2 with .ci/openpi_venv.sh and sets it)")
    };
    let mut child = Command::new(env!("CARGO_BIN_EXE_sgwam"))
        .args(["serve", "--backend", "cpu", "--port", "0", "--image-size", "64x64", "--steps", "2", "--bundle"])
        .arg(tiny_bundle())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut log = BufReader::new(child.stderr.take().unwrap()).lines();
    let mut seen = vec![];
    let addr = loop {
        let Some(Ok(line)) = log.next() else { panic!("sgwam serve ended before it was ready:\n{}", seen.join("\n")) };
        seen.push(line.clone());
        if let Some(rest) = line.split("ready on ws://").nth(1) {
            break rest.split_whitespace().next().unwrap().to_string();
        }
    };
    let (host, port) = addr.rsplit_once(':').unwrap();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/kernels_tests/openpi_client_episode.py");
    let out = Command::new(&py).args([script, host, port, "20"]).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!("{stdout}{}", String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "the openpi-client episode failed ({})", out.status);
    assert!(stdout.contains("openpi-client episode: 20 steps"), "{stdout}");

    let term = Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    assert!(term.success());
    let rest: Vec<String> = log.map_while(|l| l.ok()).collect();
    let status = child.wait().unwrap();
    assert!(status.success(), "sgwam serve exited with {status} after SIGTERM:\n{}", rest.join("\n"));
    assert!(rest.iter().any(|l| l.contains("stopped after 21 requests")), "{rest:?}");
}
