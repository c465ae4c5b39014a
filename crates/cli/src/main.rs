//! `coinbench`: the command line. Each subcommand lives in the `cmd_*` module of
//! its concern; this file only dispatches.

use clap::{Parser, Subcommand};
use coinbench_core::progress;

mod cmd_analyze;
mod cmd_bench;
mod cmd_bench_chunk;
mod cmd_bench_gpu;
mod cmd_bench_model;
mod cmd_demo_sets;
mod cmd_doctor;
mod cmd_experts;
mod cmd_models;
mod cmd_regress;
mod cmd_report;
mod cmd_run;
mod cmd_sim;
mod cmd_sweep;
mod cmd_weights;
mod malloc;
mod regress_eval;

#[cfg(test)]
mod docs_check;

#[derive(Parser)]
#[command(
    name = "coinbench",
    version,
    about = "Visuo-motor BC on pretrained ViTs, with and without the Convolution Injector"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
    #[command(flatten)]
    verbosity: Verbosity,
    /// Where models are built: auto (CUDA device 0 when libtorch sees one, else the CPU),
    /// cpu, cuda or cuda:N; given anywhere on the command line.
    #[arg(long, global = true, default_value = "auto", value_name = "auto|cpu|cuda[:N]")]
    device: String,
    /// Never download: named weights (`--weights vc1-vit-b16`) must already be in the
    /// cache (also COINBENCH_OFFLINE=1); given anywhere on the command line.
    #[arg(long, global = true)]
    offline: bool,
}

/// How much every command says on stderr; given anywhere on the command line.
#[derive(clap::Args)]
struct Verbosity {
    /// No progress bars and no informational lines on stderr (errors and warnings still print).
    #[arg(long, short, global = true, conflicts_with = "verbose")]
    quiet: bool,
    /// Besides the progress bars, a line per trained epoch (loss, learning rates, seconds,
    /// samples/s), per evaluated episode (seed, score, return, steps) and per demo episode.
    #[arg(long, short, global = true)]
    verbose: bool,
}

impl Verbosity {
    fn level(&self) -> progress::Level {
        match (self.quiet, self.verbose) {
            (true, _) => progress::Level::Quiet,
            (_, true) => progress::Level::Verbose,
            _ => progress::Level::Normal,
        }
    }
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
    /// Expert demonstrations: generate, import, fetch a public set, inspect.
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
    /// Named pretrained checkpoints: list, fetch, add, verify (docs/weights.md).
    #[command(subcommand)]
    Weights(cmd_weights::WeightsCommand),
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
            std::process::exit(CLOSED_STDOUT_EXIT_CODE);
        }
        default_hook(info)
    }));
}

fn main() {
    // Before anything touches CUDA (choose_device below counts the GPUs), while one thread
    // runs: cuBLAS reads it once, at its first handle, and deterministic runs need it.
    coinbench_sim::torch_state::require_cublas_workspace();
    malloc::keep_freed_memory();
    exit_quietly_on_a_closed_stdout();
    let cli = Cli::parse();
    progress::set_level(cli.verbosity.level());
    if cli.offline {
        // Read where named weights are resolved, and by the workers this process starts.
        std::env::set_var("COINBENCH_OFFLINE", "1");
    }
    if let Err(err) = coinbench_run::job::choose_device(&cli.device) {
        eprintln!("error: {err:#}");
        std::process::exit(1);
    }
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
        Command::Sweep(a) => a.run(&cli.device),
        Command::Weights(c) => c.run(),
    };
    if let Err(err) = result {
        eprintln!("error: {err:#}");
        std::process::exit(ERROR_EXIT_CODE);
    }
}

/// The exit code of a command that failed with an error. The others: 2, a bad command
/// line (clap's); [`cmd_regress::REGRESSION_EXIT_CODE`]; [`CLOSED_STDOUT_EXIT_CODE`].
const ERROR_EXIT_CODE: i32 = 1;

/// The status a shell gives a tool that SIGPIPE ended (128 + 13).
const CLOSED_STDOUT_EXIT_CODE: i32 = 141;

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    /// Every argument of every command, hidden ones included, with the path to it, that
    /// has no help line (clap's own --help and --version aside).
    fn undocumented(command: &clap::Command, path: &str, found: &mut Vec<String>) {
        let path = format!("{path} {}", command.get_name());
        for arg in command.get_arguments() {
            let own = ["help", "version"].contains(&arg.get_id().as_str());
            if !own && arg.get_help().is_none() {
                found.push(format!("{path} {}", arg.get_id()));
            }
        }
        for sub in command.get_subcommands().filter(|s| s.get_name() != "help") {
            if sub.get_about().is_none() {
                found.push(format!("{path} {} (the command itself)", sub.get_name()));
            }
            undocumented(sub, &path, found);
        }
    }

    #[test]
    fn every_argument_of_every_command_has_a_help_line() {
        Cli::command().debug_assert();
        let mut found = Vec::new();
        undocumented(&Cli::command(), "", &mut found);
        assert!(found.is_empty(), "arguments without a help line:\n{}", found.join("\n"));
    }

    #[test]
    fn quiet_and_verbose_reach_every_command_and_exclude_each_other() {
        let cli = Cli::try_parse_from(["coinbench", "tasks", "--quiet"]).unwrap();
        assert_eq!(cli.verbosity.level(), progress::Level::Quiet);
        let cli = Cli::try_parse_from(["coinbench", "-v", "demos", "inspect", "dmc-reacher-easy"]).unwrap();
        assert_eq!(cli.verbosity.level(), progress::Level::Verbose);
        let both = Cli::try_parse_from(["coinbench", "eval", "dmc-reacher-easy", "-q", "-v"]);
        assert_eq!(both.err().map(|e| e.exit_code()), Some(2));
    }
}
