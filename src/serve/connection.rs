//! One client connection (its own thread): the HTTP request, then the WebSocket session of
//! openpi's protocol. A bad request gets a text frame and the session goes on; only an oversize
//! message ends it (its frames cannot be skipped), after the text frame and a 1009 close.

use std::net::TcpStream;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Sender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use rmpv::Value;
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tungstenite::{Message, WebSocket};

use super::http::{self, Replay, Request};
use super::observation::{observation, Expect};
use super::protocol::{self, f32_ndarray, map};
use super::worker::{Inferred, Job, Msg, Served};

/// How often an idle connection looks at the shutdown flag.
const POLL: Duration = Duration::from_millis(200);
/// A client that stops reading our replies for this long is dropped.
const WRITE_TIMEOUT: Duration = Duration::from_secs(30);

/// What every connection shares.
pub struct Shared {
    pub served: Served,
    pub image_size: (usize, usize),
    pub max_message_bytes: usize,
    pub jobs: Sender<Msg>,
    pub stopping: Arc<AtomicBool>,
    pub healthy: Arc<AtomicBool>,
    /// One message decoded at a time: a hostile message of tiny msgpack elements expands about
    /// 32× into decoded values, so this bounds that to one message's worth for the whole server.
    pub decode: Mutex<()>,
    pub requests: AtomicU64,
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Serves one accepted connection until the client leaves or the server stops.
pub fn serve(mut stream: TcpStream, shared: &Shared) {
    let peer = stream.peer_addr().map(|a| a.to_string()).unwrap_or_else(|_| "?".into());
    let _ = stream.set_nodelay(true);
    if stream.set_write_timeout(Some(WRITE_TIMEOUT)).is_err() {
        return;
    }
    let Ok((head, request)) = http::read_head(&mut stream) else { return };
    match request {
        Request::Health if shared.healthy.load(Ordering::SeqCst) => {
            let _ = http::respond(&mut stream, "200 OK", "ok\n");
            return;
        }
        Request::Health => {
            let _ = http::respond(&mut stream, "503 Service Unavailable", "the policy panicked; restart the server\n");
            return;
        }
        Request::Other { method, path } => {
            let body = format!("{method} {path}: sgwam serve speaks openpi's WebSocket protocol here; GET /healthz for health\n");
            let _ = http::respond(&mut stream, "426 Upgrade Required", &body);
            return;
        }
        Request::WebSocket => {}
    }
    let max = shared.max_message_bytes;
    let config = WebSocketConfig::default().max_message_size(Some(max)).max_frame_size(Some(max));
    let Ok(mut ws) = tungstenite::accept_with_config(Replay::new(head, stream), Some(config)) else { return };
    if ws.get_ref().stream.set_read_timeout(Some(POLL)).is_err() || ws.send(Message::binary(shared.served.metadata.clone())).is_err() {
        return;
    }
    eprintln!("sgwam serve: {peer} connected");
    let mut prev_total_ms = None;
    let mut served = 0u64;
    loop {
        let msg = match ws.read() {
            Ok(m) => m,
            Err(tungstenite::Error::Io(e)) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {
                if shared.stopping.load(Ordering::SeqCst) {
                    close(&mut ws, CloseCode::Away, "server shutting down");
                    break;
                }
                continue;
            }
            Err(tungstenite::Error::Capacity(e)) => {
                let text = format!("message too large ({e}); this server takes at most {max} bytes (--max-message-bytes)");
                let _ = ws.send(Message::text(text));
                close(&mut ws, CloseCode::Size, "message too large");
                break;
            }
            Err(_) => break,
        };
        let t = Instant::now();
        let reply = match msg {
            Message::Binary(bytes) => answer(&bytes, shared, prev_total_ms),
            Message::Text(_) => Message::text("expected a binary msgpack message (openpi protocol), got a text frame"),
            // Pings are answered by tungstenite; a close is answered on the next read.
            _ => continue,
        };
        if ws.send(reply).is_err() {
            break;
        }
        served += 1;
        prev_total_ms = Some(ms(t));
        if shared.stopping.load(Ordering::SeqCst) {
            close(&mut ws, CloseCode::Away, "server shutting down");
            break;
        }
    }
    eprintln!("sgwam serve: {peer} left after {served} replies");
}

/// Sends a close frame and waits briefly for the client's, reading and dropping whatever it was
/// still sending (closing a socket with unread data resets it, and the client might then lose
/// our last text frame).
fn close(ws: &mut WebSocket<Replay>, code: CloseCode, reason: &str) {
    if ws.close(Some(CloseFrame { code, reason: reason.to_string().into() })).is_err() {
        return;
    }
    let until = Instant::now() + Duration::from_secs(2);
    while Instant::now() < until {
        match ws.read() {
            Ok(_) => {}
            Err(tungstenite::Error::Io(e)) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
            Err(_) => return,
        }
    }
}

/// One request → one reply message (binary actions, or a text error).
fn answer(bytes: &[u8], shared: &Shared, prev_total_ms: Option<f64>) -> Message {
    let t = Instant::now();
    let expect = Expect { keys: &shared.served.keys, state_dim: shared.served.state_dim, image_size: shared.image_size };
    let obs = {
        let _one = shared.decode.lock().unwrap_or_else(|p| p.into_inner());
        protocol::decode(bytes).and_then(|v| observation(&v, &expect))
    };
    let obs = match obs {
        Ok(o) => o,
        Err(e) => return Message::text(e),
    };
    let decode_ms = ms(t);
    let (reply, answer) = mpsc::channel();
    let job = Job { obs, queued: Instant::now(), reply };
    if shared.jobs.send(Msg::Infer(job)).is_err() {
        return Message::text("the server is shutting down; request not run");
    }
    match answer.recv() {
        Ok(Ok(inferred)) => {
            shared.requests.fetch_add(1, Ordering::Relaxed);
            Message::binary(reply_bytes(&inferred, decode_ms, prev_total_ms))
        }
        Ok(Err(e)) => Message::text(e),
        Err(_) => Message::text("the policy worker stopped; request not run"),
    }
}

/// `{"actions": float32 [H, A], "server_timing": {"infer_ms", "queue_ms", "decode_ms",
/// "<stage>_ms".., "prev_total_ms"}}`.
fn reply_bytes(r: &Inferred, decode_ms: f64, prev_total_ms: Option<f64>) -> Vec<u8> {
    let stage_keys: Vec<String> = r.stages.iter().map(|(s, _)| format!("{s}_ms")).collect();
    let mut timing = vec![("infer_ms", Value::F64(r.infer_ms)), ("queue_ms", Value::F64(r.queue_ms)), ("decode_ms", Value::F64(decode_ms))];
    timing.extend(stage_keys.iter().zip(&r.stages).map(|(k, (_, v))| (k.as_str(), Value::F64(*v))));
    if let Some(p) = prev_total_ms {
        timing.push(("prev_total_ms", Value::F64(p)));
    }
    protocol::encode(&map(vec![("actions", f32_ndarray(&[r.horizon, r.action_dim], &r.actions)), ("server_timing", map(timing))]))
}
