//! The replay buffer of expert training: a ring of n-step transitions in
//! preallocated tensors, sampled uniformly with libtorch's seeded generator.

use std::collections::{HashMap, VecDeque};

use anyhow::{Context, Result};
use tch::{Device, Kind, Tensor};

pub struct Batch {
    pub state: Tensor,
    pub action: Tensor,
    /// The discounted sum of the rewards up to `next_state`.
    pub reward: Tensor,
    pub next_state: Tensor,
    /// What the value of `next_state` is worth here: γ^k after k steps, 0 after a true
    /// end of the task (the horizon is not an end).
    pub discount: Tensor,
}

/// A step of the current episode that has not yet made its n-step transition.
struct Open {
    state: Vec<f64>,
    action: Vec<f32>,
    reward: f64,
}

pub struct ReplayBuffer {
    state: Tensor,
    action: Tensor,
    reward: Tensor,
    next_state: Tensor,
    discount: Tensor,
    capacity: i64,
    len: i64,
    next: i64,
    n_step: usize,
    gamma: f64,
    open: VecDeque<Open>,
}

fn row(values: &[f64]) -> Tensor {
    Tensor::from_slice(values).to_kind(Kind::Float)
}

impl ReplayBuffer {
    /// Transitions of `n_step` steps (fewer at the end of an episode), discounted by `gamma`.
    pub fn new(capacity: usize, state_dim: usize, action_dim: usize, n_step: usize, gamma: f64) -> ReplayBuffer {
        assert!(n_step >= 1, "n-step returns need n ≥ 1");
        let cap = capacity as i64;
        let zeros = |d: usize| Tensor::zeros([cap, d as i64], (Kind::Float, Device::Cpu));
        ReplayBuffer {
            state: zeros(state_dim),
            action: zeros(action_dim),
            reward: zeros(1),
            next_state: zeros(state_dim),
            discount: zeros(1),
            capacity: cap,
            len: 0,
            next: 0,
            n_step,
            gamma,
            open: VecDeque::with_capacity(n_step),
        }
    }

    pub fn len(&self) -> usize {
        self.len as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Adds one env step. Its n-step transition is stored once n steps have followed it,
    /// or when the episode ends (`done`: a true end, `terminated`, or the horizon).
    pub fn push(
        &mut self,
        state: &[f64],
        action: &[f32],
        reward: f64,
        next_state: &[f64],
        terminated: bool,
        done: bool,
    ) {
        self.open.push_back(Open { state: state.to_vec(), action: action.to_vec(), reward });
        if done || terminated {
            while !self.open.is_empty() {
                self.close_oldest(next_state, terminated);
            }
        } else if self.open.len() == self.n_step {
            self.close_oldest(next_state, false);
        }
    }

    /// Stores the oldest open step's transition to `next_state`, k = open steps later.
    fn close_oldest(&mut self, next_state: &[f64], terminated: bool) {
        let k = self.open.len() as i32;
        let reward = self.open.iter().rev().fold(0.0, |sum, step| step.reward + self.gamma * sum);
        let first = self.open.pop_front().expect("an open step");
        let discount = if terminated { 0.0 } else { self.gamma.powi(k) };
        let i = self.next;
        self.state.get(i).copy_(&row(&first.state));
        self.action.get(i).copy_(&Tensor::from_slice(&first.action));
        let _ = self.reward.get(i).fill_(reward);
        self.next_state.get(i).copy_(&row(next_state));
        let _ = self.discount.get(i).fill_(discount);
        self.next = (self.next + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    fn columns(&self) -> [(&'static str, &Tensor); 5] {
        [
            ("state", &self.state),
            ("action", &self.action),
            ("reward", &self.reward),
            ("next_state", &self.next_state),
            ("discount", &self.discount),
        ]
    }

    /// The stored transitions, named for a checkpoint. Only between episodes: the steps
    /// of an episode still open are not transitions yet.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        assert!(self.open.is_empty(), "a replay checkpoint is taken between episodes");
        let mut out = vec![("replay.ring".to_string(), Tensor::from_slice(&[self.next, self.capacity]))];
        out.extend(self.columns().map(|(name, t)| (format!("replay.{name}"), t.narrow(0, 0, self.len))));
        out
    }

    /// Takes back what `state` saved, into a buffer of this (possibly larger) capacity.
    pub fn restore(&mut self, saved: &HashMap<String, Tensor>) -> Result<()> {
        let get = |name: &str| {
            saved.get(&format!("replay.{name}")).with_context(|| format!("the checkpoint has no `replay.{name}`"))
        };
        let ring = get("ring")?;
        let (next, capacity) = (ring.int64_value(&[0]), ring.int64_value(&[1]));
        let len = get("state")?.size()[0];
        // Rows 0..len are oldest to newest unless the ring has wrapped: then its order
        // survives only at the same capacity.
        let in_order = next == len % capacity;
        anyhow::ensure!(
            len <= self.capacity && (in_order || capacity == self.capacity),
            "the checkpoint's replay buffer ({len} transitions in a ring of {capacity}) does not fit, in order, \
             a buffer of {}",
            self.capacity
        );
        for (name, column) in self.columns() {
            let t = get(name)?;
            anyhow::ensure!(
                t.size()[0] == len && t.size()[1..] == column.size()[1..],
                "the checkpoint's `replay.{name}` has shape {:?}",
                t.size()
            );
            column.narrow(0, 0, len).copy_(t);
        }
        let next = if in_order { len % self.capacity } else { next };
        (self.len, self.next, self.open) = (len, next, VecDeque::with_capacity(self.n_step));
        Ok(())
    }

    pub fn sample(&self, batch: i64) -> Batch {
        let idx = Tensor::randint(self.len, [batch], (Kind::Int64, Device::Cpu));
        Batch {
            state: self.state.index_select(0, &idx),
            action: self.action.index_select(0, &idx),
            reward: self.reward.index_select(0, &idx),
            next_state: self.next_state.index_select(0, &idx),
            discount: self.discount.index_select(0, &idx),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stored(buffer: &ReplayBuffer) -> Vec<(f64, f64, f64, f64)> {
        let col = |t: &Tensor, j: i64| (0..buffer.len() as i64).map(|i| t.double_value(&[i, j])).collect::<Vec<_>>();
        let (s, r, n, d) =
            (col(&buffer.state, 0), col(&buffer.reward, 0), col(&buffer.next_state, 0), col(&buffer.discount, 0));
        (0..buffer.len()).map(|i| (s[i], r[i], n[i], d[i])).collect()
    }

    /// Steps t = 0..len of one episode: state t, reward 10^t, next state t+1.
    fn episode(buffer: &mut ReplayBuffer, len: usize, terminated: bool) {
        for t in 0..len {
            let last = t + 1 == len;
            buffer.push(&[t as f64], &[0.0], 10f64.powi(t as i32), &[(t + 1) as f64], terminated && last, last);
        }
    }

    #[test]
    fn one_step_transitions_bootstrap_by_gamma_unless_terminated() {
        let mut buffer = ReplayBuffer::new(10, 1, 1, 1, 0.5);
        episode(&mut buffer, 2, true);
        assert_eq!(stored(&buffer), vec![(0.0, 1.0, 1.0, 0.5), (1.0, 10.0, 2.0, 0.0)]);
    }

    #[test]
    fn n_step_transitions_sum_discounted_rewards_and_shorten_at_the_end() {
        let mut buffer = ReplayBuffer::new(10, 1, 1, 3, 0.5);
        // A horizon end (not terminated): the last steps bootstrap from the final state.
        episode(&mut buffer, 4, false);
        assert_eq!(
            stored(&buffer),
            vec![
                (0.0, 1.0 + 0.5 * 10.0 + 0.25 * 100.0, 3.0, 0.125),
                (1.0, 10.0 + 0.5 * 100.0 + 0.25 * 1000.0, 4.0, 0.125),
                (2.0, 100.0 + 0.5 * 1000.0, 4.0, 0.25),
                (3.0, 1000.0, 4.0, 0.5),
            ]
        );
        // A true end: nothing after it counts.
        let mut buffer = ReplayBuffer::new(10, 1, 1, 3, 0.5);
        episode(&mut buffer, 2, true);
        assert_eq!(stored(&buffer), vec![(0.0, 1.0 + 0.5 * 10.0, 2.0, 0.0), (1.0, 10.0, 2.0, 0.0)]);
    }
}
