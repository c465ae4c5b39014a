//! `coinbench bench model`: encoder latency, throughput and forward+backward speed in
//! tch against the same models in PyTorch eager.
//!
//! The two sides take turns, round by round, on one machine: PyTorch runs in a child
//! process that stays up for the whole benchmark (`python/tools/ref_bench.py`) and
//! measures one round whenever asked. Measured as two blocks, one after the other,
//! the machine's drift (±40% here) landed on one side only and flipped ratios from
//! 0.85 to 1.15 between runs; each ratio is now the median of per-round ratios.

use std::io::{BufRead, BufReader, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};

use anyhow::{bail, Context, Result};
use coinbench_analysis::compute::{sync, timed};
use coinbench_models::{build_encoder, Encoder, ModelId};
use coinbench_sim::bench::median;
use serde::{Deserialize, Serialize};
use serde_json::json;
use tch::nn::OptimizerConfig;
use tch::{nn, Device, Kind, Tensor};

/// Latency (batch 1), throughput (batch 32) and forward+backward speed of
/// vit-b16, vit-b16+coin and vit-b16+vitadapter at 224, in tch and in PyTorch
/// eager measured in the same run; writes results/bench/model.json.
#[derive(clap::Args, Debug)]
pub struct BenchModelArgs {
    /// Fewer rounds (a smoke check of the benchmark itself).
    #[arg(long)]
    pub quick: bool,
    /// Comma-separated model ids.
    #[arg(long, default_value = "vit-b16,vit-b16+coin,vit-b16+vitadapter")]
    pub models: String,
    /// Intra-op threads for both tch and PyTorch (0: libtorch's default).
    #[arg(long, default_value_t = 0)]
    pub threads: i32,
    /// Batch of the forward+backward measurement.
    #[arg(long, default_value_t = 8)]
    pub train_batch: i64,
    /// Rounds per model: in each, tch and PyTorch measure once each, in turn.
    #[arg(long, default_value_t = 5)]
    pub rounds: usize,
    /// Output file [default: RESULTS/bench/model.json, like the other benchmarks].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Skip the PyTorch side (no ratios).
    #[arg(long)]
    pub no_torch: bool,
}

/// What one side measures in one round (the protocol with ref_bench.py).
#[derive(Debug, Clone, Copy, Serialize)]
struct Round {
    /// Batch-1 forwards, of which the median is the round's latency.
    latency_runs: usize,
    throughput_batch: i64,
    train_batch: i64,
}

/// One round's figures of one side.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
struct Speeds {
    latency_ms: f64,
    throughput_ips: f64,
    train_ips: f64,
}

impl Speeds {
    /// Per-figure medians over rounds.
    fn median_of(rounds: &[Speeds]) -> Speeds {
        let m = |f: fn(&Speeds) -> f64| median(rounds.iter().map(f).collect());
        Speeds { latency_ms: m(|s| s.latency_ms), throughput_ips: m(|s| s.throughput_ips), train_ips: m(|s| s.train_ips) }
    }

    /// Time ratios of `self` (tch) to `torch`, the same round's: ≤ 1 means tch is no slower.
    fn time_ratio(&self, torch: &Speeds) -> [f64; 3] {
        [self.latency_ms / torch.latency_ms, torch.throughput_ips / self.throughput_ips, torch.train_ips / self.train_ips]
    }
}

/// One model on the tch side, with its inputs.
struct TchModel {
    /// Only clears gradients (lr 0): libtorch's optimisers drop them (set to none), as
    /// PyTorch's side and the trainer do, rather than zeroing and then accumulating into them.
    grads: nn::Optimizer,
    encoder: Box<dyn Encoder>,
    single: Tensor,
    batch: Tensor,
    train_batch: Tensor,
    device: Device,
}

impl TchModel {
    fn new(id: &ModelId, round: &Round, device: Device) -> Result<TchModel> {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(device);
        let encoder = build_encoder(id, vs.root())?;
        let grads = nn::Sgd::default().build(&vs, 0.0)?;
        let opts = (Kind::Float, device);
        Ok(TchModel {
            single: Tensor::randn([1, 3, 224, 224], opts),
            batch: Tensor::randn([round.throughput_batch, 3, 224, 224], opts),
            train_batch: Tensor::randn([round.train_batch, 3, 224, 224], opts),
            grads,
            encoder,
            device,
        })
    }

    fn round(&mut self, round: &Round) -> Speeds {
        let device = self.device;
        let latency = tch::no_grad(|| {
            timed(round.latency_runs, 1, || {
                let _ = self.encoder.forward_t(&self.single, false);
                sync(device);
            })
        });
        let batch_time = tch::no_grad(|| {
            timed(1, 0, || {
                let _ = self.encoder.forward_t(&self.batch, false);
                sync(device);
            })
        });
        let train_time = timed(1, 0, || {
            self.grads.zero_grad();
            self.encoder.forward_t(&self.train_batch, true).square().mean(Kind::Float).backward();
            sync(device);
        });
        Speeds {
            latency_ms: latency * 1000.0,
            throughput_ips: round.throughput_batch as f64 / batch_time,
            train_ips: round.train_batch as f64 / train_time,
        }
    }
}

/// The PyTorch side: `ref_bench.py`, answering one JSON line per request.
struct TorchServer {
    child: Child,
    requests: ChildStdin,
    replies: BufReader<ChildStdout>,
    /// PyTorch's version and thread count, from its first line.
    about: serde_json::Value,
}

impl TorchServer {
    fn start(threads: i32, device: Device) -> Result<TorchServer> {
        let script = coinbench_sim::paths::python_dir().join("tools").join("ref_bench.py");
        let mut child = Command::new(coinbench_sim::paths::venv_python())
            .arg(&script)
            .args(["--threads", &threads.max(0).to_string()])
            .args(["--device", if device.is_cuda() { "cuda" } else { "cpu" }])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .with_context(|| format!("cannot run {}", script.display()))?;
        let requests = child.stdin.take().context("ref_bench.py's stdin")?;
        let replies = BufReader::new(child.stdout.take().context("ref_bench.py's stdout")?);
        let mut server = TorchServer { child, requests, replies, about: serde_json::Value::Null };
        server.about = server.reply()?;
        Ok(server)
    }

    fn reply(&mut self) -> Result<serde_json::Value> {
        let mut line = String::new();
        if self.replies.read_line(&mut line)? == 0 {
            let status = self.child.wait()?;
            bail!("ref_bench.py exited ({status}) without answering; its error is above");
        }
        serde_json::from_str(&line).with_context(|| format!("ref_bench.py answered {line:?}"))
    }

    fn round(&mut self, id: &ModelId, round: &Round) -> Result<Speeds> {
        let request = json!({ "model": id.to_string(), "round": round });
        writeln!(self.requests, "{request}")?;
        self.requests.flush()?;
        Ok(serde_json::from_value(self.reply()?)?)
    }
}

impl Drop for TorchServer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl BenchModelArgs {
    pub fn run(self) -> Result<()> {
        let rounds = if self.quick { 1 } else { self.rounds.max(1) };
        let round = Round { latency_runs: if self.quick { 2 } else { 3 }, throughput_batch: 32, train_batch: self.train_batch };
        if self.threads > 0 {
            tch::set_num_threads(self.threads);
        }
        let device = Device::cuda_if_available();
        let models: Vec<ModelId> = self.models.split(',').map(ModelId::parse).collect::<Result<_>>()?;
        for m in &models {
            if m.flavour != coinbench_models::Flavour::Timm || !m.is_vit() {
                bail!("bench model compares timm-layout ViTs with PyTorch; {m} is not one");
            }
        }
        let mut torch = if self.no_torch { None } else { Some(TorchServer::start(self.threads, device)?) };
        let mut results = serde_json::Map::new();
        for m in &models {
            let mut model = TchModel::new(m, &round, device)?;
            // A warm-up round on each side (allocator, lazy inits), then measured rounds
            // in alternating order, so that a drift within a round favours neither side.
            model.round(&round);
            if let Some(t) = torch.as_mut() {
                t.round(m, &round)?;
            }
            let (mut tch_rounds, mut torch_rounds, mut ratios) = (Vec::new(), Vec::new(), Vec::new());
            for r in 0..rounds {
                let mut torch_round = || torch.as_mut().map(|t| t.round(m, &round)).transpose();
                let ours_first = r % 2 == 0;
                let early = if ours_first { None } else { torch_round()? };
                let ours = model.round(&round);
                let theirs = if ours_first { torch_round()? } else { early };
                tch_rounds.push(ours);
                if let Some(theirs) = theirs {
                    ratios.push(ours.time_ratio(&theirs));
                    torch_rounds.push(theirs);
                }
            }
            let mut entry = json!({ "tch": Speeds::median_of(&tch_rounds) });
            if !ratios.is_empty() {
                let r = |i: usize| median(ratios.iter().map(|x| x[i]).collect());
                entry["torch"] = json!(Speeds::median_of(&torch_rounds));
                // tch time / PyTorch time, the median of the rounds' ratios.
                entry["time_ratio"] = json!({ "latency": r(0), "throughput": r(1), "train": r(2) });
                entry["train_ratio_by_round"] = json!(ratios.iter().map(|x| x[2]).collect::<Vec<_>>());
            }
            println!("{m}: {}", serde_json::to_string(&entry)?);
            results.insert(m.to_string(), entry);
        }
        let plain = results.get("vit-b16").and_then(|v| v["tch"]["latency_ms"].as_f64());
        let coin = results.get("vit-b16+coin").and_then(|v| v["tch"]["latency_ms"].as_f64());
        let report = json!({
            "device": if device.is_cuda() { "cuda" } else { "cpu" },
            "threads": tch::get_num_threads(),
            "quick": self.quick,
            "image_size": 224,
            "throughput_batch": round.throughput_batch,
            "train_batch": self.train_batch,
            "statistic": "median over rounds; ratios: median of per-round ratios",
            "rounds": rounds,
            "latency_runs_per_round": round.latency_runs,
            "torch": torch.as_ref().map_or(serde_json::Value::Null, |t| t.about.clone()),
            "models": results,
            "coin_latency_overhead": match (plain, coin) { (Some(p), Some(c)) => json!(c / p - 1.0), _ => serde_json::Value::Null },
        });
        let out = self.out.clone().unwrap_or_else(|| coinbench_sim::paths::results_dir().join("bench").join("model.json"));
        coinbench_report::schema::write_atomic(&out, serde_json::to_string_pretty(&report)?.as_bytes())?;
        println!("{}", serde_json::to_string_pretty(&report)?);
        eprintln!("wrote {}", out.display());
        Ok(())
    }
}
