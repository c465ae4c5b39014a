//! The expert of a task, as demo generation and scoring use it: a batch of full
//! state vectors in, one action each out. Scripted experts are Python objects
//! (`python/coinbench_envs/experts.py`); learned ones are SAC actors run here.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use coinbench_core::paths;
use coinbench_core::TaskSpec;
use coinbench_sim::python::with_python;
use pyo3::prelude::*;
use serde::{Deserialize, Serialize};
use tch::Tensor;

use crate::sac::{Actor, SacConfig};

pub const CARD_SCHEMA: &str = "coinbench.expert/1";
/// Which trainer made a card: "coinbench-sac/1" had libtorch's Adam and one generator
/// stream for the whole run (and no checkpoints); /2 has its own Adam and draws each
/// episode's randomness from (seed, episode). The same recipe gives different experts
/// under the two.
pub const TRAINER: &str = "coinbench-sac/2";

fn first_trainer() -> String {
    "coinbench-sac/1".into()
}

/// What `coinbench experts train` records beside a learned expert's weights.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ExpertCard {
    pub schema: String,
    pub task: String,
    pub algorithm: String,
    #[serde(default = "first_trainer")]
    pub trainer: String,
    pub state_dim: usize,
    pub action_dim: usize,
    pub seed: u64,
    pub steps: usize,
    pub sac: SacConfig,
    /// Step of the kept snapshot and its selection score (on the selection seeds).
    pub best_step: usize,
    pub best_select_score: f64,
    /// (step, selection score) during training.
    pub curve: Vec<(usize, f64)>,
    pub wall_s: f64,
}

/// Where a task's learned expert lives: `envs/experts/TASK.{safetensors,json}`, and
/// the checkpoint its training resumes from (large: the replay buffer; never committed).
pub struct ExpertFiles {
    pub weights: PathBuf,
    pub card: PathBuf,
    pub resume: PathBuf,
}

impl ExpertFiles {
    pub fn of(task: &str) -> ExpertFiles {
        ExpertFiles {
            resume: paths::expert_resume_file(task),
            ..Self::in_dir(&paths::envs_dir().join("experts"), task)
        }
    }

    /// All three in `dir`.
    pub fn in_dir(dir: &Path, task: &str) -> ExpertFiles {
        ExpertFiles {
            weights: dir.join(format!("{task}.safetensors")),
            card: dir.join(format!("{task}.json")),
            resume: dir.join(format!("{task}.resume.safetensors")),
        }
    }

    /// sha256 of the weights file: which training of the expert made a demo store.
    pub fn weights_sha256(&self) -> Result<String> {
        coinbench_core::sha256_of_file(&self.weights)
    }
}

/// A trained SAC actor, acting with the mode of its policy.
pub struct LearnedExpert {
    pub card: ExpertCard,
    /// sha256 of the weights file the actor was loaded from.
    pub weights_sha256: String,
    actor: Actor,
}

impl LearnedExpert {
    pub fn load(spec: &TaskSpec, files: &ExpertFiles) -> Result<LearnedExpert> {
        let missing = |what: &Path| {
            anyhow::anyhow!(
                "{}: the learned expert's {} is missing; train it with `make experts TASK={}`",
                spec.id,
                what.display(),
                spec.id
            )
        };
        if !files.card.is_file() {
            return Err(missing(&files.card));
        }
        if !files.weights.is_file() {
            return Err(missing(&files.weights));
        }
        let text = std::fs::read_to_string(&files.card)?;
        let card: ExpertCard =
            serde_json::from_str(&text).with_context(|| format!("{} is not an expert card", files.card.display()))?;
        if card.schema != CARD_SCHEMA || card.task != spec.id || card.action_dim != spec.action_dim {
            anyhow::bail!(
                "{}: {} is for task `{}` with {} actions (schema {}), not this task's {} actions ({CARD_SCHEMA}); retrain with `make experts TASK={}`",
                spec.id,
                files.card.display(),
                card.task,
                card.action_dim,
                card.schema,
                spec.action_dim,
                spec.id
            );
        }
        let mut actor = Actor::new(card.state_dim as i64, card.action_dim as i64, &card.sac);
        actor
            .vs
            .load(&files.weights)
            .with_context(|| format!("{}: cannot load the expert weights {}", spec.id, files.weights.display()))?;
        Ok(LearnedExpert { card, weights_sha256: files.weights_sha256()?, actor })
    }

    pub fn act(&self, states: &[Vec<f64>]) -> Result<Vec<Vec<f32>>> {
        for s in states {
            if s.len() != self.card.state_dim {
                anyhow::bail!(
                    "{}: the expert takes {} state values but the env gave {}; retrain with `make experts TASK={}`",
                    self.card.task,
                    self.card.state_dim,
                    s.len(),
                    self.card.task
                );
            }
        }
        let flat: Vec<f32> = states.iter().flatten().map(|&x| x as f32).collect();
        let x = Tensor::from_slice(&flat).view([states.len() as i64, self.card.state_dim as i64]);
        let a = coinbench_models::no_grad(|| self.actor.act(&x));
        let a: Vec<f32> = Vec::<f32>::try_from(a.flatten(0, -1))?;
        Ok(a.chunks(self.card.action_dim).map(|c| c.to_vec()).collect())
    }
}

// Built once per generation run; boxing the learned expert would only add a deref.
#[allow(clippy::large_enum_variant)]
pub enum Expert {
    /// One Python expert object per env slot (scripted experts keep per-episode state).
    Scripted {
        name: String,
        objects: Py<PyAny>,
    },
    Learned(LearnedExpert),
}

impl Expert {
    /// The task's expert, for `slots` envs stepped side by side.
    pub fn for_task(spec: &TaskSpec, slots: usize) -> Result<Expert> {
        if spec.expert == "sac" {
            return Ok(Expert::Learned(LearnedExpert::load(spec, &ExpertFiles::of(&spec.id))?));
        }
        let objects = with_python(|py| {
            let spec_obj = py.import("json")?.call_method1("loads", (spec.to_json(),))?;
            let module = py.import("coinbench_envs.experts")?;
            let mut list = Vec::new();
            for _ in 0..slots.max(1) {
                let expert = module.call_method1("make", (&spec_obj,))?;
                if expert.is_none() {
                    return Ok(None);
                }
                list.push(expert);
            }
            Ok(Some(pyo3::types::PyList::new(py, list)?.into_any().unbind()))
        })?;
        let objects = objects.ok_or_else(|| {
            anyhow::anyhow!(
                "{}: the harness has no expert for this task (spec expert `{}`); import demos instead: \
                 `coinbench demos import {} PICKLE`",
                spec.id,
                spec.expert,
                spec.id
            )
        })?;
        Ok(Expert::Scripted { name: spec.expert.clone(), objects })
    }

    pub fn name(&self) -> &str {
        match self {
            Expert::Scripted { name, .. } => name,
            Expert::Learned(l) => &l.card.algorithm,
        }
    }

    /// sha256 of a learned expert's weights; None for a scripted one (its code is the checkout's).
    pub fn weights_sha256(&self) -> Option<&str> {
        match self {
            Expert::Scripted { .. } => None,
            Expert::Learned(l) => Some(&l.weights_sha256),
        }
    }

    /// Actions for the envs in `slots`, whose full states are `states` (same order).
    /// A scripted expert's slot must keep the same env from reset to episode end.
    pub fn act(&self, slots: &[usize], states: &[Vec<f64>]) -> Result<Vec<Vec<f32>>> {
        match self {
            Expert::Learned(l) => l.act(states),
            Expert::Scripted { objects, .. } => Ok(with_python(|py| {
                let objects = objects.bind(py);
                let chosen = slots.iter().map(|&i| objects.get_item(i)).collect::<PyResult<Vec<_>>>()?;
                let chosen = pyo3::types::PyList::new(py, chosen)?;
                py.import("coinbench_envs.experts")?.call_method1("act_all", (chosen, states.to_vec()))?.extract()
            })?),
        }
    }

    /// Tells a scripted expert in `slot` that a new episode begins (learned experts are stateless).
    pub fn reset(&self, slot: usize) -> Result<()> {
        if let Expert::Scripted { objects, .. } = self {
            with_python(|py| {
                let expert = objects.bind(py).get_item(slot)?;
                if expert.hasattr("reset")? {
                    expert.call_method0("reset")?;
                }
                Ok(())
            })?;
        }
        Ok(())
    }
}
