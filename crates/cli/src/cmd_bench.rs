//! `coinbench bench sim|...`: benchmarks that print ratios against a baseline
//! measured in the same run, and write them under results/bench/.

use anyhow::Result;
use clap::{Args, Subcommand};
use coinbench_core::protocol::{CROP, FRAME_SIZE};
use coinbench_core::write_atomic;
use coinbench_core::{all_tasks, paths, RenderSettings, TaskSpec};
use coinbench_sim::bench::{bench_task, compare_viewport, median};

#[derive(Subcommand)]
pub enum BenchCommand {
    /// The simulator bridge: overhead over direct Python, and 1 vs 2 worker processes.
    Sim(SimBenchArgs),
    /// Encoders: latency, throughput and training speed against PyTorch eager.
    Model(crate::cmd_bench_model::BenchModelArgs),
    /// Evaluation and training throughput against the sequential and Python ways.
    Perf(PerfBenchArgs),
    /// Peak memory and step time against the exact chunked backward's chunk size.
    Chunk(crate::cmd_bench_chunk::ChunkBenchArgs),
    /// The child process of `bench chunk`: a few training steps at one chunk size, then
    /// one JSON line.
    #[command(hide = true)]
    ChunkStep(crate::cmd_bench_chunk::ChunkStepArgs),
    /// The GPU check (`make gpu-check`): CUDA parity of every encoder, training on CUDA,
    /// tch against PyTorch on CUDA, CoIn's latency, evaluation scaling; says so without a GPU.
    Gpu(crate::cmd_bench_gpu::GpuArgs),
    /// The child process of `bench perf`'s memory measurement: a few finetuning steps
    /// on a store, then one JSON line with this process's peak RSS.
    #[command(hide = true)]
    TrainMemory(TrainMemoryArgs),
}

#[derive(Args)]
pub struct TrainMemoryArgs {
    /// The demo store trained on.
    #[arg(long, value_name = "DIR")]
    store: std::path::PathBuf,
    /// Model id finetuned.
    #[arg(long)]
    model: String,
    /// Samples per optimiser step.
    #[arg(long)]
    batch: usize,
    /// Samples per forward/backward piece (default: whole batches).
    #[arg(long)]
    micro_batch: Option<usize>,
    /// Optimiser steps.
    #[arg(long)]
    steps: usize,
}

impl TrainMemoryArgs {
    fn run(self) -> Result<()> {
        let point = coinbench_train::bench::train_memory_run(
            &self.store,
            &self.model,
            self.batch,
            self.micro_batch,
            self.steps,
        )?;
        println!("{}", serde_json::to_string(&point)?);
        Ok(())
    }
}

impl BenchCommand {
    pub fn run(self) -> Result<()> {
        match self {
            BenchCommand::Sim(a) => a.run(),
            BenchCommand::Perf(a) => a.run(),
            BenchCommand::Gpu(a) => a.run(),
            BenchCommand::Model(a) => a.run(),
            BenchCommand::TrainMemory(a) => a.run(),
            BenchCommand::Chunk(a) => {
                a.run(&coinbench_train::trainer::device_name(coinbench_run::job::default_device()))
            }
            BenchCommand::ChunkStep(a) => a.run(),
        }
    }
}

/// Issue-7 benchmarks: evaluation env-steps/s of the pipelined vector against the
/// sequential batch-1 loop and a plain Python loop, the ideal bound, training
/// images/s against PyTorch eager, and the training run's peak memory.
#[derive(Args)]
pub struct PerfBenchArgs {
    /// The task whose envs are evaluated and whose spec sizes the policy.
    #[arg(long, default_value = "metaworld-drawer-open")]
    task: String,
    /// Model id of the encoder.
    #[arg(long, default_value = "vit-ti16")]
    model: String,
    /// Episodes in flight (one worker each).
    #[arg(long, default_value_t = 4)]
    episodes: usize,
    /// Policy steps per episode (caps the task's horizon).
    #[arg(long, default_value_t = 80)]
    horizon: usize,
    /// Repeats of each measurement (medians are reported).
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// Training batch (samples of 3 frames).
    #[arg(long, default_value_t = 16)]
    train_batch: usize,
    /// Training steps timed on each side, taking turns (the ratio is their median). One
    /// ViT-Ti/16 step of batch 16 takes about 3 s here; with 3 steps the median of three
    /// ratios moved between 0.94 and 1.07 from run to run.
    #[arg(long, default_value_t = 9)]
    train_steps: usize,
    /// The C allocator settings of the PyTorch training reference (`default`: PyTorch as
    /// a user runs it; `harness`: this process's settings, like for like).
    #[arg(long, value_enum, default_value_t = crate::malloc::TorchMalloc::Default)]
    torch_malloc: crate::malloc::TorchMalloc,
    /// Store sizes (frames) of the memory measurement: one training child per size.
    /// The default spans 0.3 to 3 GB of frames.
    #[arg(long, value_delimiter = ',', default_value = "2000,20000")]
    memory_frames: Vec<usize>,
    /// Finetuning steps per memory run (batches of the smoke preset's size).
    #[arg(long, default_value_t = 4)]
    memory_steps: usize,
    /// Samples per forward/backward piece in the micro-batched memory run.
    #[arg(long, default_value_t = 8)]
    memory_micro_batch: usize,
    /// Chunk sizes of the exact chunked backward's memory measurement (`bench chunk`,
    /// batches of `--train-batch`): `whole`, `auto` or frames per chunk.
    #[arg(long, value_delimiter = ',', default_value = "whole,8,16,24")]
    chunks: Vec<String>,
}

impl PerfBenchArgs {
    pub fn run(self) -> Result<()> {
        use coinbench_train::bench::{bench_eval, bench_train, bench_train_memory};
        let mut spec = TaskSpec::load(&self.task)?;
        spec.horizon = spec.horizon.min(self.horizon);
        let render = RenderSettings::fast(FRAME_SIZE);
        let eval = bench_eval(&spec, &render, &self.model, self.episodes, self.repeats)?;
        print_eval(&eval);
        let train = bench_train(
            &self.model,
            self.train_batch,
            self.train_steps.max(1),
            (spec.action_dim, spec.proprio.dim),
            &self.torch_malloc.child_env(),
        )?;
        print_train(&train);
        let batch = coinbench_run::preset::Preset::smoke().recipe.batch_size;
        let scratch = paths::results_dir().join("cache");
        let memory = bench_train_memory(
            &spec,
            &self.model,
            batch,
            self.memory_micro_batch,
            self.memory_steps,
            &self.memory_frames,
            &scratch,
        )?;
        println!(
            "training memory (finetune {}, batch {} × 3 frames, {} steps per run, one process per store):",
            memory.model, memory.batch, self.memory_steps
        );
        for p in &memory.points {
            let pieces = p.micro_batch.map_or("whole batches".to_string(), |m| format!("pieces of {m} samples"));
            println!(
                "  store {:6} frames {:6.2} GB, {pieces:<20} peak RSS {:5.2} GB",
                p.store_frames, p.store_gb, p.peak_rss_gb
            );
        }
        println!(
            "  model (weights, gradients, AdamW moments) {:.2} GB; limit 1.5 GB + model = {:.2} GB; peak {:.2} GB whole, {:.2} GB in pieces; {:+.3} GB of RSS per GB of store",
            memory.model_gb,
            1.5 + memory.model_gb,
            memory.train_peak_rss_gb,
            memory.train_peak_rss_gb_micro,
            memory.rss_gb_per_store_gb
        );
        let device = coinbench_train::trainer::device_name(coinbench_run::job::default_device());
        let strategy = coinbench_core::Strategy::Finetune;
        let chunk_sizes = crate::cmd_bench_chunk::parse_chunks(&self.chunks)?;
        let setup = coinbench_train::bench_chunk::ChunkSetup {
            model: &self.model,
            strategy,
            batch: self.train_batch,
            steps: 4,
            device: &device,
        };
        let chunks = coinbench_train::bench_chunk::bench_chunks(&spec, &setup, &chunk_sizes, &scratch)?;
        crate::cmd_bench_chunk::print_chunks(&chunks);
        let out = paths::bench_file("perf");
        let json = serde_json::json!({
            "eval_vector_vs_sequential": eval.eval_vector_vs_sequential,
            "eval_vector_vs_python": eval.eval_vector_vs_python,
            "eval_fraction_of_bound": eval.eval_fraction_of_bound,
            "train_vs_pytorch": train.train_vs_pytorch,
            "train_peak_rss_gb": memory.train_peak_rss_gb,
            "demo_store_gb": memory.demo_store_gb,
            "eval": eval,
            "train": train,
            // The C allocators of the two training sides (crates/cli/src/malloc.rs).
            "train_malloc": { "tch": crate::malloc::this_process(), "torch": self.torch_malloc.name() },
            "memory": memory,
            "chunks": chunks,
        });
        write_atomic(&out, serde_json::to_string_pretty(&json)?.as_bytes())?;
        println!("wrote {}", out.display());
        Ok(())
    }
}

#[derive(Args)]
pub struct SimBenchArgs {
    /// Tasks to measure, comma-separated (default: all 12).
    #[arg(long, value_delimiter = ',')]
    tasks: Option<Vec<String>>,
    /// Steps per measurement.
    #[arg(long, default_value_t = 60)]
    steps: usize,
    /// Runs of each measurement (their median is reported).
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// Measure with the simulators' full render quality instead of the smoke preset's.
    #[arg(long)]
    full_quality: bool,
    /// Instead: compare drawing only the centre 224×224 (`render.crop_viewport`) with
    /// rendering 256×256 and cropping, per task, at the smoke preset's render quality and
    /// at the simulators' full quality: the frames' differences and the step times
    /// (writes results/bench/viewport.json; --full-quality does not apply).
    #[arg(long)]
    compare_viewport: bool,
    /// Frames compared per task with --compare-viewport (a reset and the steps after it).
    #[arg(long, default_value_t = 5)]
    frames: usize,
}

impl SimBenchArgs {
    /// `--compare-viewport`: per task and render quality, how far drawing only the crop
    /// is from cropping the whole frame, and what it saves per step.
    fn compare_viewports(&self, specs: &[TaskSpec]) -> Result<()> {
        let mut qualities = serde_json::Map::new();
        for (name, render) in [("fast", RenderSettings::fast(FRAME_SIZE)), ("full", RenderSettings::full(FRAME_SIZE))] {
            println!("render quality {name}: {}", render.to_json());
            qualities.insert(name.into(), self.compare_viewports_at(specs, &render)?);
        }
        let out = paths::bench_file("viewport");
        let json = serde_json::json!({
            "crop_viewport": CROP,
            "frames": self.frames,
            "steps": self.steps,
            "repeats": self.repeats,
            "qualities": qualities,
        });
        write_atomic(&out, serde_json::to_string_pretty(&json)?.as_bytes())?;
        println!("wrote {}", out.display());
        Ok(())
    }

    /// [`Self::compare_viewports`] at one render quality: its table, and its record.
    fn compare_viewports_at(&self, specs: &[TaskSpec], render: &RenderSettings) -> Result<serde_json::Value> {
        println!(
            "{:<32} {:>12} {:>22} {:>9} {:>10} {:>10} {:>8} {:>10}",
            "task", "max |Δ| RGB", "mean |Δ| RGB", "differ", "1px off", "whole ms", "crop ms", "speed-up"
        );
        let mut rows = Vec::new();
        for spec in specs {
            let c = compare_viewport(spec, render, CROP, self.frames, self.steps, self.repeats)?;
            let d = &c.differences;
            println!(
                "{:<32} {:>12} {:>22} {:>8.3}% {:>10.2} {:>10.2} {:>8.2} {:>9.2}×",
                c.task,
                format!("{:?}", d.max_abs_diff),
                format!("{:.5?}", d.mean_abs_diff),
                d.share_differing * 100.0,
                d.mean_abs_diff_one_pixel_off.iter().sum::<f64>() / 3.0,
                c.render_then_crop_step_ms,
                c.crop_viewport_step_ms,
                c.speedup
            );
            rows.push(c);
        }
        let max = rows.iter().flat_map(|r| r.differences.max_abs_diff).max().unwrap_or(0);
        let mean = rows.iter().flat_map(|r| r.differences.mean_abs_diff).fold(0.0, f64::max);
        let speedup = median(rows.iter().map(|r| r.speedup).collect());
        println!(
            "largest difference {max} grey levels, largest per-channel mean {mean:.5}; median step speed-up {speedup:.2}×"
        );
        Ok(serde_json::json!({
            "render": render,
            "max_abs_diff": max,
            "largest_mean_abs_diff": mean,
            "median_speedup": speedup,
            "tasks": rows,
        }))
    }

    pub fn run(self) -> Result<()> {
        let specs: Vec<TaskSpec> = match &self.tasks {
            Some(ids) => ids.iter().map(|t| TaskSpec::load(t)).collect::<Result<_, _>>()?,
            None => all_tasks()?,
        };
        let render =
            if self.full_quality { RenderSettings::full(FRAME_SIZE) } else { RenderSettings::fast(FRAME_SIZE) };
        if self.compare_viewport {
            return self.compare_viewports(&specs);
        }
        println!(
            "{:<32} {:>10} {:>10} {:>9} {:>9} {:>9} {:>10} {:>10} {:>7} {:>11} {:>8}",
            "task",
            "bridge ms",
            "python ms",
            "physics",
            "render",
            "overhead",
            "1 worker/s",
            "2 workers/s",
            "2 vs 1",
            "1w 1thr/s",
            "2 vs it"
        );
        let mut rows = Vec::new();
        for spec in &specs {
            let b = bench_task(spec, &render, self.steps, self.repeats)?;
            println!(
                "{:<32} {:>10.2} {:>10.2} {:>9.2} {:>9.2} {:>8.1}% {:>10.1} {:>10.1} {:>6.2}× {:>11.1} {:>7.2}×",
                b.task,
                b.bridge_step_ms,
                b.python_step_ms,
                b.python_physics_ms,
                b.python_render_ms,
                b.bridge_overhead * 100.0,
                b.vector1_steps_per_s,
                b.vector2_steps_per_s,
                b.vector2_vs_vector1,
                b.vector1_one_render_thread_steps_per_s,
                b.vector2_vs_vector1_one_render_thread
            );
            rows.push(b);
        }
        let overhead = median(rows.iter().map(|r| r.bridge_overhead).collect());
        let speedup = median(rows.iter().map(|r| r.vector2_vs_vector1).collect());
        let speedup_one_thread = median(rows.iter().map(|r| r.vector2_vs_vector1_one_render_thread).collect());
        println!(
            "median bridge overhead {:.1}% (target ≤ 5%), median 2-worker speed-up {speedup:.2}× (target ≥ 1.6×)",
            overhead * 100.0
        );
        println!("median 2-worker speed-up over one worker with one render thread: {speedup_one_thread:.2}× (one worker alone rasterises on every core)");
        let out = paths::bench_file("sim");
        let json = serde_json::json!({
            "render": render,
            "steps": self.steps,
            "repeats": self.repeats,
            "median_bridge_overhead": overhead,
            "median_vector2_vs_vector1": speedup,
            "median_vector2_vs_vector1_one_render_thread": speedup_one_thread,
            "tasks": rows,
        });
        write_atomic(&out, serde_json::to_string_pretty(&json)?.as_bytes())?;
        println!("wrote {}", out.display());
        Ok(())
    }
}

/// `bench perf`'s training lines: the step against PyTorch, then its parts.
fn print_eval(eval: &coinbench_train::bench::EvalBench) {
    println!(
        "evaluation, {} × {} steps of {} with {} ({} repeats, medians):",
        eval.episodes, eval.horizon, eval.task, eval.model, eval.repeats
    );
    println!("  sequential batch-1 loop   {:8.2} env-steps/s", eval.sequential_steps_per_s);
    println!("  Python loop (PyTorch)     {:8.2} env-steps/s", eval.python_steps_per_s);
    println!("  pipelined vector          {:8.2} env-steps/s", eval.vector_steps_per_s);
    println!(
        "  ideal bound               {:8.2} env-steps/s (sim {:.1} ms per lockstep of the vector; model {:.1} ms/batch on 1 thread, {:.1} on all cores)",
        eval.ideal_steps_per_s,
        eval.sim_round_s * 1e3,
        eval.model_batch_s * 1e3,
        eval.model_batch_all_cores_s * 1e3
    );
    println!("  vector schedule: {} group(s), {} libtorch thread(s)", eval.vector_groups, eval.vector_torch_threads);
    println!("  vector / sequential {:.2}× (target ≥ 1.8), vector / python {:.2}× (target ≥ 2), fraction of bound {:.2} (target ≥ 0.85)", eval.eval_vector_vs_sequential, eval.eval_vector_vs_python, eval.eval_fraction_of_bound);
}

fn print_train(train: &coinbench_train::bench::TrainBench) {
    println!("training (finetune step, batch {} × 3 frames): tch {:.1} images/s, PyTorch {:.1} images/s, ratio {:.2} (target ≥ 1.0)", train.batch, train.rust_images_per_s, train.pytorch_images_per_s, train.train_vs_pytorch);
    for p in &train.parts {
        println!(
            "  {:<10} tch {:>7.1} ms, PyTorch {:>7.1} ms, PyTorch / tch {:.2}",
            p.part,
            p.tch_s * 1e3,
            p.pytorch_s * 1e3,
            p.pytorch_over_tch
        );
    }
    let ratios: Vec<String> = train.step_ratios.iter().map(|r| format!("{r:.2}")).collect();
    println!("  per step (PyTorch / tch, in order): {}", ratios.join(" "));
}
