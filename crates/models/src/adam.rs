//! Adam (Kingma & Ba 2015), with AdamW's decoupled weight decay (Loshchilov & Hutter
//! 2019) per parameter group, and its moments held here so that a checkpoint can save
//! and restore them: libtorch's optimisers, as tch exposes them, keep their state out of
//! reach, and a resumed run must continue exactly where the interrupted one stopped.
//! The one optimiser of the project: the BC trainer (encoder groups with their own
//! rates and decay, the policy's group) and the SAC experts (one group each) use it.

use std::collections::HashMap;

use anyhow::{Context, Result};
use tch::{nn, Kind, Tensor};

/// torch.optim.Adam's defaults, which the paper and CortexBench use.
pub const BETA1: f64 = 0.9;
pub const BETA2: f64 = 0.999;
pub const EPS: f64 = 1e-8;

/// The rate and decoupled weight decay of a group of parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamGroup {
    pub lr: f64,
    /// 0 is plain Adam.
    pub weight_decay: f64,
}

struct Slot {
    name: String,
    param: Tensor,
    group: usize,
    exp_avg: Tensor,
    exp_avg_sq: Tensor,
}

pub struct Adam {
    slots: Vec<Slot>,
    groups: Vec<AdamGroup>,
    steps: i64,
}

impl Adam {
    /// Adam over `params` (name, tensor, index into `groups`), updated in the order given.
    pub fn new(groups: Vec<AdamGroup>, params: Vec<(String, Tensor, usize)>) -> Result<Adam> {
        let mut slots = Vec::with_capacity(params.len());
        for (name, param, group) in params {
            anyhow::ensure!(group < groups.len(), "parameter `{name}` is in group {group} of {}", groups.len());
            slots.push(Slot { exp_avg: param.zeros_like(), exp_avg_sq: param.zeros_like(), name, param, group });
        }
        Ok(Adam { slots, groups, steps: 0 })
    }

    /// Plain Adam at rate `lr` over every variable of `vs`.
    pub fn of_var_store(vs: &nn::VarStore, lr: f64) -> Adam {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        // A fixed order: the update is the same whatever order the store hashes its names in.
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let params = vars.into_iter().map(|(name, var)| (name, var, 0)).collect();
        Adam::new(vec![AdamGroup { lr, weight_decay: 0.0 }], params).expect("one group holds every variable")
    }

    pub fn groups(&self) -> &[AdamGroup] {
        &self.groups
    }

    pub fn set_lr(&mut self, group: usize, lr: f64) {
        self.groups[group].lr = lr;
    }

    /// Optimiser steps taken (restored with the moments).
    pub fn steps(&self) -> i64 {
        self.steps
    }

    pub fn zero_grad(&mut self) {
        for slot in &mut self.slots {
            slot.param.zero_grad();
        }
    }

    /// Gradients of `loss` for this optimiser's variables (others' are left as they are),
    /// then one step.
    pub fn backward_step(&mut self, loss: &Tensor) {
        self.zero_grad();
        loss.backward();
        self.step();
    }

    /// One step on the gradients the parameters hold; parameters without one are skipped.
    pub fn step(&mut self) {
        self.steps += 1;
        let bias1 = 1.0 - BETA1.powi(self.steps as i32);
        let bias2_sqrt = (1.0 - BETA2.powi(self.steps as i32)).sqrt();
        tch::no_grad(|| {
            for slot in &mut self.slots {
                let grad = slot.param.grad();
                if !grad.defined() {
                    continue;
                }
                let AdamGroup { lr, weight_decay } = self.groups[slot.group];
                if weight_decay != 0.0 {
                    let _ = slot.param.g_mul_scalar_(1.0 - lr * weight_decay);
                }
                // In place but for g² and the denominator, as libtorch's own Adam.
                let _ = slot.exp_avg.lerp_(&grad, 1.0 - BETA1);
                let _ = slot.exp_avg_sq.lerp_(&grad.square(), 1.0 - BETA2);
                // p − (lr / bias1) · m / (√v / √bias2 + ε), as p + m / ((√v / √bias2 + ε) · −bias1 / lr).
                let mut denom = slot.exp_avg_sq.sqrt();
                let _ = denom.g_div_scalar_(bias2_sqrt).g_add_scalar_(EPS).g_mul_scalar_(-bias1 / lr);
                let _ = slot.param.addcdiv_(&slot.exp_avg, &denom);
            }
        });
    }

    /// The moments and step count, named under `prefix`, for a checkpoint.
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = vec![(format!("{prefix}.steps"), Tensor::from_slice(&[self.steps]))];
        for slot in &self.slots {
            out.push((format!("{prefix}.exp_avg.{}", slot.name), slot.exp_avg.shallow_clone()));
            out.push((format!("{prefix}.exp_avg_sq.{}", slot.name), slot.exp_avg_sq.shallow_clone()));
        }
        out
    }

    /// Takes back what `state` saved under `prefix`, naming what is missing or misshapen.
    pub fn restore(&mut self, saved: &HashMap<String, Tensor>, prefix: &str) -> Result<()> {
        let get = |name: String| saved.get(&name).with_context(|| format!("the checkpoint has no `{name}`"));
        self.steps = get(format!("{prefix}.steps"))?.int64_value(&[0]);
        for slot in &mut self.slots {
            for (kind, moment) in [("exp_avg", &mut slot.exp_avg), ("exp_avg_sq", &mut slot.exp_avg_sq)] {
                let t = get(format!("{prefix}.{kind}.{}", slot.name))?;
                anyhow::ensure!(
                    t.size() == moment.size(),
                    "the checkpoint's {prefix}.{kind}.{} has shape {:?}, not {:?}",
                    slot.name,
                    t.size(),
                    moment.size()
                );
                tch::no_grad(|| moment.copy_(&t.to_kind(Kind::Float)));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The first steps of AdamW on f(w) = Σ w², against the update written out by hand
    /// (with weight decay 0 it is Adam).
    #[test]
    fn steps_follow_the_adamw_update() {
        for weight_decay in [0.0, 0.05] {
            let vs = nn::VarStore::new(tch::Device::Cpu);
            let w = vs.root().var_copy("w", &Tensor::from_slice(&[1.0f32, -2.0, 0.5]));
            let lr = 0.1;
            let mut adam =
                Adam::new(vec![AdamGroup { lr, weight_decay }], vec![("w".into(), w.shallow_clone(), 0)]).unwrap();
            let (mut m, mut v, mut expected) = ([0.0f64; 3], [0.0f64; 3], [1.0f64, -2.0, 0.5]);
            for t in 1..=3 {
                adam.backward_step(&w.square().sum(Kind::Float));
                for i in 0..3 {
                    let g = 2.0 * expected[i];
                    expected[i] *= 1.0 - lr * weight_decay;
                    m[i] = BETA1 * m[i] + (1.0 - BETA1) * g;
                    v[i] = BETA2 * v[i] + (1.0 - BETA2) * g * g;
                    let (m_hat, v_hat) = (m[i] / (1.0 - BETA1.powi(t)), v[i] / (1.0 - BETA2.powi(t)));
                    expected[i] -= lr * m_hat / (v_hat.sqrt() + EPS);
                }
            }
            let got = Vec::<f32>::try_from(&w).unwrap();
            for i in 0..3 {
                assert!((got[i] as f64 - expected[i]).abs() < 1e-5, "wd {weight_decay}: {got:?} vs {expected:?}");
            }
        }
    }
}
