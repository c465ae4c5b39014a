//! `coinbench bench sim|...`: benchmarks that print ratios against a baseline
//! measured in the same run, and write them under results/bench/.

use anyhow::Result;
use clap::{Args, Subcommand};
use coinbench_report::schema::write_atomic;
use coinbench_sim::bench::{bench_task, median};
use coinbench_sim::protocol::FRAME_SIZE;
use coinbench_sim::{all_tasks, paths, RenderSettings, TaskSpec};

#[derive(Subcommand)]
pub enum BenchCommand {
    /// The simulator bridge: overhead over direct Python, and 1 vs 2 worker processes.
    Sim(SimBenchArgs),
    /// Encoders: latency, throughput and training speed against PyTorch eager.
    Model(crate::cmd_models::BenchModelArgs),
    /// Evaluation and training throughput against the sequential and Python ways.
    Perf(PerfBenchArgs),
}

impl BenchCommand {
    pub fn run(self) -> Result<()> {
        match self {
            BenchCommand::Sim(a) => a.run(),
            BenchCommand::Perf(a) => a.run(),
            BenchCommand::Model(a) => a.run(),
        }
    }
}

/// Issue-7 benchmarks: evaluation env-steps/s of the pipelined vector against the
/// sequential batch-1 loop and a plain Python loop, the ideal bound, training
/// images/s against PyTorch eager, and the training run's peak memory.
#[derive(Args)]
pub struct PerfBenchArgs {
    #[arg(long, default_value = "metaworld-drawer-open")]
    task: String,
    #[arg(long, default_value = "vit-ti16")]
    model: String,
    /// Episodes in flight (one worker each).
    #[arg(long, default_value_t = 4)]
    episodes: usize,
    /// Policy steps per episode (caps the task's horizon).
    #[arg(long, default_value_t = 40)]
    horizon: usize,
    /// Repeats of each measurement (medians are reported).
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// Training batch (samples of 3 frames).
    #[arg(long, default_value_t = 16)]
    train_batch: usize,
}

impl PerfBenchArgs {
    pub fn run(self) -> Result<()> {
        use coinbench_train::bench::{bench_eval, bench_train};
        let mut spec = TaskSpec::load(&self.task)?;
        spec.horizon = spec.horizon.min(self.horizon);
        let render = RenderSettings::fast(FRAME_SIZE);
        let eval = bench_eval(&spec, &render, &self.model, self.episodes, self.repeats)?;
        println!("evaluation, {} × {} steps of {} with {} ({} repeats, medians):", eval.episodes, eval.horizon, eval.task, eval.model, eval.repeats);
        println!("  sequential batch-1 loop   {:8.2} env-steps/s", eval.sequential_steps_per_s);
        println!("  Python loop (PyTorch)     {:8.2} env-steps/s", eval.python_steps_per_s);
        println!("  pipelined vector          {:8.2} env-steps/s", eval.vector_steps_per_s);
        println!("  ideal bound               {:8.2} env-steps/s (sim {:.1} ms/step, model {:.1} ms/batch)", eval.ideal_steps_per_s, eval.sim_step_s * 1e3, eval.model_batch_s * 1e3);
        println!("  vector / sequential {:.2}× (target ≥ 1.8), vector / python {:.2}× (target ≥ 2), fraction of bound {:.2} (target ≥ 0.85)", eval.eval_vector_vs_sequential, eval.eval_vector_vs_python, eval.eval_fraction_of_bound);
        let train = bench_train(&self.model, self.train_batch, self.repeats.max(3), spec.action_dim, spec.proprio.dim)?;
        println!("training (finetune step, batch {} × 3 frames): tch {:.1} images/s, PyTorch {:.1} images/s, ratio {:.2} (target ≥ 1.0)", train.batch, train.rust_images_per_s, train.pytorch_images_per_s, train.train_vs_pytorch);
        let out = paths::results_dir().join("bench").join("perf.json");
        let json = serde_json::json!({
            "eval_vector_vs_sequential": eval.eval_vector_vs_sequential,
            "eval_vector_vs_python": eval.eval_vector_vs_python,
            "eval_fraction_of_bound": eval.eval_fraction_of_bound,
            "train_vs_pytorch": train.train_vs_pytorch,
            "train_peak_rss_gb": serde_json::Value::Null,
            "demo_store_gb": serde_json::Value::Null,
            "eval": eval,
            "train": train,
        });
        write_atomic(&out, serde_json::to_string_pretty(&json)?.as_bytes())?;
        println!("wrote {}", out.display());
        Ok(())
    }
}

#[derive(Args)]
pub struct SimBenchArgs {
    /// Tasks to measure (default: all 12).
    #[arg(long, value_delimiter = ',')]
    tasks: Option<Vec<String>>,
    /// Steps per measurement.
    #[arg(long, default_value_t = 60)]
    steps: usize,
    /// Measure with the simulators' full render quality instead of the smoke preset's.
    #[arg(long)]
    full_quality: bool,
}

impl SimBenchArgs {
    pub fn run(self) -> Result<()> {
        let specs: Vec<TaskSpec> = match &self.tasks {
            Some(ids) => ids.iter().map(|t| TaskSpec::load(t)).collect::<Result<_, _>>()?,
            None => all_tasks()?,
        };
        let render = if self.full_quality { RenderSettings::full(FRAME_SIZE) } else { RenderSettings::fast(FRAME_SIZE) };
        println!(
            "{:<32} {:>10} {:>10} {:>9} {:>9} {:>9} {:>10} {:>10} {:>7}",
            "task", "bridge ms", "python ms", "physics", "render", "overhead", "1 worker/s", "2 workers/s", "2 vs 1"
        );
        let mut rows = Vec::new();
        for spec in &specs {
            let b = bench_task(spec, &render, self.steps)?;
            println!(
                "{:<32} {:>10.2} {:>10.2} {:>9.2} {:>9.2} {:>8.1}% {:>10.1} {:>10.1} {:>6.2}×",
                b.task,
                b.bridge_step_ms,
                b.python_step_ms,
                b.python_physics_ms,
                b.python_render_ms,
                b.bridge_overhead * 100.0,
                b.vector1_steps_per_s,
                b.vector2_steps_per_s,
                b.vector2_vs_vector1
            );
            rows.push(b);
        }
        let overhead = median(rows.iter().map(|r| r.bridge_overhead).collect());
        let speedup = median(rows.iter().map(|r| r.vector2_vs_vector1).collect());
        println!("median bridge overhead {:.1}% (target ≤ 5%), median 2-worker speed-up {speedup:.2}× (target ≥ 1.6×)", overhead * 100.0);
        let out = paths::results_dir().join("bench").join("sim.json");
        let json = serde_json::json!({
            "render": render,
            "steps": self.steps,
            "median_bridge_overhead": overhead,
            "median_vector2_vs_vector1": speedup,
            "tasks": rows,
        });
        write_atomic(&out, serde_json::to_string_pretty(&json)?.as_bytes())?;
        println!("wrote {}", out.display());
        Ok(())
    }
}
