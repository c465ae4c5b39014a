//! Parameter groups: layer-wise decay, weight-decay exemptions, per-group rates, the
//! optimiser state a resume takes back, and the warm-up + cosine schedule.

use coinbench_models::config::addon_config;
use coinbench_models::{build_encoder, build_encoder_with, Addon, Encoder, EncoderConfig, Flavour, ModelId, ViTConfig};
use coinbench_train::optim::{plan_encoder, plan_policy, GroupedOptimizer, LrSchedule, OptimConfig, Owner, ParamPlan};
use coinbench_train::policy::{Policy, PolicyConfig};
use tch::{nn, Device, Kind, Tensor};

fn tiny_vit(vs: &nn::VarStore) -> Box<dyn Encoder> {
    build_encoder(&ModelId::parse("vit-ti16").unwrap(), vs.root()).unwrap()
}

fn plan_of<'a>(plans: &'a [(ParamPlan, Tensor)], name: &str) -> &'a ParamPlan {
    &plans.iter().find(|(p, _)| p.name == name).unwrap_or_else(|| panic!("no parameter {name}")).0
}

#[test]
fn block_i_gets_base_times_decay_to_the_depth_minus_i() {
    let _rng = crate::torch_rng();
    let vs = nn::VarStore::new(Device::Cpu);
    let encoder = tiny_vit(&vs);
    let depth = encoder.depth();
    let cfg = OptimConfig::default();
    let plans = plan_encoder(encoder.as_ref(), &vs, &cfg);
    assert_eq!(plans.len(), vs.trainable_variables().len());
    // The layer of a parameter from its checkpoint key, independently of the encoder's
    // own bookkeeping: embeddings 0, block N at N + 1, the final norm depth + 1.
    let layer_of_key = |name: &str| -> usize {
        match name.split("blocks.").nth(1) {
            Some(rest) => rest.split('.').next().unwrap().parse::<usize>().unwrap() + 1,
            None if ["cls_token", "pos_embed", "patch_embed"].iter().any(|k| name.contains(k)) => 0,
            None => depth + 1,
        }
    };
    let mut layers_seen = std::collections::BTreeSet::new();
    for (plan, _) in &plans {
        let layer = layer_of_key(&plan.name);
        assert_eq!(plan.layer_id, Some(layer), "{}", plan.name);
        layers_seen.insert(layer);
        let expected = cfg.encoder_lr * 0.75f64.powi((depth + 1 - layer) as i32);
        assert!((plan.lr - expected).abs() < 1e-15, "{}: {} vs {expected}", plan.name, plan.lr);
        if layer >= 1 && layer <= depth {
            let block = layer - 1;
            let by_block = cfg.encoder_lr * 0.75f64.powi((depth - block) as i32);
            assert!((plan.lr - by_block).abs() < 1e-15, "{}", plan.name);
        }
    }
    assert_eq!(layers_seen.len(), depth + 2, "embeddings, every block and the final norm: {layers_seen:?}");
    // The last block trains at 0.75 × base, the first at 0.75^depth × base, the rest at base.
    let lrs: Vec<f64> = plans.iter().map(|(p, _)| p.lr).collect();
    let max = lrs.iter().cloned().fold(0.0, f64::max);
    assert!((max - cfg.encoder_lr).abs() < 1e-15);
    let min = lrs.iter().cloned().fold(1.0, f64::min);
    assert!((min - cfg.encoder_lr * 0.75f64.powi(depth as i32 + 1)).abs() < 1e-15, "embeddings get decay^(depth+1)");

    // Layer decay 1.0 switches it off.
    let flat = plan_encoder(encoder.as_ref(), &vs, &OptimConfig { layer_decay: 1.0, ..cfg.clone() });
    assert!(flat.iter().all(|(p, _)| p.lr == cfg.encoder_lr));
}

#[test]
fn norms_biases_and_embeddings_get_no_weight_decay() {
    let _rng = crate::torch_rng();
    let vs = nn::VarStore::new(Device::Cpu);
    let encoder = tiny_vit(&vs);
    let plans = plan_encoder(encoder.as_ref(), &vs, &OptimConfig::default());
    let mut decayed = 0;
    for (plan, tensor) in &plans {
        let exempt = tensor.dim() <= 1
            || plan.name.ends_with("bias")
            || plan.name.contains("pos_embed")
            || plan.name.contains("cls_token");
        assert_eq!(plan.weight_decay, if exempt { 0.0 } else { 0.05 }, "{}", plan.name);
        decayed += (!exempt) as usize;
    }
    assert!(decayed > 0);
    let names: Vec<&str> = plans.iter().map(|(p, _)| p.name.as_str()).collect();
    let qkv = names.iter().find(|n| n.contains("qkv.weight")).expect("a qkv weight");
    assert_eq!(plan_of(&plans, qkv).weight_decay, 0.05);
    for n in names.iter().filter(|n| n.contains("pos_embed") || n.contains("cls_token") || n.contains("norm")) {
        assert_eq!(plan_of(&plans, n).weight_decay, 0.0, "{n}");
    }
    // CLIP's tables and CoIn's, exempt by the roles their builders record.
    let vit = ViTConfig::custom(Flavour::Clip, 64, 2, 2, 16);
    let clip_cfg = EncoderConfig::Vit { addon: addon_config(Addon::Coin, &vit), vit };
    let clip_vs = nn::VarStore::new(Device::Cpu);
    let clip = build_encoder_with(&clip_cfg, clip_vs.root() / "visual").unwrap();
    let clip_plans = plan_encoder(clip.as_ref(), &clip_vs, &OptimConfig::default());
    let decay_of = |suffix: &str| {
        let found: Vec<f64> =
            clip_plans.iter().filter(|(p, _)| p.name.ends_with(suffix)).map(|(p, _)| p.weight_decay).collect();
        assert!(!found.is_empty(), "no parameter ends with {suffix}");
        found
    };
    for table in ["positional_embedding", "class_embedding", "level_embed", "gamma", "conv1.weight"] {
        let expected = if table == "conv1.weight" { 0.05 } else { 0.0 };
        assert!(decay_of(table).iter().all(|&wd| wd == expected), "{table}: {:?}", decay_of(table));
    }
    assert!(decay_of("mlp.c_fc.weight").iter().all(|&wd| wd == 0.05));
    // Weight decay 0 (the ablation) gives 0 everywhere.
    let none = plan_encoder(encoder.as_ref(), &vs, &OptimConfig { weight_decay: 0.0, ..OptimConfig::default() });
    assert!(none.iter().all(|(p, _)| p.weight_decay == 0.0));
}

#[test]
fn policy_uses_adam_at_its_own_rate() {
    let _rng = crate::torch_rng();
    let vs = nn::VarStore::new(Device::Cpu);
    let _policy = Policy::new(&vs.root(), PolicyConfig::new(8, 0, 2));
    let cfg = OptimConfig { policy_lr: 3e-4, ..OptimConfig::default() };
    let plans = plan_policy(&vs, &cfg);
    assert_eq!(plans.len(), vs.trainable_variables().len());
    assert!(plans.iter().all(|(p, _)| p.lr == 3e-4 && p.weight_decay == 0.0 && p.owner == Owner::Policy));
}

/// One parameter of one element with gradient 1: Adam's first step moves it by lr.
fn scalar_param(vs: &nn::VarStore, name: &str) -> Tensor {
    vs.root().var(name, &[1], nn::Init::Const(1.0))
}

#[test]
fn each_group_gets_its_rate_and_the_schedule_scales_only_the_encoder() {
    let _rng = crate::torch_rng();
    let enc_vs = nn::VarStore::new(Device::Cpu);
    let pol_vs = nn::VarStore::new(Device::Cpu);
    let fast = scalar_param(&enc_vs, "fast");
    let slow = scalar_param(&enc_vs, "slow");
    let policy = scalar_param(&pol_vs, "w");
    let plan = |owner, name: &str, lr, t: &Tensor| {
        (ParamPlan { owner, name: name.into(), layer_id: None, lr, weight_decay: 0.0 }, t.shallow_clone())
    };
    let mut opt = GroupedOptimizer::new(vec![
        plan(Owner::Encoder, "fast", 1e-2, &fast),
        plan(Owner::Encoder, "slow", 1e-4, &slow),
        plan(Owner::Policy, "w", 1e-3, &policy),
    ])
    .unwrap();
    assert_eq!(opt.groups().len(), 3);
    opt.set_lr_factor(Owner::Encoder, 0.5).unwrap();
    assert_eq!(opt.lr_of(Owner::Encoder, "fast"), Some(5e-3));
    assert_eq!(opt.lr_of(Owner::Policy, "w"), Some(1e-3));
    opt.backward_step(&(&fast + &slow + &policy).sum(Kind::Float));
    let moved = |t: &Tensor| 1.0 - t.double_value(&[0]);
    assert!((moved(&fast) - 5e-3).abs() < 1e-6, "{}", moved(&fast));
    assert!((moved(&slow) - 5e-5).abs() < 1e-8, "{}", moved(&slow));
    assert!((moved(&policy) - 1e-3).abs() < 1e-7, "{}", moved(&policy));
}

#[test]
fn weight_decay_is_decoupled_and_per_group() {
    let _rng = crate::torch_rng();
    let vs = nn::VarStore::new(Device::Cpu);
    let decayed = scalar_param(&vs, "decayed");
    let exempt = scalar_param(&vs, "exempt");
    let plan = |name: &str, wd, t: &Tensor| {
        (
            ParamPlan { owner: Owner::Encoder, name: name.into(), layer_id: None, lr: 0.1, weight_decay: wd },
            t.shallow_clone(),
        )
    };
    let mut opt = GroupedOptimizer::new(vec![plan("decayed", 0.5, &decayed), plan("exempt", 0.0, &exempt)]).unwrap();
    // A zero gradient: only weight decay can move a parameter.
    opt.backward_step(&((&decayed + &exempt) * 0.0).sum(Kind::Float));
    assert!((decayed.double_value(&[0]) - (1.0 - 0.1 * 0.5)).abs() < 1e-6);
    assert_eq!(exempt.double_value(&[0]), 1.0);
}

/// A policy of two parameter groups and its optimiser, stepped on a fixed loss.
struct Stepper {
    w: Tensor,
    b: Tensor,
    opt: GroupedOptimizer,
}

impl Stepper {
    fn new() -> Stepper {
        let vs = nn::VarStore::new(Device::Cpu);
        let w = vs.root().var_copy("w", &Tensor::from_slice(&[0.3f32, -1.2, 2.0]));
        let b = vs.root().var_copy("b", &Tensor::from_slice(&[0.1f32]));
        let plan = |name: &str, wd, t: &Tensor| {
            (
                ParamPlan { owner: Owner::Encoder, name: name.into(), layer_id: None, lr: 0.05, weight_decay: wd },
                t.shallow_clone(),
            )
        };
        let opt = GroupedOptimizer::new(vec![plan("w", 0.05, &w), plan("b", 0.0, &b)]).unwrap();
        Stepper { w, b, opt }
    }

    fn step(&mut self, k: usize) {
        self.opt.set_lr_factor(Owner::Encoder, 1.0 / (1 + k) as f64).unwrap();
        let x = Tensor::from_slice(&[1.0f32, 2.0, -0.5]) * (k as f64 + 1.0).sin();
        self.opt.backward_step(&((&self.w * x).sum(Kind::Float) + &self.b).square());
    }

    fn params(&self) -> Vec<f32> {
        let mut v = Vec::<f32>::try_from(&self.w).unwrap();
        v.extend(Vec::<f32>::try_from(&self.b).unwrap());
        v
    }

    fn load_from(&mut self, other: &Stepper) {
        coinbench_models::no_grad(|| {
            self.w.copy_(&other.w);
            self.b.copy_(&other.b);
        });
    }
}

#[test]
fn a_restored_optimiser_state_continues_bit_for_bit() {
    let _rng = crate::torch_rng();
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("optimizer.safetensors");
    let mut unbroken = Stepper::new();
    for k in 0..3 {
        unbroken.step(k);
    }
    unbroken.opt.save_state(&state).unwrap();
    // The weights and the moments taken back: the next steps are the unbroken run's.
    let mut resumed = Stepper::new();
    resumed.load_from(&unbroken);
    resumed.opt.load_state(&state).unwrap();
    assert_eq!(resumed.opt.steps(), 3);
    // The weights alone, moments restarted: Adam's next steps differ.
    let mut restarted = Stepper::new();
    restarted.load_from(&unbroken);
    for k in 3..6 {
        unbroken.step(k);
        resumed.step(k);
        restarted.step(k);
    }
    assert_eq!(resumed.params(), unbroken.params());
    assert_ne!(restarted.params(), unbroken.params(), "restarting the moments should change the steps");

    // A state saved for other parameters is refused, naming what is missing.
    let vs = nn::VarStore::new(Device::Cpu);
    let other = vs.root().var("v", &[2], nn::Init::Const(0.0));
    let plan = ParamPlan { owner: Owner::Policy, name: "v".into(), layer_id: None, lr: 0.1, weight_decay: 0.0 };
    let mut wrong = GroupedOptimizer::new(vec![(plan, other)]).unwrap();
    let err = format!("{:#}", wrong.load_state(&state).unwrap_err());
    assert!(err.contains("holds 5 tensors, this run's optimiser 3"), "{err}");
}

#[test]
fn schedule_warms_up_linearly_then_follows_a_cosine() {
    let _rng = crate::torch_rng();
    let s = LrSchedule::new(2, 10, 5, true); // 10 warm-up steps of 50
    assert_eq!(s.warmup_steps, 10);
    assert!((s.factor(0) - 0.1).abs() < 1e-12);
    assert!((s.factor(4) - 0.5).abs() < 1e-12);
    assert!((s.factor(9) - 1.0).abs() < 1e-12);
    assert!((s.factor(10) - 1.0).abs() < 1e-12);
    assert!((s.factor(30) - 0.5).abs() < 1e-12, "half way through the decay");
    assert!(s.factor(49) < 0.01);
    assert!(s.factor(20) > s.factor(21));
    let constant = LrSchedule::new(2, 10, 5, false);
    assert!((constant.factor(4) - 0.5).abs() < 1e-12);
    assert_eq!(constant.factor(40), 1.0);
    let no_warmup = LrSchedule::new(0, 4, 5, true);
    assert_eq!(no_warmup.factor(0), 1.0);
}
