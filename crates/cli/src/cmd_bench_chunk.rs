//! `coinbench bench chunk`: peak memory and step time against the exact chunked
//! backward's chunk size (`encoder_chunk`), one child process per size; and its hidden
//! child, `bench chunk-step`. On a GPU, `--chunks auto --batch 256 --steps 1` runs one
//! paper-preset step at full batch on the chunk that fits the free memory and prints the
//! CUDA peak (`make gpu-check`).

use anyhow::Result;
use clap::Args;
use coinbench_core::{paths, write_atomic, TaskSpec};
use coinbench_train::bench_chunk::{bench_chunks, chunk_step_run, ChunkBench, ChunkSetup};
use coinbench_train::trainer::Strategy;

/// A chunk setting on the command line: `auto` (the recipe's default: the fitting chunk
/// on CUDA, whole batches on the CPU), `whole` (never chunked) or frames per chunk.
fn parse_chunk(text: &str) -> Result<Option<usize>, String> {
    match text {
        "auto" => Ok(None),
        "whole" => Ok(Some(usize::MAX)),
        n => n
            .parse()
            .ok()
            .filter(|&n| n > 0)
            .map(Some)
            .ok_or_else(|| format!("`{n}` is not a chunk: give `auto`, `whole` or a number of frames (at least 1)")),
    }
}

/// Every chunk setting of a `--chunks` list.
pub fn parse_chunks(texts: &[String]) -> Result<Vec<Option<usize>>> {
    texts.iter().map(|t| parse_chunk(t).map_err(anyhow::Error::msg)).collect()
}

#[derive(Args)]
pub struct ChunkBenchArgs {
    /// The task whose action and proprio sizes shape the policy.
    #[arg(long, default_value = "metaworld-drawer-open")]
    task: String,
    /// Model id trained.
    #[arg(long, default_value = "vit-ti16")]
    model: String,
    /// `finetune` or `peft` (the encoder trains in both).
    #[arg(long, default_value = "finetune")]
    strategy: Strategy,
    /// Samples per step (3 frames each; the paper's is 256).
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Chunk settings, one child process each: `whole`, `auto` or frames per chunk.
    #[arg(long, value_delimiter = ',', default_value = "whole,8,16,24")]
    chunks: Vec<String>,
    /// Training steps per child (the median leaves the first out).
    #[arg(long, default_value_t = 4)]
    steps: usize,
}

impl ChunkBenchArgs {
    pub fn run(self, device: &str) -> Result<()> {
        let spec = TaskSpec::load(&self.task)?;
        let scratch = paths::results_dir().join("cache");
        let chunks = parse_chunks(&self.chunks)?;
        let setup = ChunkSetup {
            model: &self.model,
            strategy: self.strategy,
            batch: self.batch,
            steps: self.steps.max(1),
            device,
        };
        let bench = bench_chunks(&spec, &setup, &chunks, &scratch)?;
        print_chunks(&bench);
        let out = paths::bench_file("chunk");
        write_atomic(&out, serde_json::to_string_pretty(&bench)?.as_bytes())?;
        println!("wrote {}", out.display());
        Ok(())
    }
}

/// The table of `bench chunk` (and of `bench perf`'s chunk section).
pub fn print_chunks(bench: &ChunkBench) {
    println!(
        "exact chunked backward ({} {}, batch {} × 3 frames, on {}; one process per chunk size):",
        bench.strategy, bench.model, bench.batch, bench.device
    );
    for (p, ratio) in bench.points.iter().zip(&bench.step_time_vs_whole) {
        let chunk = p.chunk.map_or("whole batch".to_string(), |c| format!("chunks of {c} frames"));
        let cuda = p.cuda_peak_gb.map_or(String::new(), |g| format!(", CUDA peak {g:6.2} GB"));
        let cost = ratio.map_or(String::new(), |r| format!(" ({r:.2}× the whole batch's)"));
        println!(
            "  {chunk:<22} {} frames per step: peak RSS {:5.2} GB{cuda}, step {:.2} s median{cost}",
            p.frames_per_step, p.peak_rss_gb, p.median_step_s
        );
    }
    if let Some(mb) = bench.activation_mb_per_frame {
        println!("  activations: {mb:.1} MB per frame in a chunk (slope of the peak against the chunk)");
    }
}

#[derive(Args)]
pub struct ChunkStepArgs {
    /// The demo store the steps draw their batches from.
    #[arg(long, value_name = "DIR")]
    store: std::path::PathBuf,
    /// Model id trained.
    #[arg(long)]
    model: String,
    /// `finetune` or `peft`.
    #[arg(long)]
    strategy: Strategy,
    /// Samples per step.
    #[arg(long)]
    batch: usize,
    /// Frames per chunk: `auto`, `whole` or a number.
    #[arg(long, default_value = "auto")]
    chunk: String,
    /// Training steps.
    #[arg(long)]
    steps: usize,
}

impl ChunkStepArgs {
    pub fn run(self) -> Result<()> {
        let device = coinbench_run::job::default_device();
        let chunk = parse_chunk(&self.chunk).map_err(anyhow::Error::msg)?;
        let point = chunk_step_run(&self.store, &self.model, self.strategy, self.batch, chunk, self.steps, device)?;
        println!("{}", serde_json::to_string(&point)?);
        Ok(())
    }
}
