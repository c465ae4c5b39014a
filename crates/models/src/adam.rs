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

/// One gradient per parameter of an [`Adam`], in its order (undefined where the loss
/// does not reach the parameter).
pub struct Gradients(Vec<Tensor>);

impl Gradients {
    /// One gradient per parameter, in the optimiser's order (undefined where none reached it).
    pub fn tensors(&self) -> &[Tensor] {
        &self.0
    }

    /// Adds `more` (the gradients of another piece of the same batch). Out of place: two
    /// parameters can be handed one gradient tensor (`a + b` of equal shapes), which an
    /// in-place sum would count twice.
    pub fn add(&mut self, more: Gradients) {
        assert_eq!(self.0.len(), more.0.len(), "gradients of another optimiser");
        for (sum, g) in self.0.iter_mut().zip(more.0) {
            if !g.defined() {
                continue;
            }
            *sum = if sum.defined() { crate::no_grad(|| &*sum + g) } else { g };
        }
    }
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

    /// The gradients of `loss` for this optimiser's parameters, as new tensors (autograd's
    /// `grad`, not `backward`): nothing is written to the parameters' `.grad`, so there is
    /// nothing to zero before and no gradient is added onto a zeroed one after — the
    /// saving PyTorch's `zero_grad(set_to_none=True)` makes (1% of a ViT-Ti/16 backward on
    /// this CPU, measured), and other variables the loss reaches get no gradient at all.
    /// A parameter the loss does not reach gets an undefined tensor, which `step_with` skips.
    pub fn gradients(&self, loss: &Tensor) -> Gradients {
        let params: Vec<&Tensor> = self.slots.iter().map(|s| &s.param).collect();
        Gradients(Tensor::run_backward(&[loss], &params, false, false))
    }

    /// [`Adam::gradients`], and the gradient of `loss` with respect to `input` too (a
    /// leaf that requires grad, e.g. features whose encoder runs apart: the exact chunked
    /// encoder backward of the trainer).
    pub fn gradients_and_input(&self, loss: &Tensor, input: &Tensor) -> (Gradients, Tensor) {
        let mut inputs: Vec<&Tensor> = self.slots.iter().map(|s| &s.param).collect();
        inputs.push(input);
        let mut grads = Tensor::run_backward(&[loss], &inputs, false, false);
        let input_grad = grads.pop().expect("one gradient per input");
        (Gradients(grads), input_grad)
    }

    /// The gradients of `loss`, then one step on them.
    pub fn backward_step(&mut self, loss: &Tensor) {
        let grads = self.gradients(loss);
        self.step_with(&grads);
    }

    /// One step on `grads` (from [`Adam::gradients`]); parameters without one are skipped.
    pub fn step_with(&mut self, grads: &Gradients) {
        assert_eq!(grads.0.len(), self.slots.len(), "gradients of another optimiser");
        self.steps += 1;
        let bias1 = 1.0 - BETA1.powi(self.steps as i32);
        let bias2_sqrt = (1.0 - BETA2.powi(self.steps as i32)).sqrt();
        crate::no_grad(|| {
            for (slot, grad) in self.slots.iter_mut().zip(&grads.0) {
                if !grad.defined() {
                    continue;
                }
                let AdamGroup { lr, weight_decay } = self.groups[slot.group];
                if weight_decay != 0.0 {
                    let _ = slot.param.g_mul_scalar_(1.0 - lr * weight_decay);
                }
                // In place but for g² and the denominator, as libtorch's own Adam.
                let _ = slot.exp_avg.lerp_(grad, 1.0 - BETA1);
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
                crate::no_grad(|| moment.copy_(&t.to_kind(Kind::Float)));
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

    /// Gradients summed over two pieces equal the gradient of the two losses' sum, also
    /// where autograd hands two parameters one tensor (`a + b`: an in-place sum would
    /// add the second piece to both twice); a variable outside the optimiser gets no
    /// `.grad`, and one the loss does not reach no step.
    #[test]
    fn gradients_of_pieces_add_up_to_the_whole() {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let a = vs.root().var_copy("a", &Tensor::from_slice(&[1.0f32, 2.0]));
        let b = vs.root().var_copy("b", &Tensor::from_slice(&[-1.0f32, 0.5]));
        let unused = vs.root().var_copy("unused", &Tensor::from_slice(&[3.0f32]));
        let other = vs.root().var_copy("other", &Tensor::from_slice(&[2.0f32]));
        let params = vec![
            ("a".into(), a.shallow_clone(), 0),
            ("b".into(), b.shallow_clone(), 0),
            ("unused".into(), unused.shallow_clone(), 0),
        ];
        let adam = Adam::new(vec![AdamGroup { lr: 0.1, weight_decay: 0.0 }], params).unwrap();
        let x = Tensor::from_slice(&[0.5f32, -2.0]);
        let y = Tensor::from_slice(&[1.5f32, 3.0]);
        let piece = |t: &Tensor| ((&a + &b) * t * &other).sum(Kind::Float);
        let mut sum = adam.gradients(&piece(&x));
        sum.add(adam.gradients(&piece(&y)));
        let whole = adam.gradients(&(piece(&x) + piece(&y)));
        for i in 0..2 {
            assert!(sum.0[i].allclose(&whole.0[i], 1e-6, 1e-6, false), "{i}: {:?} vs {:?}", sum.0[i], whole.0[i]);
        }
        // d/da = (x + y) · other = (2, 1) · 2
        assert_eq!(Vec::<f32>::try_from(&sum.0[0]).unwrap(), vec![4.0, 2.0]);
        assert!(!sum.0[2].defined() && !other.grad().defined());
    }
}
