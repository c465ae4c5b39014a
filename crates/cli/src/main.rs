//! `coinbench`: the command line. Each subcommand lives in the `cmd_*` module of
//! its concern; this file only dispatches.

use clap::{Parser, Subcommand};

mod cmd_analyze;
mod cmd_bench;
mod cmd_bench_model;
mod cmd_doctor;
mod cmd_experts;
mod cmd_models;
mod cmd_regress;
mod cmd_report;
mod cmd_run;
mod cmd_sim;
mod cmd_sweep;
mod malloc;

#[derive(Parser)]
#[command(
    name = "coinbench",
    version,
    about = "Visuo-motor BC on pretrained ViTs, with and without the Convolution Injector"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Check this machine first: versions, CUDA, the renderer, threads, one env per domain, disk.
    Doctor(cmd_doctor::DoctorArgs),
    /// List the 12 tasks.
    Tasks(cmd_sim::TasksArgs),
    /// Render a task's first observation after reset(seed), as the policy sees it.
    Render(cmd_sim::RenderArgs),
    /// Every protocol fact the harness uses for a task, beside CortexBench's and its source.
    Protocol(cmd_run::ProtocolArgs),
    /// Parameter and MAC counts of a model, as JSON.
    Info(cmd_models::InfoArgs),
    /// Convert an official checkpoint (CLIP, MVP, VC-1, R3M, VIP, timm) to the harness's safetensors.
    Convert(cmd_models::ConvertArgs),
    /// Encoder features for images.
    Embed(cmd_models::EmbedArgs),
    /// The whole job: demos if missing, train and evaluate each seed, print the scores.
    Eval(cmd_run::EvalArgs),
    /// Train one seed, evaluated every 5 epochs as CortexBench does (after 6, 11, …, 100).
    Train(cmd_run::TrainArgs),
    /// Evaluate a saved checkpoint.
    Evaluate(cmd_run::EvaluateArgs),
    /// Expert demonstrations: generate, import, inspect.
    #[command(subcommand)]
    Demos(cmd_run::DemosCommand),
    /// The experts behind demo generation: train (SAC) and score them.
    #[command(subcommand)]
    Experts(cmd_experts::ExpertsCommand),
    /// The paper's tables and plots from results/runs.
    Tables(cmd_report::TablesArgs),
    /// A grid of runs from a sweep file, locally or as a Slurm job array; `status`, `resume`.
    Sweep(cmd_sweep::SweepArgs),
    /// Nightly regression of checkpoint scores against a baseline.
    Regress(cmd_regress::RegressArgs),
    /// What CoIn changes inside a ViT: Fourier amplitude, equivariance, attention rollout, compute.
    #[command(subcommand)]
    Analyze(cmd_analyze::AnalyzeCommand),
    /// Benchmarks (ratios against a baseline measured in the same run).
    #[command(subcommand)]
    Bench(cmd_bench::BenchCommand),
}

/// `coinbench tasks --json | head -1`: when the reader closes the pipe, stop quietly with
/// the status a shell gives a tool that SIGPIPE ended (128 + 13). Rust ignores SIGPIPE,
/// so the write fails and `println!` panics; the signal is not restored to its default
/// instead, because the simulator workers' pipes are written from this process too and
/// a dead worker must be reported, not end the process silently.
fn exit_quietly_on_a_closed_stdout() {
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let message = info
            .payload()
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| info.payload().downcast_ref::<&str>().copied())
            .unwrap_or("");
        if message.starts_with("failed printing to stdout") && message.contains("Broken pipe") {
            std::process::exit(141);
        }
        default_hook(info)
    }));
}

fn main() {
    malloc::keep_freed_memory();
    exit_quietly_on_a_closed_stdout();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Doctor(a) => a.run(),
        Command::Tasks(a) => a.run(),
        Command::Render(a) => a.run(),
        Command::Protocol(a) => a.run(),
        Command::Info(a) => a.run(),
        Command::Convert(a) => a.run(),
        Command::Embed(a) => a.run(),
        Command::Eval(a) => a.run(),
        Command::Train(a) => a.run(),
        Command::Evaluate(a) => a.run(),
        Command::Demos(c) => c.run(),
        Command::Experts(c) => c.run(),
        Command::Analyze(c) => c.run(),
        Command::Bench(c) => c.run(),
        Command::Tables(a) => a.run(),
        Command::Regress(a) => a.run(),
        Command::Sweep(a) => a.run(),
    };
    if let Err(err) = result {
        eprintln!("error: {err:#}");
        std::process::exit(1);
    }
}
