//! `coinbench bench sim|...`: benchmarks that print ratios against a baseline
//! measured in the same run, and write them under results/bench/.

use anyhow::Result;
use clap::{Args, Subcommand};
use coinbench_report::schema::write_atomic;
use coinbench_sim::bench::bench_task;
use coinbench_sim::protocol::FRAME_SIZE;
use coinbench_sim::{all_tasks, paths, RenderSettings, TaskSpec};

#[derive(Subcommand)]
pub enum BenchCommand {
    /// The simulator bridge: overhead over direct Python, and 1 vs 2 worker processes.
    Sim(SimBenchArgs),
}

impl BenchCommand {
    pub fn run(self) -> Result<()> {
        match self {
            BenchCommand::Sim(a) => a.run(),
        }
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
        let median = |mut v: Vec<f64>| {
            v.sort_by(|a, b| a.total_cmp(b));
            v[v.len() / 2]
        };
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
