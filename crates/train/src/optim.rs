//! Parameter groups, layer-wise learning-rate decay, AdamW/Adam and the LR schedule.
//!
//! One AdamW ([`coinbench_models::adam::Adam`], whose moments a resume snapshot saves)
//! holds every trainable parameter of the encoder and the policy, each in a group with
//! its own learning rate and weight decay:
//!
//! * encoder parameter with layer id `l` (0 embeddings, `i + 1` block `i`, `depth + 1`
//!   the rest, from the role the encoder's builder recorded: `coinbench_models::roles`):
//!   `lr = encoder_lr · layer_decay^(depth + 1 − l)`, so block `i` gets
//!   `encoder_lr · layer_decay^(depth − i)`;
//! * weight decay `weight_decay` for encoder weights, 0 for norms and biases (rank ≤ 1)
//!   and for the tables the builder marks (class and positional embeddings, level
//!   embeddings, CoIn's γ);
//! * policy parameters: `policy_lr`, weight decay 0. AdamW with zero weight decay is
//!   exactly Adam, which is what the paper uses for the policy.
//!
//! Groups are assigned here from those roles and the parameters' ranks, and learning
//! rates are only ever set per group.
//!
//! The schedule ([`LrSchedule`]) is per optimiser step: linear warm-up over
//! `warmup_epochs` epochs' worth of steps, then a cosine decay to 0 at the last step
//! (or a constant rate when `cosine` is off). It scales the encoder groups only; the
//! policy's Adam keeps its constant rate (the paper schedules the encoder).

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use coinbench_models::adam::{Adam, AdamGroup, Gradients};
use coinbench_models::roles::{roles_of, ParamRole};
use coinbench_models::Encoder;
use serde::{Deserialize, Serialize};
use tch::{nn::VarStore, Tensor};

/// Every knob of the optimiser, including the paper's finetuning ablation
/// (`weight_decay` 0, `cosine` off, `layer_decay` 1.0 = off).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OptimConfig {
    /// Peak encoder rate (the paper's 1e-3; CLIP is finetuned at 1e-4, `Preset::clip_encoder_lr`).
    pub encoder_lr: f64,
    pub policy_lr: f64,
    /// 1.0 switches layer-wise decay off.
    pub layer_decay: f64,
    pub weight_decay: f64,
}

impl OptimConfig {
    /// The paper's values (ARCHITECTURE.md, Training recipe): encoder 1e-3, layer decay
    /// 0.75, weight decay 0.05; policy 1e-3. The one place they are written.
    pub fn paper() -> Self {
        OptimConfig { encoder_lr: 1e-3, policy_lr: 1e-3, layer_decay: 0.75, weight_decay: 0.05 }
    }
}

impl Default for OptimConfig {
    fn default() -> Self {
        Self::paper()
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Owner {
    Encoder,
    Policy,
}

impl Owner {
    pub fn name(self) -> &'static str {
        match self {
            Owner::Encoder => "encoder",
            Owner::Policy => "policy",
        }
    }
}

/// The learning rate and weight decay planned for one parameter.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ParamPlan {
    pub owner: Owner,
    pub name: String,
    /// `None` for policy parameters.
    pub layer_id: Option<usize>,
    /// Peak learning rate (before the schedule's factor).
    pub lr: f64,
    pub weight_decay: f64,
}

/// Plans the encoder's trainable parameters (those with `requires_grad`), named as in `vs`.
pub fn plan_encoder(encoder: &dyn Encoder, vs: &VarStore, cfg: &OptimConfig) -> Vec<(ParamPlan, Tensor)> {
    let depth = encoder.depth();
    let roles = roles_of(vs);
    let mut params: Vec<(String, Tensor)> = vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
    params.sort_by(|a, b| a.0.cmp(&b.0));
    params
        .into_iter()
        .map(|(name, tensor)| {
            let role = roles.get(&name).copied().unwrap_or(ParamRole::TOP);
            let layer_id = role.layer_id(depth);
            let lr = cfg.encoder_lr * cfg.layer_decay.powi((depth + 1 - layer_id) as i32);
            let wd = if role.decays(tensor.dim()) { cfg.weight_decay } else { 0.0 };
            (ParamPlan { owner: Owner::Encoder, name, layer_id: Some(layer_id), lr, weight_decay: wd }, tensor)
        })
        .collect()
}

/// Plans the policy's trainable parameters: `policy_lr`, no weight decay (Adam).
pub fn plan_policy(vs: &VarStore, cfg: &OptimConfig) -> Vec<(ParamPlan, Tensor)> {
    let mut params: Vec<(String, Tensor)> = vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
    params.sort_by(|a, b| a.0.cmp(&b.0));
    params
        .into_iter()
        .map(|(name, tensor)| {
            (ParamPlan { owner: Owner::Policy, name, layer_id: None, lr: cfg.policy_lr, weight_decay: 0.0 }, tensor)
        })
        .collect()
}

/// One parameter group.
#[derive(Clone, Debug, PartialEq)]
pub struct OptimGroup {
    pub owner: Owner,
    pub peak_lr: f64,
    pub weight_decay: f64,
    /// The rate in force now (peak × the owner's schedule factor).
    pub lr: f64,
    pub names: Vec<String>,
}

/// AdamW over parameter groups whose rates are set per group.
pub struct GroupedOptimizer {
    adam: Adam,
    groups: Vec<OptimGroup>,
    group_of: HashMap<(Owner, String), usize>,
}

impl std::fmt::Debug for GroupedOptimizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GroupedOptimizer").field("groups", &self.groups).finish()
    }
}

impl GroupedOptimizer {
    /// Puts each planned parameter into the group of its (owner, lr, weight decay).
    pub fn new(plans: Vec<(ParamPlan, Tensor)>) -> Result<Self> {
        if plans.is_empty() {
            bail!("nothing to optimise: no trainable parameters");
        }
        let mut groups: Vec<OptimGroup> = Vec::new();
        let mut group_of = HashMap::new();
        let mut params = Vec::with_capacity(plans.len());
        for (plan, tensor) in plans {
            let found = groups
                .iter()
                .position(|g| g.owner == plan.owner && g.peak_lr == plan.lr && g.weight_decay == plan.weight_decay);
            let index = match found {
                Some(i) => i,
                None => {
                    groups.push(OptimGroup {
                        owner: plan.owner,
                        peak_lr: plan.lr,
                        weight_decay: plan.weight_decay,
                        lr: plan.lr,
                        names: Vec::new(),
                    });
                    groups.len() - 1
                }
            };
            groups[index].names.push(plan.name.clone());
            // Owners' parameters may share a name (`encoder.x`, `policy.x` never clash, but
            // the state's keys carry the owner anyway).
            params.push((format!("{}.{}", plan.owner.name(), plan.name), tensor, index));
            group_of.insert((plan.owner, plan.name), index);
        }
        let adam_groups = groups.iter().map(|g| AdamGroup { lr: g.lr, weight_decay: g.weight_decay }).collect();
        Ok(GroupedOptimizer { adam: Adam::new(adam_groups, params)?, groups, group_of })
    }

    /// The optimiser for an encoder (its trainable parameters; `None` when it is frozen)
    /// and a policy.
    pub fn for_encoder_and_policy(
        encoder: Option<(&dyn Encoder, &VarStore)>,
        policy_vs: &VarStore,
        cfg: &OptimConfig,
    ) -> Result<Self> {
        let mut plans = Vec::new();
        if let Some((encoder, vs)) = encoder {
            plans.extend(plan_encoder(encoder, vs, cfg));
        }
        plans.extend(plan_policy(policy_vs, cfg));
        Self::new(plans)
    }

    pub fn groups(&self) -> &[OptimGroup] {
        &self.groups
    }

    /// The rate in force for a parameter, if it is optimised.
    pub fn lr_of(&self, owner: Owner, name: &str) -> Option<f64> {
        self.group_of.get(&(owner, name.to_string())).map(|&g| self.groups[g].lr)
    }

    pub fn weight_decay_of(&self, owner: Owner, name: &str) -> Option<f64> {
        self.group_of.get(&(owner, name.to_string())).map(|&g| self.groups[g].weight_decay)
    }

    /// Sets every group of `owner` to its peak rate times `factor`.
    pub fn set_lr_factor(&mut self, owner: Owner, factor: f64) -> Result<()> {
        for (i, g) in self.groups.iter_mut().enumerate() {
            if g.owner == owner {
                g.lr = g.peak_lr * factor;
                self.adam.set_lr(i, g.lr);
            }
        }
        Ok(())
    }

    /// The gradients of `loss` for the optimised parameters ([`Adam::gradients`]).
    pub fn gradients(&self, loss: &Tensor) -> Gradients {
        self.adam.gradients(loss)
    }

    /// The gradients of `loss`, and its gradient for the leaf `input` ([`Adam::gradients_and_input`]).
    pub fn gradients_and_input(&self, loss: &Tensor, input: &Tensor) -> (Gradients, Tensor) {
        self.adam.gradients_and_input(loss, input)
    }

    /// One step on `grads`.
    pub fn step_with(&mut self, grads: &Gradients) {
        self.adam.step_with(grads);
    }

    /// The gradients of `loss`, then one step on them.
    pub fn backward_step(&mut self, loss: &Tensor) {
        self.adam.backward_step(loss);
    }

    /// Number of parameter tensors optimised.
    pub fn num_params(&self) -> usize {
        self.group_of.len()
    }

    /// Optimiser steps taken since the run began (a restored state's count included).
    pub fn steps(&self) -> i64 {
        self.adam.steps()
    }

    /// Writes the moments and step count to `path` (safetensors), for a resume snapshot.
    pub fn save_state(&self, path: &Path) -> Result<()> {
        let state = self.adam.state(STATE_PREFIX);
        Tensor::write_safetensors(&state, path).with_context(|| format!("writing {}", path.display()))
    }

    /// Takes back the state [`GroupedOptimizer::save_state`] wrote; a state of other
    /// parameters (another model, another strategy) is refused by name.
    pub fn load_state(&mut self, path: &Path) -> Result<()> {
        let saved: HashMap<String, Tensor> = Tensor::read_safetensors(path)
            .with_context(|| format!("reading the optimiser state {}", path.display()))?
            .into_iter()
            .collect();
        let expected = 1 + 2 * self.num_params();
        anyhow::ensure!(
            saved.len() == expected,
            "{}: the optimiser state holds {} tensors, this run's optimiser {expected}",
            path.display(),
            saved.len()
        );
        self.adam.restore(&saved, STATE_PREFIX).with_context(|| format!("restoring {}", path.display()))
    }
}

/// The prefix of the optimiser's tensors in its state file.
const STATE_PREFIX: &str = "adamw";

/// Learning-rate factor per optimiser step: linear warm-up then cosine decay to 0
/// (or constant when `cosine` is off).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LrSchedule {
    pub warmup_steps: usize,
    pub total_steps: usize,
    pub cosine: bool,
}

impl LrSchedule {
    pub fn new(warmup_epochs: usize, epochs: usize, steps_per_epoch: usize, cosine: bool) -> Self {
        let total_steps = epochs * steps_per_epoch;
        LrSchedule { warmup_steps: (warmup_epochs * steps_per_epoch).min(total_steps), total_steps, cosine }
    }

    /// Factor for optimiser step `step` (0-based): `(step + 1) / warmup_steps` while
    /// warming up, then `½(1 + cos(π · progress))` over the remaining steps.
    pub fn factor(&self, step: usize) -> f64 {
        if step < self.warmup_steps {
            return (step + 1) as f64 / self.warmup_steps as f64;
        }
        if !self.cosine {
            return 1.0;
        }
        let span = self.total_steps.saturating_sub(self.warmup_steps);
        if span == 0 {
            return 1.0;
        }
        let progress = (step - self.warmup_steps) as f64 / span as f64;
        0.5 * (1.0 + (std::f64::consts::PI * progress.min(1.0)).cos())
    }
}
