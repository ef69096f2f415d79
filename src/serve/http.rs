//! The HTTP side of the port: every connection starts with an HTTP request; a WebSocket upgrade
//! goes on to tungstenite, `GET /healthz` is answered here (200, or 503 once the policy has
//! panicked), anything else gets 426. The request head is read here, so the WebSocket handshake
//! reads it again from [`Replay`].

use std::io::{self, Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

/// A request head longer than this is refused.
const MAX_HEAD_BYTES: usize = 16 * 1024;
/// A client that has not sent its whole request head within this is dropped.
const HEAD_TIMEOUT: Duration = Duration::from_secs(10);

/// What the first request on a connection asks for.
#[derive(Debug, PartialEq)]
pub enum Request {
    WebSocket,
    Health,
    Other { method: String, path: String },
}

/// Reads the request head (up to the blank line) from `stream` within [`HEAD_TIMEOUT`] in all
/// (not per read: a byte every few seconds does not hold a thread); returns the bytes read and
/// what the request is.
pub fn read_head(stream: &mut TcpStream) -> io::Result<(Vec<u8>, Request)> {
    let deadline = Instant::now() + HEAD_TIMEOUT;
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(io::Error::new(io::ErrorKind::TimedOut, "no complete request head in time"));
        }
        stream.set_read_timeout(Some(left))?;
        let n = stream.read(&mut chunk)?;
        if n == 0 {
            return Err(io::Error::new(io::ErrorKind::UnexpectedEof, "connection closed before the request head ended"));
        }
        buf.extend_from_slice(&chunk[..n]);
        let mut headers = [httparse::EMPTY_HEADER; 64];
        let mut req = httparse::Request::new(&mut headers);
        match req.parse(&buf) {
            Ok(httparse::Status::Complete(_)) => {
                let path = req.path.unwrap_or("");
                let upgrade =
                    req.headers.iter().any(|h| h.name.eq_ignore_ascii_case("upgrade") && h.value.eq_ignore_ascii_case(b"websocket"));
                let kind = if path.split('?').next() == Some("/healthz") && req.method == Some("GET") && !upgrade {
                    Request::Health
                } else if upgrade {
                    Request::WebSocket
                } else {
                    Request::Other { method: req.method.unwrap_or("").to_string(), path: path.to_string() }
                };
                return Ok((buf, kind));
            }
            Ok(httparse::Status::Partial) if buf.len() < MAX_HEAD_BYTES => continue,
            Ok(httparse::Status::Partial) => return Err(io::Error::new(io::ErrorKind::InvalidData, "request head too long")),
            Err(e) => return Err(io::Error::new(io::ErrorKind::InvalidData, format!("bad HTTP request: {e}"))),
        }
    }
}

/// Writes a small plain-text HTTP response and ends it.
pub fn respond(stream: &mut TcpStream, status: &str, body: &str) -> io::Result<()> {
    let head = format!("HTTP/1.1 {status}\r\nContent-Type: text/plain\r\nContent-Length: {}\r\nConnection: close\r\n\r\n", body.len());
    stream.write_all(head.as_bytes())?;
    stream.write_all(body.as_bytes())?;
    stream.flush()
}

/// A stream that first yields bytes already read from it.
pub struct Replay {
    pending: io::Cursor<Vec<u8>>,
    pub stream: TcpStream,
}

impl Replay {
    pub fn new(read: Vec<u8>, stream: TcpStream) -> Replay {
        Replay { pending: io::Cursor::new(read), stream }
    }
}

impl Read for Replay {
    fn read(&mut self, out: &mut [u8]) -> io::Result<usize> {
        if (self.pending.position() as usize) < self.pending.get_ref().len() {
            return self.pending.read(out);
        }
        self.stream.read(out)
    }
}

impl Write for Replay {
    fn write(&mut self, data: &[u8]) -> io::Result<usize> {
        self.stream.write(data)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.stream.flush()
    }
}
