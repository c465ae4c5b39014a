//! The replay buffer of expert training: a ring of transitions in preallocated
//! tensors, sampled uniformly with libtorch's seeded generator.

use tch::{Device, Kind, Tensor};

pub struct Batch {
    pub state: Tensor,
    pub action: Tensor,
    pub reward: Tensor,
    pub next_state: Tensor,
    /// 0 after a true end of the task, 1 otherwise (the horizon is not an end).
    pub not_done: Tensor,
}

pub struct ReplayBuffer {
    state: Tensor,
    action: Tensor,
    reward: Tensor,
    next_state: Tensor,
    not_done: Tensor,
    capacity: i64,
    len: i64,
    next: i64,
}

fn row(values: &[f64]) -> Tensor {
    Tensor::from_slice(values).to_kind(Kind::Float)
}

impl ReplayBuffer {
    pub fn new(capacity: usize, state_dim: usize, action_dim: usize) -> ReplayBuffer {
        let cap = capacity as i64;
        let zeros = |d: usize| Tensor::zeros([cap, d as i64], (Kind::Float, Device::Cpu));
        ReplayBuffer {
            state: zeros(state_dim),
            action: zeros(action_dim),
            reward: zeros(1),
            next_state: zeros(state_dim),
            not_done: zeros(1),
            capacity: cap,
            len: 0,
            next: 0,
        }
    }

    pub fn len(&self) -> usize {
        self.len as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn push(&mut self, state: &[f64], action: &[f32], reward: f64, next_state: &[f64], terminated: bool) {
        let i = self.next;
        self.state.get(i).copy_(&row(state));
        self.action.get(i).copy_(&Tensor::from_slice(action));
        let _ = self.reward.get(i).fill_(reward);
        self.next_state.get(i).copy_(&row(next_state));
        let _ = self.not_done.get(i).fill_(if terminated { 0.0 } else { 1.0 });
        self.next = (self.next + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    pub fn sample(&self, batch: i64) -> Batch {
        let idx = Tensor::randint(self.len, [batch], (Kind::Int64, Device::Cpu));
        Batch {
            state: self.state.index_select(0, &idx),
            action: self.action.index_select(0, &idx),
            reward: self.reward.index_select(0, &idx),
            next_state: self.next_state.index_select(0, &idx),
            not_done: self.not_done.index_select(0, &idx),
        }
    }
}
