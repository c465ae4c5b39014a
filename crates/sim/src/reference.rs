//! A Python reference that stays up for a whole benchmark and answers one JSON line
//! per request, so that the Rust side and the reference can take turns measurement by
//! measurement. Measured as two blocks, one after the other, this machine's drift
//! (±40% within minutes) lands on one side only.

use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};

use anyhow::{bail, Context, Result};

use coinbench_core::paths;

pub struct ReferenceProcess {
    name: String,
    child: Child,
    requests: ChildStdin,
    replies: BufReader<ChildStdout>,
    /// The script's first line: what it runs on (versions, threads).
    pub about: serde_json::Value,
}

impl ReferenceProcess {
    /// Runs `script` with the venv's Python; `env` sets (`Some`) or removes (`None`)
    /// variables of the child. Waits for its first line.
    pub fn start(script: &Path, args: &[String], env: &[(&str, Option<String>)]) -> Result<ReferenceProcess> {
        let mut command = Command::new(paths::venv_python());
        for (key, value) in env {
            match value {
                Some(v) => command.env(key, v),
                None => command.env_remove(key),
            };
        }
        let mut child = command
            .arg(script)
            .args(args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .with_context(|| format!("cannot run {}", script.display()))?;
        let name = script.file_name().map_or("the reference".into(), |n| n.to_string_lossy().into_owned());
        let requests = child.stdin.take().context("the reference's stdin")?;
        let replies = BufReader::new(child.stdout.take().context("the reference's stdout")?);
        let mut reference = ReferenceProcess { name, child, requests, replies, about: serde_json::Value::Null };
        reference.about = reference.reply()?;
        Ok(reference)
    }

    /// Sends one request line and returns the answer line.
    pub fn ask(&mut self, request: &serde_json::Value) -> Result<serde_json::Value> {
        writeln!(self.requests, "{request}")?;
        self.requests.flush()?;
        self.reply()
    }

    /// `ask`, for the references that answer `{"seconds": …}`.
    pub fn seconds(&mut self, request: &serde_json::Value) -> Result<f64> {
        let reply = self.ask(request)?;
        reply["seconds"].as_f64().with_context(|| format!("{} answered {reply} (no \"seconds\")", self.name))
    }

    fn reply(&mut self) -> Result<serde_json::Value> {
        let mut line = String::new();
        if self.replies.read_line(&mut line)? == 0 {
            let status = self.child.wait()?;
            bail!("{} exited ({status}) without answering; its error is above", self.name);
        }
        serde_json::from_str(&line).with_context(|| format!("{} answered {line:?}", self.name))
    }
}

impl Drop for ReferenceProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
