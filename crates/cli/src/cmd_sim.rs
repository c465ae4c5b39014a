//! `coinbench tasks`, `coinbench render`: the simulator bridge from the command line.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use coinbench_core::protocol::{center_crop, CROP, FRAME_SIZE};
use coinbench_core::{all_tasks, RenderSettings, TaskSpec};
use coinbench_sim::TaskEnv;

/// Lists the 12 tasks with their domain, camera, horizon and metric.
#[derive(Args)]
pub struct TasksArgs {
    /// Print the specs as JSON instead of a table.
    #[arg(long)]
    json: bool,
}

impl TasksArgs {
    pub fn run(self) -> Result<()> {
        let tasks = all_tasks()?;
        if self.json {
            println!("{}", serde_json::to_string_pretty(&tasks)?);
            return Ok(());
        }
        println!(
            "{:<32} {:<10} {:<12} {:>7} {:>7} {:>8} {:<18} {:>6} {:>6}",
            "task", "domain", "camera", "horizon", "actions", "proprio", "metric", "evals", "demos"
        );
        for t in &tasks {
            println!(
                "{:<32} {:<10} {:<12} {:>7} {:>7} {:>8} {:<18} {:>6} {:>6}",
                t.id,
                t.domain.name(),
                t.camera.to_string(),
                t.horizon,
                t.action_dim,
                t.proprio.dim,
                t.metric.name(),
                t.eval_episodes,
                t.demos
            );
        }
        Ok(())
    }
}

/// Saves the first observation after `reset(SEED)` as the policy sees it (224×224 crop).
#[derive(Args)]
pub struct RenderArgs {
    /// Task id (see `coinbench tasks`).
    #[arg(value_name = "TASK")]
    task: String,
    /// The seed the env is reset with.
    #[arg(long, default_value_t = 100)]
    seed: u64,
    /// The PNG file to write.
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
    /// Shadows, reflections and multisampling off (the smoke preset's settings).
    #[arg(long)]
    fast: bool,
    /// Save the full 256×256 frame instead of the crop.
    #[arg(long)]
    full: bool,
}

impl RenderArgs {
    pub fn run(self) -> Result<()> {
        let spec = TaskSpec::load(&self.task)?;
        let render = if self.fast { RenderSettings::fast(FRAME_SIZE) } else { RenderSettings::full(FRAME_SIZE) };
        let mut env = TaskEnv::new(&spec, &render)?;
        env.reset(self.seed)?;
        let [h, w, _] = env.frame_shape();
        let (pixels, size) = if self.full {
            (env.pixels().to_vec(), (w, h))
        } else {
            (center_crop(env.pixels(), h, w, CROP), (CROP, CROP))
        };
        write_png(&self.out, &pixels, size.0, size.1)?;
        println!("{}: seed {} -> {} ({}×{})", spec.id, self.seed, self.out.display(), size.0, size.1);
        Ok(())
    }
}

pub fn write_png(path: &std::path::Path, rgb: &[u8], width: usize, height: usize) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    coinbench_core::write_atomic_with(path, false, |tmp| -> Result<()> {
        let file = std::fs::File::create(tmp).with_context(|| format!("creating {}", path.display()))?;
        let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), width as u32, height as u32);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        encoder.write_header()?.write_image_data(rgb)?;
        Ok(())
    })
}
