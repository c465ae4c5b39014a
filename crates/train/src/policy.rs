//! The behaviour-cloning policy and Flare fusion of a 3-frame history.
//!
//! The policy is CortexBench's (mjrl's `BatchNormMLP`): BatchNorm1d on its input, then
//! linear layers with hidden widths (256, 256, 256) and ReLU, a linear output of the
//! action size (no squashing: actions are regressed with MSE as recorded).
//!
//! Its initialisation ([`PolicyInit::Mjrl`], the protocol's): the linear layers as
//! PyTorch's `nn.Linear`, then mjrl multiplies `list(model.parameters())[-2:]` by 0.01.
//! Its comment says "only last layer", but `FCNetworkWithBatchNorm` registers its
//! `fc_layers` before `input_batchnorm`, so the last two parameters are the input
//! BatchNorm's weight and bias: the policy starts with γ = 0.01 (β stays 0) and the
//! output layer as PyTorch made it. The harness does what the code does.
//!
//! Flare fusion of the features `e0, e1, e2` of frames `t−2, t−1, t` is
//! `[e1 − e0, e2 − e1, e2]`, with the proprio of step `t` appended where the domain has
//! one. At an episode's start the history is padded by repeating its first frame.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};
use tch::{nn, nn::Module, nn::ModuleT, Tensor};

/// Frames per history.
pub const HISTORY: usize = coinbench_core::protocol::HISTORY;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyConfig {
    /// Width of one frame's encoder feature.
    pub feature_dim: i64,
    /// 0 where the domain has no proprio.
    pub proprio_dim: i64,
    pub action_dim: i64,
    pub hidden: Vec<i64>,
    /// How the parameters start. Checkpoints written before the setting existed were
    /// made with PyTorch's defaults.
    #[serde(default = "PolicyInit::torch")]
    pub init: PolicyInit,
}

/// How the policy's parameters start.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PolicyInit {
    /// mjrl's `BatchNormMLP` (CortexBench): PyTorch's defaults, then the input
    /// BatchNorm's weight and bias × [`MJRL_INIT_SCALE`].
    #[default]
    Mjrl,
    /// PyTorch's defaults (`nn.Linear`, BatchNorm γ = 1, β = 0).
    Torch,
}

/// The factor mjrl's `BatchNormMLP.__init__` multiplies its last two parameters by.
pub const MJRL_INIT_SCALE: f64 = 0.01;

impl PolicyInit {
    fn torch() -> Self {
        PolicyInit::Torch
    }
}

impl PolicyConfig {
    /// The paper's policy: hidden (256, 256, 256), mjrl's initialisation.
    pub fn new(feature_dim: i64, proprio_dim: i64, action_dim: i64) -> Self {
        PolicyConfig { feature_dim, proprio_dim, action_dim, hidden: vec![256, 256, 256], init: PolicyInit::Mjrl }
    }

    pub fn with_init(self, init: PolicyInit) -> Self {
        PolicyConfig { init, ..self }
    }

    /// Width of the fused input: 3 feature blocks plus proprio.
    pub fn input_dim(&self) -> i64 {
        HISTORY as i64 * self.feature_dim + self.proprio_dim
    }
}

/// BatchNorm1d → (Linear → ReLU) × hidden → Linear.
#[derive(Debug)]
pub struct Policy {
    config: PolicyConfig,
    input_norm: nn::BatchNorm,
    layers: Vec<nn::Linear>,
}

impl Policy {
    /// Creates the policy's variables under `path` (`input_norm`, `fc0` … `fcN`).
    pub fn new(path: &nn::Path, config: PolicyConfig) -> Self {
        let input_norm = nn::batch_norm1d(
            path / "input_norm",
            config.input_dim(),
            coinbench_models::layers::torch_batch_norm_config(),
        );
        let mut widths = vec![config.input_dim()];
        widths.extend(&config.hidden);
        widths.push(config.action_dim);
        let layers = widths
            .windows(2)
            .enumerate()
            // CortexBench's policy is PyTorch `nn.Linear`s with their default initialisation.
            .map(|(i, w)| coinbench_models::layers::torch_linear(path / format!("fc{i}"), w[0], w[1]))
            .collect();
        if config.init == PolicyInit::Mjrl {
            coinbench_models::no_grad(|| {
                for param in [input_norm.ws.as_ref(), input_norm.bs.as_ref()].into_iter().flatten() {
                    let _ = param.shallow_clone().g_mul_scalar_(MJRL_INIT_SCALE);
                }
            });
        }
        Policy { config, input_norm, layers }
    }

    pub fn config(&self) -> &PolicyConfig {
        &self.config
    }

    /// Actions for fused inputs `N × input_dim`. `train` selects batch statistics
    /// (and updates the running ones) in the input BatchNorm.
    pub fn forward_t(&self, fused: &Tensor, train: bool) -> Tensor {
        let mut x = self.input_norm.forward_t(fused, train);
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(&x);
            if i < last {
                x = x.relu();
            }
        }
        x
    }
}

/// Flare fusion: `features` is `N × 3 × D` (oldest first), `proprio` `N × P`.
/// Returns `N × (3D + P)` = `[e1 − e0, e2 − e1, e2, proprio]`.
pub fn flare_fuse(features: &Tensor, proprio: Option<&Tensor>) -> Tensor {
    let e0 = features.select(1, 0);
    let e1 = features.select(1, 1);
    let e2 = features.select(1, 2);
    let mut parts = vec![&e1 - &e0, &e2 - &e1, e2];
    if let Some(p) = proprio {
        if p.size()[1] > 0 {
            parts.push(p.to_kind(parts[0].kind()));
        }
    }
    Tensor::cat(&parts, 1)
}

/// Global rows of the frames `t−2, t−1, t` for the step at global row `t_global` of an
/// episode starting at `episode_start`, clamped to the start (so the first frame repeats).
pub fn history_indices(episode_start: usize, t_global: usize) -> [usize; HISTORY] {
    debug_assert!(t_global >= episode_start);
    [t_global.saturating_sub(2).max(episode_start), t_global.saturating_sub(1).max(episode_start), t_global]
}

/// Per-environment history of the last 3 frame features, for evaluation: after a reset
/// the first feature fills the whole history, as in training.
#[derive(Debug)]
pub struct FrameHistory {
    envs: Vec<VecDeque<Tensor>>,
}

impl FrameHistory {
    pub fn new(num_envs: usize) -> Self {
        FrameHistory { envs: (0..num_envs).map(|_| VecDeque::with_capacity(HISTORY)).collect() }
    }

    pub fn num_envs(&self) -> usize {
        self.envs.len()
    }

    /// Forgets env `env`'s history (call at its episode's start).
    pub fn reset(&mut self, env: usize) {
        self.envs[env].clear();
    }

    pub fn reset_all(&mut self) {
        self.envs.iter_mut().for_each(VecDeque::clear);
    }

    /// Adds env `env`'s newest feature (`D`) and returns its history, `3 × D`.
    pub fn push(&mut self, env: usize, feature: &Tensor) -> Tensor {
        let history = &mut self.envs[env];
        if history.is_empty() {
            for _ in 0..HISTORY - 1 {
                history.push_back(feature.shallow_clone());
            }
        } else if history.len() == HISTORY {
            history.pop_front();
        }
        history.push_back(feature.shallow_clone());
        Tensor::stack(&history.iter().collect::<Vec<_>>(), 0)
    }

    /// Adds one feature per env (`num_envs × D`, row i for env i) and returns all
    /// histories, `num_envs × 3 × D`, ready for [`flare_fuse`].
    pub fn push_all(&mut self, features: &Tensor) -> Tensor {
        assert_eq!(features.size()[0] as usize, self.envs.len(), "one feature row per env");
        let histories: Vec<Tensor> =
            (0..self.envs.len()).map(|env| self.push(env, &features.get(env as i64))).collect();
        Tensor::stack(&histories, 0)
    }
}
