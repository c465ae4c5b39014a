//! `coinbench analyze fourier|equivariance|rollout|compute`: what CoIn changes
//! inside a ViT, on the frames of a task's demo store (see coinbench_analysis).

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand};
use coinbench_analysis::equivariance::ShiftMode;
use coinbench_analysis::inputs::{caveats, frames_from_store, load_model, task_store, AnalysedModel, Frames};
use coinbench_analysis::rollout::Fusion;
use coinbench_analysis::{compute, default_out_dir, equivariance, fourier, rollout};

#[derive(Subcommand)]
pub enum AnalyzeCommand {
    /// Relative log amplitude of each layer's Fourier-transformed token map (0 to π).
    Fourier(FourierArgs),
    /// Pearson correlation of f(T(X)) and T(f(X)) per layer under diagonal shifts by whole patches.
    Equivariance(EquivarianceArgs),
    /// Attention rollout overlaid on a few frames per task (a PNG grid).
    Rollout(RolloutArgs),
    /// Parameters, MACs and batch-1 latency, laid out like the paper's ViT-Adapter table.
    Compute(ComputeArgs),
}

impl AnalyzeCommand {
    pub fn run(self) -> Result<()> {
        let written = match self {
            AnalyzeCommand::Fourier(a) => {
                let (models, frames, out) = a.inputs.load(16)?;
                fourier::run(&models, &frames, &out)?
            }
            AnalyzeCommand::Equivariance(a) => {
                let (models, frames, out) = a.inputs.load(16)?;
                let mode = if a.circular { ShiftMode::Circular } else { ShiftMode::Crop };
                equivariance::run(&models, &frames, &a.shifts, mode, &out)?
            }
            AnalyzeCommand::Rollout(a) => {
                let (models, frames, out) = a.inputs.load(4)?;
                rollout::run(&models, &frames, a.fusion.map(Fusion::from), a.keep, &out)?
            }
            AnalyzeCommand::Compute(a) => {
                let models = a.models.load()?;
                let out = a.models.out_dir();
                compute::run(&models, compute::Timing { runs: a.runs, warmup: a.warmup }, &out)?
            }
        };
        for path in written {
            println!("wrote {}", path.display());
        }
        Ok(())
    }
}

/// The models to compare.
#[derive(Args)]
pub struct ModelArgs {
    /// Model ids (vit-b16, vit-b16+coin, …) or checkpoint directories saved by training
    /// (results/checkpoints/…), which bring their own model and trained weights.
    #[arg(required = true, value_name = "MODEL")]
    models: Vec<String>,
    /// Weights of the model ids: a registry name (vc1-vit-b16, …; fetched on first use),
    /// clip:PATH, mvp:PATH, vc1:PATH, PATH.safetensors (from `coinbench convert`), or none (random initialisation, seed 0: the results then say
    /// nothing about pretrained models).
    #[arg(long, default_value = "none")]
    weights: String,
    /// Output directory (default: RESULTS/analysis).
    #[arg(long, value_name = "DIR")]
    out_dir: Option<PathBuf>,
}

impl ModelArgs {
    fn load(&self) -> Result<Vec<AnalysedModel>> {
        let device = coinbench_run::job::default_device();
        let models = self.models.iter().map(|m| load_model(m, &self.weights, device)).collect::<Result<Vec<_>>>()?;
        // Caveats are warnings about what the numbers mean: printed even with --quiet.
        for note in caveats(&models) {
            eprintln!("note: {note}");
        }
        Ok(models)
    }

    fn out_dir(&self) -> PathBuf {
        self.out_dir.clone().unwrap_or_else(default_out_dir)
    }
}

/// Models and the frames they are analysed on.
#[derive(Args)]
pub struct ImageArgs {
    #[command(flatten)]
    models: ModelArgs,
    /// Tasks whose demo frames are used (comma-separated; results are averaged over them).
    #[arg(long, value_delimiter = ',', default_value = "metaworld-drawer-open")]
    tasks: Vec<String>,
    /// The preset whose demo stores are read.
    #[arg(long, default_value = "smoke")]
    preset: String,
    /// Demo store directories to read instead of the tasks' stores (comma-separated).
    #[arg(long, value_delimiter = ',', value_name = "DIR")]
    demos: Vec<PathBuf>,
    /// Frames per task, spread evenly over the store (default: 16; rollout 4).
    #[arg(long)]
    images: Option<usize>,
}

impl ImageArgs {
    fn load(&self, default_images: usize) -> Result<(Vec<AnalysedModel>, Vec<Frames>, PathBuf)> {
        let stores = if self.demos.is_empty() {
            self.tasks.iter().map(|t| task_store(t, &self.preset)).collect::<Result<Vec<_>>>()?
        } else {
            self.demos.clone()
        };
        let count = self.images.unwrap_or(default_images);
        let frames = stores.iter().map(|dir| frames_from_store(dir, count)).collect::<Result<Vec<_>>>()?;
        Ok((self.models.load()?, frames, self.models.out_dir()))
    }
}

/// `analyze fourier`: the models and frames only.
#[derive(Args)]
pub struct FourierArgs {
    #[command(flatten)]
    inputs: ImageArgs,
}

#[derive(Args)]
pub struct EquivarianceArgs {
    #[command(flatten)]
    inputs: ImageArgs,
    /// Diagonal shifts, in whole patches (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "1,2,3")]
    shifts: Vec<i64>,
    /// Shift circularly and compare whole grids (default: the uncovered band is the
    /// mean colour and only the region both grids cover is compared).
    #[arg(long)]
    circular: bool,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum FusionArg {
    Max,
    Min,
    Mean,
}

impl From<FusionArg> for Fusion {
    fn from(f: FusionArg) -> Fusion {
        match f {
            FusionArg::Max => Fusion::Max,
            FusionArg::Min => Fusion::Min,
            FusionArg::Mean => Fusion::Mean,
        }
    }
}

#[derive(Args)]
pub struct RolloutArgs {
    #[command(flatten)]
    inputs: ImageArgs,
    /// How heads are fused (default: max, min for DMC tasks, as in the paper).
    #[arg(long, value_enum)]
    fusion: Option<FusionArg>,
    /// Fraction of pixels kept (the paper drops 90%).
    #[arg(long, default_value_t = 0.1)]
    keep: f64,
}

#[derive(Args)]
pub struct ComputeArgs {
    #[command(flatten)]
    models: ModelArgs,
    /// Timed runs (the median is reported); the paper's table deserves 50 or more on a quiet machine.
    #[arg(long, default_value_t = 10)]
    runs: usize,
    /// Untimed runs first.
    #[arg(long, default_value_t = 3)]
    warmup: usize,
}
