//! The downloader against a real HTTP server (and proxy) on 127.0.0.1.

mod download;
#[path = "support/server.rs"]
mod server;

/// The tests take turns: the proxy test sets the process's proxy variables, which every
/// HTTP client built meanwhile would read.
pub static NET: std::sync::Mutex<()> = std::sync::Mutex::new(());
