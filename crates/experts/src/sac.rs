//! Soft Actor-Critic (Haarnoja et al. 2018, with the learned temperature of the
//! second paper) on state vectors: a tanh-Gaussian actor, two Q critics with
//! Polyak-averaged targets, and a temperature tuned to an entropy of −|A|.

use std::collections::HashMap;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use crate::replay::Batch;
use coinbench_models::adam::Adam;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SacConfig {
    pub hidden: i64,
    pub batch: i64,
    pub lr: f64,
    pub gamma: f64,
    /// Polyak rate of the target critics.
    pub tau: f64,
    pub init_temperature: f64,
    /// Uniformly random actions before learning starts.
    pub seed_steps: usize,
    pub log_std_min: f64,
    pub log_std_max: f64,
    /// Deterministic evaluation (to keep the best snapshot) every this many steps ...
    pub select_every: usize,
    /// ... over this many episodes.
    pub select_episodes: usize,
    /// Rewards summed over this many steps before bootstrapping from the target critics
    /// (1: plain SAC; cards written before this setting existed trained with 1).
    #[serde(default = "one")]
    pub n_step: usize,
    /// How the linear layers start (cards written before this setting existed used
    /// tch's default, `kaiming_relu`).
    #[serde(default = "kaiming_relu")]
    pub init: LinearInit,
    /// The critics learn from the environment's rewards times this. Pen's bonuses
    /// (+10 and +50 a step near the goal) put its returns in the thousands, and Adam,
    /// whose steps have a fixed size, takes that long to reach them (cards written
    /// before this setting existed trained with 1).
    #[serde(default = "unscaled")]
    pub reward_scale: f64,
}

fn one() -> usize {
    1
}

fn unscaled() -> f64 {
    1.0
}

fn kaiming_relu() -> LinearInit {
    LinearInit::KaimingRelu
}

/// The initial weights of the networks' linear layers (biases are uniform in
/// ±1/√fan_in under both).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LinearInit {
    /// PyTorch's `nn.Linear`: uniform in ±1/√fan_in, as the SAC implementations whose
    /// learning curves are published initialise.
    Torch,
    /// tch's default: Kaiming-uniform with the ReLU gain, ±√(6/fan_in), √6 times
    /// PyTorch's. The experts trained before this setting existed started so.
    KaimingRelu,
}

impl LinearInit {
    fn weights(self, fan_in: i64) -> nn::Init {
        match self {
            LinearInit::Torch => coinbench_models::layers::torch_linear_init(fan_in),
            LinearInit::KaimingRelu => nn::init::DEFAULT_KAIMING_UNIFORM,
        }
    }
}

impl SacConfig {
    /// These settings with some replaced, e.g. `{"n_step": 3, "batch": 256}`; a key that
    /// is not a setting is an error that names it.
    pub fn with(&self, settings: &serde_json::Map<String, serde_json::Value>) -> anyhow::Result<SacConfig> {
        let mut merged = serde_json::to_value(self)?;
        for (key, value) in settings {
            merged[key] = value.clone();
        }
        serde_json::from_value(merged)
            .map_err(|e| anyhow::anyhow!("{e} (the SAC settings are those of SacConfig in crates/experts/src/sac.rs)"))
    }
}

impl Default for SacConfig {
    fn default() -> Self {
        SacConfig {
            hidden: 256,
            batch: 128,
            lr: 3e-4,
            gamma: 0.99,
            tau: 0.005,
            init_temperature: 0.1,
            seed_steps: 5_000,
            log_std_min: -5.0,
            log_std_max: 2.0,
            select_every: 5_000,
            select_episodes: 5,
            n_step: 1,
            init: LinearInit::Torch,
            reward_scale: 1.0,
        }
    }
}

fn mlp(p: nn::Path, input: i64, hidden: i64, output: i64, init: LinearInit) -> nn::Sequential {
    let linear = |name: &str, i: i64, o: i64| {
        nn::linear(&p / name, i, o, nn::LinearConfig { ws_init: init.weights(i), ..Default::default() })
    };
    nn::seq()
        .add(linear("l0", input, hidden))
        .add_fn(|x| x.relu())
        .add(linear("l1", hidden, hidden))
        .add_fn(|x| x.relu())
        .add(linear("l2", hidden, output))
}

/// The policy: state → tanh-squashed Gaussian over actions in [−1, 1].
/// Its variables (`actor.l0..l2`) are what an expert's weights file holds.
pub struct Actor {
    pub vs: nn::VarStore,
    net: nn::Sequential,
    action_dim: i64,
    log_std_range: (f64, f64),
}

impl Actor {
    pub fn new(state_dim: i64, action_dim: i64, cfg: &SacConfig) -> Actor {
        // The CPU, whatever --device says: the SAC nets are MLPs of a few hundred units
        // fed a batch of 256 states (or one, acting), where a GPU's kernel launches and
        // copies cost more than the arithmetic; the envs they act in run on the CPU too.
        let vs = nn::VarStore::new(Device::Cpu);
        let net = mlp(vs.root() / "actor", state_dim, cfg.hidden, 2 * action_dim, cfg.init);
        Actor { vs, net, action_dim, log_std_range: (cfg.log_std_min, cfg.log_std_max) }
    }

    fn mean_log_std(&self, state: &Tensor) -> (Tensor, Tensor) {
        let out = self.net.forward(state);
        let mean = out.narrow(1, 0, self.action_dim);
        // A smooth squash of the raw log-std into its range (no hard clipping of gradients).
        let (lo, hi) = self.log_std_range;
        let log_std = (out.narrow(1, self.action_dim, self.action_dim).tanh() + 1.0) * (0.5 * (hi - lo)) + lo;
        (mean, log_std)
    }

    /// The action the expert takes: the mode of the policy.
    pub fn act(&self, state: &Tensor) -> Tensor {
        self.mean_log_std(state).0.tanh()
    }

    /// `act` for one state vector.
    pub fn act_one(&self, state: &[f64]) -> anyhow::Result<Vec<f32>> {
        let x = Tensor::from_slice(&state.iter().map(|&v| v as f32).collect::<Vec<_>>()).unsqueeze(0);
        Ok(Vec::<f32>::try_from(coinbench_models::no_grad(|| self.act(&x)).flatten(0, -1))?)
    }

    /// A reparameterised sample and its log-probability (with the tanh correction).
    pub fn sample(&self, state: &Tensor) -> (Tensor, Tensor) {
        let (mean, log_std) = self.mean_log_std(state);
        let eps = mean.randn_like();
        let u = &mean + log_std.exp() * &eps;
        let action = u.tanh();
        let gaussian = (eps.square() * -0.5 - &log_std - 0.5 * (2.0 * std::f64::consts::PI).ln()).sum_dim_intlist(
            1,
            true,
            Kind::Float,
        );
        // log(1 − tanh(u)²) = 2·(log 2 − u − softplus(−2u)), stable for large |u|.
        let correction = ((-&u * 2.0).softplus() + &u - std::f64::consts::LN_2) * -2.0;
        let log_prob = gaussian - correction.sum_dim_intlist(1, true, Kind::Float);
        (action, log_prob)
    }
}

/// Two Q functions of (state, action).
struct Critic {
    vs: nn::VarStore,
    q1: nn::Sequential,
    q2: nn::Sequential,
}

impl Critic {
    fn new(state_dim: i64, action_dim: i64, cfg: &SacConfig) -> Critic {
        let vs = nn::VarStore::new(Device::Cpu);
        let q1 = mlp(vs.root() / "q1", state_dim + action_dim, cfg.hidden, 1, cfg.init);
        let q2 = mlp(vs.root() / "q2", state_dim + action_dim, cfg.hidden, 1, cfg.init);
        Critic { vs, q1, q2 }
    }

    fn q(&self, state: &Tensor, action: &Tensor) -> (Tensor, Tensor) {
        let x = Tensor::cat(&[state, action], 1);
        (self.q1.forward(&x), self.q2.forward(&x))
    }
}

/// Losses and temperature of one update, for the progress line.
#[derive(Debug, Clone, Copy, Default)]
pub struct UpdateStats {
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub temperature: f64,
    pub mean_q: f64,
    /// Mean −log π of the actor's sampled actions.
    pub entropy: f64,
}

pub struct Sac {
    pub actor: Actor,
    critic: Critic,
    critic_target: Critic,
    /// (target, online) variable pairs of the critics, for the Polyak update.
    target_pairs: Vec<(Tensor, Tensor)>,
    log_alpha: Tensor,
    alpha_vs: nn::VarStore,
    actor_opt: Adam,
    critic_opt: Adam,
    alpha_opt: Adam,
    target_entropy: f64,
    cfg: SacConfig,
}

impl Sac {
    pub fn new(state_dim: i64, action_dim: i64, cfg: &SacConfig) -> Result<Sac> {
        let actor = Actor::new(state_dim, action_dim, cfg);
        let critic = Critic::new(state_dim, action_dim, cfg);
        let mut critic_target = Critic::new(state_dim, action_dim, cfg);
        critic_target.vs.copy(&critic.vs)?;
        critic_target.vs.freeze();
        let online = critic.vs.variables();
        let mut target_pairs: Vec<(Tensor, Tensor)> =
            critic_target.vs.variables().into_iter().map(|(name, t)| (t, online[&name].shallow_clone())).collect();
        target_pairs.shrink_to_fit();
        let alpha_vs = nn::VarStore::new(Device::Cpu);
        let log_alpha = alpha_vs.root().var("log_alpha", &[1], nn::Init::Const(cfg.init_temperature.ln()));
        Ok(Sac {
            actor_opt: Adam::of_var_store(&actor.vs, cfg.lr),
            critic_opt: Adam::of_var_store(&critic.vs, cfg.lr),
            alpha_opt: Adam::of_var_store(&alpha_vs, cfg.lr),
            actor,
            critic,
            critic_target,
            target_pairs,
            log_alpha,
            alpha_vs,
            target_entropy: -(action_dim as f64),
            cfg: cfg.clone(),
        })
    }

    pub fn update(&mut self, b: &Batch) -> UpdateStats {
        let alpha = self.log_alpha.exp().detach();
        let target = coinbench_models::no_grad(|| {
            let (next_action, next_log_prob) = self.actor.sample(&b.next_state);
            let (q1, q2) = self.critic_target.q(&b.next_state, &next_action);
            let value = q1.minimum(&q2) - &alpha * next_log_prob;
            &b.reward + &b.discount * value
        });
        let (q1, q2) = self.critic.q(&b.state, &b.action);
        let critic_loss = q1.mse_loss(&target, tch::Reduction::Mean) + q2.mse_loss(&target, tch::Reduction::Mean);
        self.critic_opt.backward_step(&critic_loss);

        // The actor's loss reaches the critic, but `backward_step` takes gradients for the
        // actor's parameters only (`Adam::gradients`): the critic's are neither computed nor kept.
        let (action, log_prob) = self.actor.sample(&b.state);
        let (q1, q2) = self.critic.q(&b.state, &action);
        let actor_loss = (&alpha * &log_prob - q1.minimum(&q2)).mean(Kind::Float);
        self.actor_opt.backward_step(&actor_loss);

        let alpha_loss = (self.log_alpha.exp() * (-log_prob.detach() - self.target_entropy)).mean(Kind::Float);
        self.alpha_opt.backward_step(&alpha_loss);

        coinbench_models::no_grad(|| {
            for (target, online) in &mut self.target_pairs {
                let _ = target.lerp_(&*online, self.cfg.tau);
            }
        });
        UpdateStats {
            critic_loss: critic_loss.double_value(&[]),
            actor_loss: actor_loss.double_value(&[]),
            temperature: alpha.double_value(&[0]),
            mean_q: q1.mean(Kind::Float).double_value(&[]),
            entropy: -log_prob.mean(Kind::Float).double_value(&[]),
        }
    }

    fn stores(&self) -> [(&'static str, &nn::VarStore); 4] {
        [
            ("actor", &self.actor.vs),
            ("critic", &self.critic.vs),
            ("critic_target", &self.critic_target.vs),
            ("alpha", &self.alpha_vs),
        ]
    }

    /// Everything the next updates depend on: the networks, the temperature and the
    /// optimisers' moments, named for a checkpoint.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for (store, vs) in self.stores() {
            out.extend(vs.variables().into_iter().map(|(name, t)| (format!("{store}/{name}"), t)));
        }
        out.extend(self.actor_opt.state("actor_opt"));
        out.extend(self.critic_opt.state("critic_opt"));
        out.extend(self.alpha_opt.state("alpha_opt"));
        out
    }

    /// Takes back what `state` saved.
    pub fn restore(&mut self, saved: &HashMap<String, Tensor>) -> Result<()> {
        for (store, vs) in self.stores() {
            for (name, mut var) in vs.variables() {
                let key = format!("{store}/{name}");
                let t = saved.get(&key).with_context(|| format!("the checkpoint has no `{key}`"))?;
                anyhow::ensure!(
                    t.size() == var.size(),
                    "the checkpoint's `{key}` has shape {:?}, not {:?}",
                    t.size(),
                    var.size()
                );
                coinbench_models::no_grad(|| var.copy_(t));
            }
        }
        self.actor_opt.restore(saved, "actor_opt")?;
        self.critic_opt.restore(saved, "critic_opt")?;
        self.alpha_opt.restore(saved, "alpha_opt")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn settings_replace_defaults_and_a_misspelt_one_is_named() {
        let settings = |text: &str| serde_json::from_str::<serde_json::Map<String, serde_json::Value>>(text).unwrap();
        let cfg = SacConfig::default().with(&settings(r#"{"n_step": 3, "batch": 256}"#)).unwrap();
        assert_eq!((cfg.n_step, cfg.batch, cfg.hidden), (3, 256, SacConfig::default().hidden));
        let err = SacConfig::default().with(&settings(r#"{"n_stpe": 3}"#)).unwrap_err().to_string();
        assert!(err.contains("n_stpe"), "{err}");
    }

    #[test]
    fn cards_without_an_init_or_reward_scale_say_kaiming_and_unscaled_and_torch_init_stays_within_its_bound() {
        let mut old = serde_json::to_value(SacConfig { reward_scale: 0.1, ..SacConfig::default() }).unwrap();
        old.as_object_mut().unwrap().remove("init");
        old.as_object_mut().unwrap().remove("reward_scale");
        let old = serde_json::from_value::<SacConfig>(old).unwrap();
        assert_eq!((old.init, old.reward_scale), (LinearInit::KaimingRelu, 1.0));

        // The hidden layer's fan-in is 256: PyTorch's bound 1/16, Kaiming-ReLU's √6 times it.
        let max_hidden_weight = |init| {
            let cfg = SacConfig { init, ..SacConfig::default() };
            let actor = Actor::new(9, 2, &cfg);
            actor.vs.variables()["actor.l1.weight"].abs().max().double_value(&[])
        };
        let torch = max_hidden_weight(LinearInit::Torch);
        assert!(torch <= 1.0 / 16.0 && torch > 0.9 / 16.0, "{torch}");
        assert!(max_hidden_weight(LinearInit::KaimingRelu) > 2.0 / 16.0);
    }
}
