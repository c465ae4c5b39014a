//! `coinbench`: the command line. Each subcommand lives in the `cmd_*` module of
//! its concern; this file only dispatches.

use clap::{Parser, Subcommand};

mod cmd_sim;

#[derive(Parser)]
#[command(name = "coinbench", version, about = "Visuo-motor BC on pretrained ViTs, with and without the Convolution Injector")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List the 12 tasks.
    Tasks(cmd_sim::TasksArgs),
    /// Render a task's first observation after reset(seed), as the policy sees it.
    Render(cmd_sim::RenderArgs),
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Tasks(a) => a.run(),
        Command::Render(a) => a.run(),
    };
    if let Err(err) = result {
        eprintln!("error: {err:#}");
        std::process::exit(1);
    }
}
