//! Evaluation in the simulator: E episodes in flight over a vector of worker
//! processes, the policy's forward pass batched across envs, and simulation
//! overlapped with inference.
//!
//! The envs are split into two groups. While group A's workers simulate and render
//! the step just sent, this process runs the encoder and policy on group B's newest
//! frames; then the roles swap. With one group (one env, or envs in process) the
//! loop degenerates to the plain sequential step-act-step.

use std::time::Instant;

use anyhow::Result;
use coinbench_core::{RenderSettings, TaskSpec};
use coinbench_models::Encoder;
use coinbench_sim::{Placement, VecEnv};
use tch::{Device, Kind, Tensor};

use crate::policy::{FrameHistory, Policy};
use crate::recording::Recorder;
use crate::trainer::{act_on_features, encode_frames};

/// Chooses actions for some envs of a vector from their newest frames.
pub trait Actor {
    /// Env `env` starts a new episode (forget its frame history).
    fn reset(&mut self, env: usize);
    /// Actions for `envs`: `frames` is `len×H×W×3` uint8 (row j for `envs[j]`),
    /// `proprio` `len×P`. Returns `len×A` float actions.
    fn act(&mut self, envs: &[usize], frames: &Tensor, proprio: &Tensor) -> Result<Tensor>;
    /// The part of `frames` (`len×H×W×3` uint8, as [`Actor::act`] gets them) that this
    /// actor looks at, `len×h×w×3` uint8: what a recording of its episodes shows. The
    /// whole frame unless the actor crops.
    fn seen(&self, frames: &Tensor) -> Tensor {
        frames.shallow_clone()
    }
    /// Whether [`Actor::act`] reads its frames. An actor that does not is handed an
    /// empty `len×0×0×3` tensor, and its episodes are not rendered (unless recorded).
    fn reads_frames(&self) -> bool {
        true
    }
    /// Where [`Actor::act`] computes: a CUDA actor leaves the cores to the simulation
    /// ([`pipeline_plan`]).
    fn device(&self) -> Device {
        Device::Cpu
    }
}

/// The trained encoder and BC policy as an [`Actor`], with per-env feature histories.
pub struct PolicyActor<'a> {
    encoder: &'a dyn Encoder,
    policy: &'a Policy,
    history: FrameHistory,
    crop: i64,
    device: Device,
    uses_proprio: bool,
}

impl<'a> PolicyActor<'a> {
    pub fn new(encoder: &'a dyn Encoder, policy: &'a Policy, num_envs: usize, crop: i64, device: Device) -> Self {
        let uses_proprio = policy.config().proprio_dim > 0;
        PolicyActor { encoder, policy, history: FrameHistory::new(num_envs), crop, device, uses_proprio }
    }
}

impl Actor for PolicyActor<'_> {
    fn device(&self) -> Device {
        self.device
    }

    fn reset(&mut self, env: usize) {
        self.history.reset(env);
    }

    fn act(&mut self, envs: &[usize], frames: &Tensor, proprio: &Tensor) -> Result<Tensor> {
        coinbench_models::no_grad(|| {
            let lower = format!("lower the preset's `eval_envs` ({} episodes in flight now)", envs.len());
            let features = crate::guard::libtorch("encoding an evaluation step's frames", &lower, || {
                encode_frames(self.encoder, &frames.to_device(self.device), self.crop, false)
            })?;
            let histories: Vec<Tensor> =
                envs.iter().enumerate().map(|(j, &env)| self.history.push(env, &features.get(j as i64))).collect();
            let histories = Tensor::stack(&histories, 0);
            let proprio = self.uses_proprio.then(|| proprio.to_device(self.device));
            Ok(act_on_features(self.policy, &histories, proprio.as_ref()).to_device(Device::Cpu).to_kind(Kind::Float))
        })
    }

    /// The centre crop the encoder gets ([`encode_frames`] crops with the same function).
    fn seen(&self, frames: &Tensor) -> Tensor {
        coinbench_models::preprocess::center_crop(frames, self.crop)
    }
}

/// Uniform random actions in [−1, 1]: the floor a learned policy must clear. Each
/// evaluation draws from its own generator (`seed`), so the floor is reproducible.
pub struct RandomActor {
    action_dim: usize,
    seed: u64,
    drawn: u64,
}

impl RandomActor {
    pub fn new(action_dim: usize, seed: u64) -> Self {
        RandomActor { action_dim, seed: coinbench_core::protocol::splitmix64(seed), drawn: 0 }
    }

    /// The next value of the stream, uniform in [−1, 1] (53 random bits).
    fn next(&mut self) -> f32 {
        self.drawn += 1;
        let bits = coinbench_core::protocol::splitmix64(self.seed ^ self.drawn) >> 11;
        (bits as f64 / (1u64 << 53) as f64 * 2.0 - 1.0) as f32
    }
}

impl Actor for RandomActor {
    fn reset(&mut self, _env: usize) {}

    fn act(&mut self, envs: &[usize], _frames: &Tensor, _proprio: &Tensor) -> Result<Tensor> {
        let values: Vec<f32> = (0..envs.len() * self.action_dim).map(|_| self.next()).collect();
        Ok(Tensor::from_slice(&values).view([envs.len() as i64, self.action_dim as i64]))
    }

    /// The floor costs the physics alone: rendering a MetaWorld frame is most of a step.
    fn reads_frames(&self) -> bool {
        false
    }
}

/// How an evaluation runs (the task and its scoring come from the spec).
#[derive(Debug, Clone)]
pub struct EvalSetup {
    /// The task as evaluated (a preset may have capped its horizon).
    pub spec: TaskSpec,
    pub render: RenderSettings,
    pub episodes: usize,
    /// Episodes in flight at once (one env each).
    pub envs: usize,
    pub placement: Placement,
    /// libtorch threads during evaluation; None: as [`pipeline_plan`] chooses.
    pub torch_threads: Option<i32>,
    pub show_progress: bool,
}

/// One evaluation's scores.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EvalOutcome {
    /// Mean episode score in % (success rate or normalised return).
    pub score: f64,
    pub episode_scores: Vec<f64>,
    pub episode_returns: Vec<f64>,
    pub episode_seeds: Vec<u64>,
    /// Policy steps each episode ran (its horizon, or fewer where the env ended it).
    pub episode_steps: Vec<usize>,
    pub env_steps: usize,
    pub wall_s: f64,
}

/// How evaluation schedules `envs` envs on `cores` cores: the number of groups and the
/// libtorch threads of the policy.
///
/// Two groups take turns, one simulating while the policy runs on the other's frames,
/// only when a group's workers leave cores free for the policy; its threads are then
/// the cores left (libtorch degrades badly on a busy core). Otherwise the sim and the
/// policy would time-share the same cores, and one batch over all envs with every core
/// for the policy is faster: on 2 cores with 4 envs, 45.4 env-steps/s against 36.6 for
/// two groups with a 1-thread policy (`bench perf`, drawer-open, vit-ti16). A policy on
/// a GPU takes almost no CPU, so there two groups always overlap (with ≥ 2 envs): the
/// GPU works on one group's frames while the other's workers step, its host threads
/// the cores left (at least one).
pub fn pipeline_plan(envs: usize, placement: Placement, cores: usize, policy: Device) -> (usize, i32) {
    let cores = cores.max(1);
    let group = envs.div_ceil(2);
    if placement == Placement::Workers && envs >= 2 && (cores > group || policy.is_cuda()) {
        (2, cores.saturating_sub(group).max(1) as i32)
    } else {
        (1, cores as i32)
    }
}

/// Per-env bookkeeping of the episode in flight.
#[derive(Clone)]
struct Slot {
    episode: Option<usize>,
    ret: f64,
    successes: Vec<bool>,
}

/// The evaluation's episodes: which env plays which, their scores so far, the next to
/// start, and the recorder that keeps their frames, if any.
struct Episodes<'a, 'r> {
    slots: Vec<Slot>,
    scores: Vec<f64>,
    returns: Vec<f64>,
    steps: Vec<usize>,
    next: usize,
    seeds: &'a [u64],
    recorder: Option<&'a mut Recorder<'r>>,
}

impl<'a, 'r> Episodes<'a, 'r> {
    /// `seeds.len()` episodes to play on `envs` envs, none started.
    fn new(envs: usize, seeds: &'a [u64], recorder: Option<&'a mut Recorder<'r>>) -> Self {
        Episodes {
            slots: vec![Slot { episode: None, ret: 0.0, successes: Vec::new() }; envs],
            scores: vec![f64::NAN; seeds.len()],
            returns: vec![f64::NAN; seeds.len()],
            steps: vec![0; seeds.len()],
            next: 0,
            seeds,
            recorder,
        }
    }
}

/// Which episodes an evaluation runs: those of evaluation `evaluation` (0-based) of a
/// run with seed `seed` ([`TaskSpec::eval_episode_seed`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EvalRound {
    pub seed: u64,
    pub evaluation: usize,
}

impl EvalRound {
    /// The first evaluation of a run with seed `seed`.
    pub fn first(seed: u64) -> Self {
        EvalRound { seed, evaluation: 0 }
    }
}

/// A vector of envs kept for a whole run: workers are spawned once, not per evaluation.
pub struct Evaluator {
    setup: EvalSetup,
    vector: VecEnv,
}

impl Evaluator {
    pub fn new(setup: EvalSetup) -> Result<Self> {
        anyhow::ensure!(
            setup.episodes > 0,
            "{}: an evaluation of 0 episodes has no score: ask for 1 or more (--episodes, or the preset's eval_episodes)",
            setup.spec.id
        );
        let envs = setup.envs.clamp(1, setup.episodes.max(1));
        let vector = VecEnv::new(&setup.spec, &setup.render, envs, setup.placement)?;
        Ok(Evaluator { setup, vector })
    }

    pub fn setup(&self) -> &EvalSetup {
        &self.setup
    }

    /// Runs the setup's episodes of `round`.
    pub fn run(&mut self, round: EvalRound, actor: &mut dyn Actor) -> Result<EvalOutcome> {
        self.run_recording(round, actor, None)
    }

    /// [`Evaluator::run`], with the frames `actor` saw of the episodes `recorder` asks
    /// for handed to it as they end.
    pub fn run_recording(
        &mut self,
        round: EvalRound,
        actor: &mut dyn Actor,
        recorder: Option<&mut Recorder>,
    ) -> Result<EvalOutcome> {
        let previous_threads = tch::get_num_threads();
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let (groups, threads) = pipeline_plan(self.vector.num_envs(), self.setup.placement, cores, actor.device());
        tch::set_num_threads(self.setup.torch_threads.unwrap_or(threads));
        let seeds: Vec<u64> = (0..self.setup.episodes)
            .map(|k| self.setup.spec.eval_episode_seed(round.seed, round.evaluation, k))
            .collect();
        let result = self.run_episodes(&seeds, actor, groups, recorder);
        tch::set_num_threads(previous_threads);
        result
    }

    fn run_episodes(
        &mut self,
        episode_seeds: &[u64],
        actor: &mut dyn Actor,
        groups: usize,
        recorder: Option<&mut Recorder>,
    ) -> Result<EvalOutcome> {
        let started = Instant::now();
        let spec = self.setup.spec.clone();
        let episodes = episode_seeds.len();
        let n = self.vector.num_envs();
        let bar = coinbench_core::progress::bar(self.setup.show_progress, episodes, "eval episodes");
        self.vector.set_rendering(actor.reads_frames() || recorder.is_some())?;

        let mut book = Episodes::new(n, episode_seeds, recorder);
        let mut seeds = vec![None; n];
        for (i, slot) in book.slots.iter_mut().enumerate() {
            if book.next < episodes {
                slot.episode = Some(book.next);
                seeds[i] = Some(episode_seeds[book.next]);
                actor.reset(i);
                book.next += 1;
            }
        }
        self.vector.reset(&seeds)?;

        // Two contiguous groups when the plan overlaps simulation with inference.
        let groups: Vec<Vec<usize>> = if groups == 2 && n >= 2 {
            vec![(0..n / 2).collect(), (n / 2..n).collect()]
        } else {
            vec![(0..n).collect()]
        };
        let mut pending: Option<usize> = None;
        let mut env_steps = 0;
        let action_dim = spec.action_dim;
        let mut actions = vec![0.0f32; n * action_dim];

        'outer: loop {
            for (g, group) in groups.iter().enumerate() {
                if pending == Some(g) {
                    env_steps += self.finish_step(&mut book, actor, &bar)?;
                    pending = None;
                }
                let active: Vec<usize> = group.iter().copied().filter(|&i| book.slots[i].episode.is_some()).collect();
                if active.is_empty() {
                    continue;
                }
                let chosen = self.act(actor, &active, &mut book)?;
                if let Some(_other) = pending.take() {
                    env_steps += self.finish_step(&mut book, actor, &bar)?;
                }
                for (j, &i) in active.iter().enumerate() {
                    actions[i * action_dim..(i + 1) * action_dim]
                        .copy_from_slice(&chosen[j * action_dim..(j + 1) * action_dim]);
                }
                self.vector.step_async(&actions, Some(&active))?;
                pending = Some(g);
            }
            if pending.is_none() && book.slots.iter().all(|s| s.episode.is_none()) {
                break 'outer;
            }
        }
        bar.finish_and_clear();
        let score = book.scores.iter().sum::<f64>() / episodes.max(1) as f64;
        Ok(EvalOutcome {
            score,
            episode_scores: book.scores,
            episode_returns: book.returns,
            episode_seeds: episode_seeds.to_vec(),
            episode_steps: book.steps,
            env_steps,
            wall_s: started.elapsed().as_secs_f64(),
        })
    }

    /// Actions for `active` envs from their current frames and proprio (what the actor
    /// saw of the frames goes to the recorder).
    fn act(&self, actor: &mut dyn Actor, active: &[usize], book: &mut Episodes) -> Result<Vec<f32>> {
        let frames = if self.vector.rendering() {
            let (h, w) = self.setup.render.frame_size();
            let [h, w] = [h as i64, w as i64];
            let n = self.vector.num_envs() as i64;
            let all = self.vector.frames();
            // SAFETY: `all` is the vector's frame buffer, alive and unchanged while `self`
            // is borrowed; `index_select` copies the rows out before this function returns.
            let frames = unsafe { Tensor::from_blob(all.as_ptr(), &[n, h, w, 3], &[], Kind::Uint8, Device::Cpu) };
            let index = Tensor::from_slice(&active.iter().map(|&i| i as i64).collect::<Vec<_>>());
            frames.index_select(0, &index)
        } else {
            Tensor::zeros([active.len() as i64, 0, 0, 3], (Kind::Uint8, Device::Cpu))
        };
        if let Some(recorder) = book.recorder.as_deref_mut() {
            recorder.capture(&actor.seen(&frames), active.iter().map(|&i| book.slots[i].episode))?;
        }
        let p = self.setup.spec.proprio.dim;
        let proprio: Vec<f32> = active.iter().flat_map(|&i| self.vector.proprio(i).to_vec()).collect();
        let proprio = Tensor::from_slice(&proprio).view([active.len() as i64, p as i64]);
        let out = actor.act(active, &frames, &proprio)?;
        let out: Vec<f32> = out.contiguous().view([-1]).try_into()?;
        anyhow::ensure!(
            out.len() == active.len() * self.setup.spec.action_dim,
            "the policy returned {} values for {} envs; {} takes {} actions: the checkpoint does not fit this task",
            out.len(),
            active.len(),
            self.setup.spec.id,
            self.setup.spec.action_dim
        );
        Ok(out)
    }

    /// Collects the step in flight, books rewards and successes, ends finished
    /// episodes and hands their envs the next episode. Returns the envs stepped.
    #[allow(clippy::too_many_arguments)]
    fn finish_step(
        &mut self,
        book: &mut Episodes,
        actor: &mut dyn Actor,
        bar: &indicatif::ProgressBar,
    ) -> Result<usize> {
        let Episodes { slots, scores, returns, steps, next: next_episode, seeds: episode_seeds, recorder } = book;
        let stepped = self.vector.step_wait()?;
        let mut resets = vec![None; self.vector.num_envs()];
        let mut any_reset = false;
        for &i in &stepped {
            let r = self.vector.result(i);
            let slot = &mut slots[i];
            slot.ret += r.reward;
            slot.successes.push(r.success);
            if r.done {
                let k = slot.episode.take().expect("a stepped env has an episode");
                scores[k] = self.setup.spec.episode_score(slot.ret, &slot.successes);
                returns[k] = slot.ret;
                steps[k] = slot.successes.len();
                if coinbench_core::progress::verbose() {
                    let metric = self.setup.spec.metric.name();
                    bar.suspend(|| {
                        eprintln!(
                            "{} episode {k} seed {}: {metric} {:.1}, return {:.2}, {} steps",
                            self.setup.spec.id, episode_seeds[k], scores[k], slot.ret, steps[k]
                        )
                    });
                }
                if let Some(recorder) = recorder.as_deref_mut() {
                    recorder.finish(k, episode_seeds[k], scores[k], self.setup.spec.metric)?;
                }
                slot.ret = 0.0;
                slot.successes.clear();
                bar.inc(1);
                if *next_episode < scores.len() {
                    slot.episode = Some(*next_episode);
                    resets[i] = Some(episode_seeds[*next_episode]);
                    actor.reset(i);
                    *next_episode += 1;
                    any_reset = true;
                }
            }
        }
        if any_reset {
            self.vector.reset(&resets)?;
        }
        Ok(stepped.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cuda_policy_overlaps_the_simulation_whenever_there_are_two_envs() {
        let (w, cpu, cuda) = (Placement::Workers, Device::Cpu, Device::Cuda(0));
        // A CPU policy: two groups only where a group's workers leave it cores.
        assert_eq!(pipeline_plan(4, w, 2, cpu), (1, 2), "2 cores, 4 envs: one batch, every core");
        assert_eq!(pipeline_plan(4, w, 8, cpu), (2, 6));
        assert_eq!(pipeline_plan(32, w, 16, cpu), (1, 16), "16 workers a group would take every core");
        // A GPU policy: always two groups, with at least one host thread.
        assert_eq!(pipeline_plan(32, w, 16, cuda), (2, 1));
        assert_eq!(pipeline_plan(16, w, 16, cuda), (2, 8), "as on the CPU where cores are left");
        assert_eq!(pipeline_plan(4, w, 2, cuda), (2, 1));
        assert_eq!(pipeline_plan(2, w, 1, cuda), (2, 1));
        // One env, or envs in this process: nothing to overlap on either device.
        for device in [cpu, cuda] {
            assert_eq!(pipeline_plan(1, w, 16, device), (1, 16));
            assert_eq!(pipeline_plan(4, Placement::InProcess, 16, device), (1, 16));
        }
    }

    #[test]
    fn an_evaluation_of_no_episodes_is_refused() {
        let setup = EvalSetup {
            spec: TaskSpec::load("metaworld-drawer-open").unwrap(),
            render: RenderSettings::fast(256),
            episodes: 0,
            envs: 1,
            placement: Placement::InProcess,
            torch_threads: None,
            show_progress: false,
        };
        let err = Evaluator::new(setup).err().unwrap().to_string();
        assert!(err.contains("0 episodes has no score") && err.contains("--episodes"), "{err}");
    }

    /// [`RandomActor`]'s actions, from an actor that asks for its frames (as every actor
    /// did before rendering could be switched off); keeps the frame shapes it was handed.
    struct RandomLookingActor(RandomActor, Vec<Vec<i64>>, f64);
    impl Actor for RandomLookingActor {
        fn reset(&mut self, _env: usize) {}
        fn act(&mut self, envs: &[usize], frames: &Tensor, proprio: &Tensor) -> Result<Tensor> {
            self.1.push(frames.size());
            self.2 += frames.to_kind(Kind::Double).mean(Kind::Double).double_value(&[]);
            self.0.act(envs, frames, proprio)
        }
    }

    #[test]
    fn an_actor_that_reads_no_frames_runs_unrendered_episodes_with_the_same_scores() {
        let mut spec = TaskSpec::load("dmc-cheetah-run").unwrap();
        spec.horizon = 20;
        let setup = EvalSetup {
            spec,
            render: RenderSettings::fast(64),
            episodes: 3,
            envs: 2,
            placement: Placement::Workers,
            torch_threads: None,
            show_progress: false,
        };
        let mut evaluator = Evaluator::new(setup).unwrap();
        let round = EvalRound { seed: 100, evaluation: 1 };
        let unrendered = evaluator.run(round, &mut RandomActor::new(6, 7)).unwrap();
        let mut looking = RandomLookingActor(RandomActor::new(6, 7), vec![], 0.0);
        let rendered = evaluator.run(round, &mut looking).unwrap();
        let again = evaluator.run(round, &mut RandomActor::new(6, 7)).unwrap();
        // Bit for bit: the renderer only reads the physics.
        assert_eq!(unrendered.episode_returns, rendered.episode_returns);
        assert_eq!(again.episode_returns, rendered.episode_returns);
        assert_eq!(unrendered.episode_steps, vec![20; 3]);
        assert!(unrendered.episode_returns.iter().all(|r| r.is_finite() && *r != 0.0), "{unrendered:?}");
        // Rendering came back on for the actor that reads frames, and they are pictures.
        assert!(looking.1.iter().all(|s| s[1..] == [64, 64, 3]), "{:?}", looking.1);
        assert!(looking.2 / looking.1.len() as f64 > 1.0, "frames of mean {}", looking.2);
    }
}
