//! Adam (Kingma & Ba 2015) over a var store's variables, with its moments held here so
//! that a training checkpoint can save and restore them: libtorch's optimisers, as tch
//! exposes them, keep their state out of reach, and a resumed run must continue
//! exactly where the interrupted one stopped.

use std::collections::HashMap;

use anyhow::{Context, Result};
use tch::{nn, Kind, Tensor};

/// torch.optim.Adam's defaults.
const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const EPS: f64 = 1e-8;

struct Slot {
    name: String,
    var: Tensor,
    exp_avg: Tensor,
    exp_avg_sq: Tensor,
}

pub struct Adam {
    slots: Vec<Slot>,
    steps: i64,
    lr: f64,
}

impl Adam {
    pub fn new(vs: &nn::VarStore, lr: f64) -> Adam {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        // A fixed order: the update is the same whatever order the store hashes its names in.
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let slots = vars
            .into_iter()
            .map(|(name, var)| Slot { exp_avg: var.zeros_like(), exp_avg_sq: var.zeros_like(), name, var })
            .collect();
        Adam { slots, steps: 0, lr }
    }

    /// Gradients of `loss` for this optimiser's variables (others' are left as they are),
    /// then one Adam step.
    pub fn backward_step(&mut self, loss: &Tensor) {
        for slot in &mut self.slots {
            slot.var.zero_grad();
        }
        loss.backward();
        self.steps += 1;
        let bias1 = 1.0 - BETA1.powi(self.steps as i32);
        let bias2_sqrt = (1.0 - BETA2.powi(self.steps as i32)).sqrt();
        tch::no_grad(|| {
            for slot in &mut self.slots {
                let grad = slot.var.grad();
                if !grad.defined() {
                    continue;
                }
                // In place but for g² and the denominator, as libtorch's own Adam.
                let _ = slot.exp_avg.lerp_(&grad, 1.0 - BETA1);
                let _ = slot.exp_avg_sq.lerp_(&grad.square(), 1.0 - BETA2);
                // var − (lr / bias1) · m / (√v / √bias2 + ε), as var + m / ((√v / √bias2 + ε) · −bias1 / lr).
                let mut denom = slot.exp_avg_sq.sqrt();
                let _ = denom.g_div_scalar_(bias2_sqrt).g_add_scalar_(EPS).g_mul_scalar_(-bias1 / self.lr);
                let _ = slot.var.addcdiv_(&slot.exp_avg, &denom);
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

    /// Takes back what `state` saved under `prefix`.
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
                moment.copy_(&t.to_kind(Kind::Float));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The first steps of Adam on f(w) = Σ w², against the update written out by hand.
    #[test]
    fn steps_follow_the_adam_update() {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let w = vs.root().var_copy("w", &Tensor::from_slice(&[1.0f32, -2.0, 0.5]));
        let mut adam = Adam::new(&vs, 0.1);
        let (mut m, mut v, mut expected) = ([0.0f64; 3], [0.0f64; 3], [1.0f64, -2.0, 0.5]);
        for t in 1..=3 {
            adam.backward_step(&w.square().sum(Kind::Float));
            for i in 0..3 {
                let g = 2.0 * expected[i];
                m[i] = BETA1 * m[i] + (1.0 - BETA1) * g;
                v[i] = BETA2 * v[i] + (1.0 - BETA2) * g * g;
                let (m_hat, v_hat) = (m[i] / (1.0 - BETA1.powi(t)), v[i] / (1.0 - BETA2.powi(t)));
                expected[i] -= 0.1 * m_hat / (v_hat.sqrt() + EPS);
            }
        }
        let got = Vec::<f32>::try_from(&w).unwrap();
        for i in 0..3 {
            assert!((got[i] as f64 - expected[i]).abs() < 1e-5, "{got:?} vs {expected:?}");
        }
    }
}
