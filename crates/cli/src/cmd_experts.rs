//! `coinbench experts train|eval TASK`: the learned experts behind demo generation.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand};
use coinbench_core::{paths, TaskSpec};
use coinbench_experts::{learn, measure, record, ExpertFiles, LearnConfig};

#[derive(Subcommand)]
pub enum ExpertsCommand {
    /// Train a task's SAC expert from the recipe in its spec (reproducible from the seed;
    /// resumes from the checkpoint of an interrupted or shorter run of the same recipe).
    Train(TrainExpertArgs),
    /// Score a task's expert on held-out seeds and record it in results/experts.json.
    Eval(EvalExpertArgs),
}

#[derive(Args)]
pub struct TrainExpertArgs {
    /// Task id whose spec holds the expert's recipe (`expert_training`).
    #[arg(value_name = "TASK")]
    task: String,
    /// Policy steps (default: the spec's).
    #[arg(long)]
    steps: Option<usize>,
    /// Seed of the training (default: the spec's).
    #[arg(long)]
    seed: Option<u64>,
    /// SAC settings over the spec's, as JSON, e.g. '{"n_step": 3}' (for trying a recipe;
    /// a recipe that is kept goes into the spec's `expert_training.sac`).
    #[arg(long, value_parser = parse_settings)]
    sac: Option<serde_json::Map<String, serde_json::Value>>,
    /// Directory of the weights, card and checkpoint (default: envs/experts, where demo
    /// generation looks, with the checkpoint in results/checkpoints/experts).
    #[arg(long, value_name = "DIR")]
    out_dir: Option<PathBuf>,
    /// Policy steps between checkpoints (each at an episode's end).
    #[arg(long, default_value_t = coinbench_experts::CHECKPOINT_EVERY)]
    checkpoint_every: usize,
    /// Start over even where a checkpoint of this training exists (it is replaced).
    #[arg(long)]
    fresh: bool,
}

fn parse_settings(text: &str) -> Result<serde_json::Map<String, serde_json::Value>, String> {
    serde_json::from_str(text).map_err(|e| format!("not a JSON object of settings: {e}"))
}

#[derive(Args)]
pub struct EvalExpertArgs {
    /// Task id whose expert is scored.
    #[arg(value_name = "TASK")]
    task: String,
    /// Held-out episodes (seeds 20000 + k).
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    /// The experts file to add this task's entry to (default: RESULTS/experts.json).
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
}

impl ExpertsCommand {
    pub fn run(self) -> Result<()> {
        match self {
            ExpertsCommand::Train(a) => {
                let spec = TaskSpec::load(&a.task)?;
                if spec.expert != "sac" {
                    println!("{}: its expert `{}` is scripted; there is nothing to train", spec.id, spec.expert);
                    return Ok(());
                }
                let mut cfg = LearnConfig::of_spec(&spec)?;
                cfg.steps = a.steps.unwrap_or(cfg.steps);
                cfg.seed = a.seed.unwrap_or(cfg.seed);
                if let Some(settings) = &a.sac {
                    cfg.sac = cfg.sac.with(settings)?;
                }
                cfg.show_progress = coinbench_core::progress::show_bars();
                (cfg.checkpoint_every, cfg.fresh) = (a.checkpoint_every, a.fresh);
                let files = match &a.out_dir {
                    Some(dir) => ExpertFiles::in_dir(dir, &spec.id),
                    None => ExpertFiles::of(&spec.id),
                };
                let card = learn(&spec, &cfg, &files)?;
                println!(
                    "{}: kept the snapshot of step {} (selection score {:.1}); trained {} steps in {:.0} s -> {}",
                    spec.id,
                    card.best_step,
                    card.best_select_score,
                    card.steps,
                    card.wall_s,
                    files.weights.display()
                );
            }
            ExpertsCommand::Eval(a) => {
                let spec = TaskSpec::load(&a.task)?;
                let q = measure(&spec, a.episodes)?;
                let out = a.out.unwrap_or_else(|| paths::results_dir().join("experts.json"));
                record(&out, &q)?;
                println!(
                    "{}: expert `{}` scores {:.1} ± {:.1} ({}) over {} episodes from seed {} in {:.0} s -> {}",
                    spec.id,
                    q.expert,
                    q.mean,
                    q.std,
                    q.metric,
                    q.episodes,
                    q.first_seed,
                    q.wall_s,
                    out.display()
                );
            }
        }
        Ok(())
    }
}
