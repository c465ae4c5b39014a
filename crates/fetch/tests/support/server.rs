//! A real HTTP/1.1 server on 127.0.0.1 for the download tests: serves files at paths the
//! test gives, honours Range (or ignores it, like some servers), drops a connection
//! halfway, answers 404, serves Google-Drive-style confirmation pages, stays silent, and
//! records every request it sees; and an HTTP CONNECT proxy that counts its tunnels.
//! Shared by the fetch and cli tests (`#[path]`), so that there is one such server.

#![allow(dead_code)]

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Listens on a free port of 127.0.0.1 and hands each connection to `handle` on a
/// thread of its own; returns the port.
fn listen(handle: impl Fn(TcpStream) + Send + Sync + 'static) -> u16 {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    let handle = Arc::new(handle);
    std::thread::spawn(move || {
        for stream in listener.incoming().flatten() {
            let handle = handle.clone();
            std::thread::spawn(move || handle(stream));
        }
    });
    port
}

/// What the server answers at one path.
#[derive(Clone)]
pub enum Route {
    /// The file; a `Range: bytes=N-` request gets 206 and the rest.
    File(Vec<u8>),
    /// The file, always whole with 200, whatever the Range (a server that ignores it).
    IgnoresRange(Vec<u8>),
    /// The first request gets the file's headers (whole length) and only its first
    /// `n` bytes before the connection closes; later requests are served as `File`.
    DropsAfter(Vec<u8>, usize),
    /// Sent in pieces with a pause after each: long enough for others to come meanwhile.
    Slow(Vec<u8>),
    /// Drive's confirmation page (text/html, no Content-Disposition) holding `html`.
    Page(String),
    /// The file as Drive sends it: with `Content-Disposition: attachment`.
    Attachment(Vec<u8>),
    /// A redirect to another path on this server.
    Redirect(String),
    /// Reads the request and never answers.
    Silent,
}

/// A request as the server saw it.
#[derive(Debug, Clone)]
pub struct Seen {
    pub path: String,
    pub range: Option<String>,
}

#[derive(Default)]
struct State {
    routes: HashMap<String, Route>,
    seen: Vec<Seen>,
    dropped: HashMap<String, bool>,
}

pub struct Server {
    pub port: u16,
    state: Arc<Mutex<State>>,
}

impl Server {
    pub fn start() -> Server {
        let state = Arc::new(Mutex::new(State::default()));
        let shared = state.clone();
        let port = listen(move |stream| serve(stream, &shared));
        Server { port, state }
    }

    /// `http://127.0.0.1:PORT`
    pub fn url(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    /// Serves `route` at `path` (with its query, if any: `/uc?export=download&id=X`).
    pub fn route(&self, path: &str, route: Route) {
        self.state.lock().unwrap().routes.insert(path.to_string(), route);
    }

    /// Every request seen so far, in order.
    pub fn seen(&self) -> Vec<Seen> {
        self.state.lock().unwrap().seen.clone()
    }

    /// How many requests asked for `path`.
    pub fn count(&self, path: &str) -> usize {
        self.seen().iter().filter(|s| s.path == path).count()
    }
}

fn serve(stream: TcpStream, state: &Mutex<State>) {
    let mut reader = BufReader::new(stream.try_clone().unwrap());
    let mut line = String::new();
    if reader.read_line(&mut line).is_err() {
        return;
    }
    let path = line.split_whitespace().nth(1).unwrap_or("/").to_string();
    let mut range = None;
    loop {
        let mut h = String::new();
        if reader.read_line(&mut h).unwrap_or(0) == 0 || h == "\r\n" {
            break;
        }
        if let Some((k, v)) = h.split_once(':') {
            if k.eq_ignore_ascii_case("range") {
                range = Some(v.trim().to_string());
            }
        }
    }
    let route = {
        let mut s = state.lock().unwrap();
        s.seen.push(Seen { path: path.clone(), range: range.clone() });
        let route = s.routes.get(&path).cloned();
        if let Some(Route::DropsAfter(bytes, n)) = &route {
            if s.dropped.insert(path.clone(), true).is_none() {
                Some(Route::DropsAfter(bytes.clone(), *n))
            } else {
                Some(Route::File(bytes.clone()))
            }
        } else {
            route
        }
    };
    let mut out = stream;
    let start = range.as_deref().and_then(|r| r.strip_prefix("bytes=")?.strip_suffix('-')?.parse::<usize>().ok());
    let _ = match route {
        None => write!(out, "HTTP/1.1 404 Not Found\r\nContent-Length: 9\r\nConnection: close\r\n\r\nnot found"),
        Some(Route::File(b)) => match start {
            Some(s) if s < b.len() => respond(
                &mut out,
                "206 Partial Content",
                &format!("Content-Range: bytes {s}-{}/{}\r\n", b.len() - 1, b.len()),
                &b[s..],
            ),
            Some(_) => respond(&mut out, "416 Range Not Satisfiable", "", b""),
            None => respond(&mut out, "200 OK", "", &b),
        },
        Some(Route::IgnoresRange(b)) => respond(&mut out, "200 OK", "", &b),
        Some(Route::DropsAfter(b, n)) => {
            let _ = write!(out, "HTTP/1.1 200 OK\r\nContent-Length: {}\r\nConnection: close\r\n\r\n", b.len());
            let _ = out.write_all(&b[..n]);
            let _ = out.flush();
            out.shutdown(std::net::Shutdown::Both)
        }
        Some(Route::Slow(b)) => {
            let _ = write!(out, "HTTP/1.1 200 OK\r\nContent-Length: {}\r\nConnection: close\r\n\r\n", b.len());
            for piece in b.chunks(b.len().div_ceil(5).max(1)) {
                let _ = out.write_all(piece);
                let _ = out.flush();
                std::thread::sleep(Duration::from_millis(60));
            }
            Ok(())
        }
        Some(Route::Page(html)) => {
            respond(&mut out, "200 OK", "Content-Type: text/html; charset=utf-8\r\n", html.as_bytes())
        }
        Some(Route::Attachment(b)) => respond(
            &mut out,
            "200 OK",
            "Content-Type: application/octet-stream\r\nContent-Disposition: attachment; filename=\"model.pt\"\r\n",
            &b,
        ),
        Some(Route::Redirect(to)) => respond(&mut out, "302 Found", &format!("Location: {to}\r\n"), b""),
        Some(Route::Silent) => {
            std::thread::sleep(Duration::from_secs(10));
            Ok(())
        }
    };
}

fn respond(out: &mut TcpStream, status: &str, headers: &str, body: &[u8]) -> std::io::Result<()> {
    write!(out, "HTTP/1.1 {status}\r\n{headers}Content-Length: {}\r\nConnection: close\r\n\r\n", body.len())?;
    out.write_all(body)?;
    out.flush()
}

/// An HTTP CONNECT proxy on 127.0.0.1 that tunnels to the target and counts the tunnels.
pub struct Proxy {
    pub port: u16,
    tunnels: Arc<Mutex<Vec<String>>>,
}

impl Proxy {
    pub fn start() -> Proxy {
        let tunnels = Arc::new(Mutex::new(Vec::new()));
        let shared = tunnels.clone();
        let port = listen(move |stream| tunnel(stream, &shared));
        Proxy { port, tunnels }
    }

    /// The targets (`host:port`) of the CONNECT requests seen so far.
    pub fn tunnels(&self) -> Vec<String> {
        self.tunnels.lock().unwrap().clone()
    }
}

fn tunnel(client: TcpStream, tunnels: &Mutex<Vec<String>>) {
    let mut reader = BufReader::new(client.try_clone().unwrap());
    let mut line = String::new();
    let _ = reader.read_line(&mut line);
    loop {
        let mut h = String::new();
        if reader.read_line(&mut h).unwrap_or(0) == 0 || h == "\r\n" {
            break;
        }
    }
    let target = line.split_whitespace().nth(1).unwrap_or_default().to_string();
    tunnels.lock().unwrap().push(target.clone());
    let Ok(upstream) = TcpStream::connect(&target) else { return };
    let mut client_w = client.try_clone().unwrap();
    let _ = client_w.write_all(b"HTTP/1.1 200 Connection established\r\n\r\n");
    let (mut up_r, mut up_w) = (upstream.try_clone().unwrap(), upstream);
    let to_upstream = std::thread::spawn(move || {
        let mut buf = reader.buffer().to_vec();
        let _ = up_w.write_all(&buf);
        buf.resize(1 << 16, 0);
        let mut inner = reader.into_inner();
        while let Ok(n) = inner.read(&mut buf) {
            if n == 0 || up_w.write_all(&buf[..n]).is_err() {
                break;
            }
        }
        let _ = up_w.shutdown(std::net::Shutdown::Write);
    });
    let _ = std::io::copy(&mut up_r, &mut client_w);
    let _ = client_w.shutdown(std::net::Shutdown::Both);
    let _ = to_upstream.join();
}
