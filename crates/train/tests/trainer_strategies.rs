//! The training strategies on a tiny synthetic demo set with a real ViT-Ti/16 at 32×32:
//! frozen encodes each frame once and keeps the encoder, finetune changes it, peft
//! changes only the added parameters, evaluation runs on schedule, and BC fits.

use std::collections::HashMap;
use std::path::Path;

use coinbench_demos::store::{DemoMeta, DemoSource, DemoStore, DemoWriter, EpisodeData, ExpertInfo};
use coinbench_models::{build_encoder, Encoder, ModelId};
use coinbench_train::policy::{Policy, PolicyConfig, PolicyInit};
use coinbench_train::trainer::{act, bc_loss, train, Learner, Strategy, TrainConfig, TrainRecipe};
use tch::{nn, Device, Kind, Tensor};

const SIZE: usize = 32;
const EPISODES: usize = 4;
const STEPS: usize = 8;
const ACTION_DIM: usize = 2;
const PROPRIO_DIM: usize = 3;

/// Episodes whose frames are smooth colour patterns of a phase that also sets the action,
/// so the action is a function of the current frame.
pub fn synthetic_store(dir: &Path) -> DemoStore {
    let meta = DemoMeta::new(
        "metaworld-drawer-open",
        coinbench_core::Domain::Metaworld,
        [SIZE, SIZE, 3],
        ACTION_DIM,
        PROPRIO_DIM,
        serde_json::json!({"camera": "corner"}),
        ExpertInfo { name: "synthetic".into(), quality: serde_json::Value::Null, weights_sha256: None },
        DemoSource::Generated,
    );
    let mut writer = DemoWriter::create(dir, meta).unwrap();
    for e in 0..EPISODES {
        let phases: Vec<f32> = (0..STEPS).map(|t| e as f32 * 0.7 + t as f32 * 0.35).collect();
        let mut frames = Vec::with_capacity(STEPS * SIZE * SIZE * 3);
        for &phase in &phases {
            for y in 0..SIZE {
                for x in 0..SIZE {
                    for c in 0..3 {
                        let v = 128.0 + 100.0 * (phase * (c as f32 + 1.0) + (x + 2 * y) as f32 * 0.15).sin();
                        frames.push(v as u8);
                    }
                }
            }
        }
        let actions: Vec<f32> = phases.iter().flat_map(|p| [p.sin(), p.cos()]).collect();
        let proprio: Vec<f32> =
            phases.iter().enumerate().flat_map(|(t, p)| [p.sin(), 0.1 * t as f32, e as f32]).collect();
        writer
            .push_episode(&EpisodeData {
                seed: e as u64,
                init_state: &[],
                frames: &frames,
                actions: &actions,
                proprio: &proprio,
                rewards: &[0.0; STEPS],
                successes: &[false; STEPS],
                success: true,
            })
            .unwrap();
    }
    writer.finish().unwrap()
}

fn build_vit(id: &str, seed: i64) -> (nn::VarStore, Box<dyn Encoder>) {
    tch::manual_seed(seed);
    let vs = nn::VarStore::new(Device::Cpu);
    let encoder = build_encoder(&ModelId::parse(id).unwrap(), vs.root()).unwrap();
    (vs, encoder)
}

fn policy_for(encoder: &dyn Encoder, seed: i64) -> (nn::VarStore, Policy) {
    tch::manual_seed(seed);
    let vs = nn::VarStore::new(Device::Cpu);
    let policy =
        Policy::new(&vs.root(), PolicyConfig::new(encoder.feature_dim(), PROPRIO_DIM as i64, ACTION_DIM as i64));
    (vs, policy)
}

fn config(strategy: Strategy, cache: &Path, epochs: usize) -> TrainConfig {
    let recipe = TrainRecipe { epochs, batch_size: 8, warmup_epochs: 1, ..TrainRecipe::paper() };
    TrainConfig {
        crop: SIZE as i64,
        feature_cache_dir: Some(cache.to_path_buf()),
        encode_batch_size: 16,
        show_progress: false,
        ..TrainConfig::with_recipe(recipe, strategy, Device::Cpu, 100, "vit-ti16 random")
    }
}

fn snapshot(vs: &nn::VarStore) -> HashMap<String, Tensor> {
    vs.variables().into_iter().map(|(n, t)| (n, t.detach().copy())).collect()
}

/// Every variable's `requires_grad`, by name.
fn trainable_flags(vs: &nn::VarStore) -> HashMap<String, bool> {
    vs.variables().into_iter().map(|(n, t)| (n, t.requires_grad())).collect()
}

/// The variables whose `requires_grad` is not what `before` recorded.
fn flags_not_restored(before: &HashMap<String, bool>, vs: &nn::VarStore) -> Vec<String> {
    let after = trainable_flags(vs);
    assert_eq!(after.len(), before.len());
    let mut names: Vec<String> = after.into_iter().filter(|(n, f)| before[n] != *f).map(|(n, _)| n).collect();
    names.sort();
    names
}

/// Freezes the first variable by name, as a caller may: training must leave it frozen, so
/// a restore that sets every flag back to `true` shows, as one that restores only some does.
fn freeze_one(vs: &nn::VarStore) -> String {
    let name = vs.variables().into_keys().min().unwrap();
    let _ = vs.variables()[&name].set_requires_grad(false);
    name
}

fn changed(before: &HashMap<String, Tensor>, vs: &nn::VarStore) -> Vec<String> {
    let mut names: Vec<String> =
        vs.variables().into_iter().filter(|(n, t)| !t.equal(&before[n])).map(|(n, _)| n).collect();
    names.sort();
    names
}

/// The learner of a test: an encoder and a policy with their variable stores.
fn learner<'a>(
    encoder: &'a dyn Encoder,
    enc_vs: &'a nn::VarStore,
    policy: &'a Policy,
    pol_vs: &'a nn::VarStore,
) -> Learner<'a> {
    Learner { encoder, encoder_vs: enc_vs, policy, policy_vs: pol_vs }
}

/// `train` without evaluations or an epoch callback.
fn fit(
    cfg: &TrainConfig,
    learner: Learner,
    store: &DemoStore,
) -> anyhow::Result<coinbench_train::trainer::TrainSummary> {
    train(cfg, learner, store, &mut no_eval, &mut |_| {})
}

fn no_eval(_: usize, _: &coinbench_train::optim::GroupedOptimizer) -> anyhow::Result<f64> {
    Ok(0.0)
}

#[test]
fn frozen_encodes_each_frame_exactly_once_and_keeps_the_encoder() {
    let _rng = crate::torch_rng();
    let tmp = tempfile::tempdir().unwrap();
    let store = synthetic_store(&tmp.path().join("demos"));
    let cache = tmp.path().join("cache");
    let (enc_vs, encoder) = build_vit("vit-ti16", 1);
    let before = snapshot(&enc_vs);
    let frozen_by_caller = freeze_one(&enc_vs);
    let flags_before = trainable_flags(&enc_vs);

    let (pol_vs, policy) = policy_for(encoder.as_ref(), 2);
    let policy_before = snapshot(&pol_vs);
    let cfg = config(Strategy::Frozen, &cache, 2);
    let first = fit(&cfg, learner(encoder.as_ref(), &enc_vs, &policy, &pol_vs), &store).unwrap();
    assert_eq!(first.frames_encoded_for_cache, EPISODES * STEPS, "every demo frame encoded once");
    assert!(!first.feature_cache_hit);
    assert!(changed(&before, &enc_vs).is_empty(), "frozen must not change the encoder");
    assert!(!changed(&policy_before, &pol_vs).is_empty(), "the policy trains");
    let wrong = flags_not_restored(&flags_before, &enc_vs);
    assert!(wrong.is_empty(), "trainable flags not restored ({frozen_by_caller} was frozen): {wrong:?}");

    // Another seed reuses the cache: no frame is encoded again.
    let (pol_vs2, policy2) = policy_for(encoder.as_ref(), 3);
    let cfg2 = TrainConfig { seed: 200, ..cfg.clone() };
    let second = fit(&cfg2, learner(encoder.as_ref(), &enc_vs, &policy2, &pol_vs2), &store).unwrap();
    assert_eq!(second.frames_encoded_for_cache, 0);
    assert!(second.feature_cache_hit);
    assert_eq!(second.feature_cache, first.feature_cache);

    // Other weights are another cache entry.
    let (other_vs, other) = build_vit("vit-ti16", 7);
    let third = fit(&cfg, learner(other.as_ref(), &other_vs, &policy2, &pol_vs2), &store).unwrap();
    assert_eq!(third.frames_encoded_for_cache, EPISODES * STEPS);
    assert_ne!(third.feature_cache, first.feature_cache);
}

#[test]
fn same_seed_same_result() {
    let _rng = crate::torch_rng();
    let tmp = tempfile::tempdir().unwrap();
    let store = synthetic_store(&tmp.path().join("demos"));
    let (enc_vs, encoder) = build_vit("vit-ti16", 1);
    let cfg = config(Strategy::Frozen, &tmp.path().join("cache"), 3);
    // Both runs start from the same initial policy (copied: other tests draw from
    // libtorch's global generator in parallel threads).
    let (init_vs, _init) = policy_for(encoder.as_ref(), 5);
    let run = || {
        let (mut pol_vs, policy) = policy_for(encoder.as_ref(), 5);
        pol_vs.copy(&init_vs).unwrap();
        let summary = fit(&cfg, learner(encoder.as_ref(), &enc_vs, &policy, &pol_vs), &store).unwrap();
        (snapshot(&pol_vs), summary.epochs.last().unwrap().mean_loss)
    };
    let (a, loss_a) = run();
    let (b, loss_b) = run();
    assert_eq!(loss_a, loss_b);
    for (name, t) in &a {
        assert!(t.equal(&b[name]), "{name} differs between identical runs");
    }
}

#[test]
fn finetune_changes_the_encoder() {
    let _rng = crate::torch_rng();
    let tmp = tempfile::tempdir().unwrap();
    let store = synthetic_store(&tmp.path().join("demos"));
    let (enc_vs, encoder) = build_vit("vit-ti16", 1);
    let before = snapshot(&enc_vs);
    let (pol_vs, policy) = policy_for(encoder.as_ref(), 2);
    let cfg = config(Strategy::Finetune, &tmp.path().join("cache"), 1);
    let summary = fit(&cfg, learner(encoder.as_ref(), &enc_vs, &policy, &pol_vs), &store).unwrap();
    assert_eq!(summary.frames_encoded_for_cache, 0);
    assert!(summary.feature_cache.is_none());
    let moved = changed(&before, &enc_vs);
    assert!(moved.iter().any(|n| n.contains("blocks.11.") || n.contains("resblocks.11.")), "{moved:?}");
    assert!(moved.iter().any(|n| n.contains("blocks.0.") || n.contains("resblocks.0.")), "{moved:?}");
    assert!(moved.len() * 2 > enc_vs.trainable_variables().len(), "most encoder tensors move: {moved:?}");
    assert!(summary.epochs[0].encoder_lr.is_some());

    // Micro-batches accumulate gradients into one step per batch.
    let before = snapshot(&enc_vs);
    let cfg = TrainConfig { recipe: TrainRecipe { micro_batch: Some(4), ..cfg.recipe.clone() }, ..cfg };
    fit(&cfg, learner(encoder.as_ref(), &enc_vs, &policy, &pol_vs), &store).unwrap();
    assert!(!changed(&before, &enc_vs).is_empty());
}

#[test]
fn peft_changes_only_the_added_parameters() {
    let _rng = crate::torch_rng();
    let tmp = tempfile::tempdir().unwrap();
    let store = synthetic_store(&tmp.path().join("demos"));
    let (enc_vs, encoder) = build_vit("vit-ti16+adaptformer64", 1);
    assert!(enc_vs.variables().keys().any(|n| encoder.is_added(n)), "the model has added parameters");
    let before = snapshot(&enc_vs);
    let frozen_by_caller = freeze_one(&enc_vs);
    let flags_before = trainable_flags(&enc_vs);
    let (pol_vs, policy) = policy_for(encoder.as_ref(), 2);
    let cfg = config(Strategy::Peft, &tmp.path().join("cache"), 1);
    fit(&cfg, learner(encoder.as_ref(), &enc_vs, &policy, &pol_vs), &store).unwrap();
    let moved = changed(&before, &enc_vs);
    assert!(!moved.is_empty());
    for name in &moved {
        assert!(encoder.is_added(name), "peft changed the backbone's {name}");
    }
    // The backbone's and the added modules' flags are all restored for the caller.
    let wrong = flags_not_restored(&flags_before, &enc_vs);
    assert!(wrong.is_empty(), "trainable flags not restored ({frozen_by_caller} was frozen): {wrong:?}");

    // Without added parameters peft has nothing to train in the encoder: a clear error.
    let (plain_vs, plain) = build_vit("vit-ti16", 1);
    let (pol_vs, policy) = policy_for(plain.as_ref(), 2);
    let err = fit(&cfg, learner(plain.as_ref(), &plain_vs, &policy, &pol_vs), &store).unwrap_err();
    assert!(err.to_string().contains("peft"), "{err}");
}

#[test]
fn evaluation_runs_after_cortexbenchs_epochs_and_at_the_last() {
    let _rng = crate::torch_rng();
    let tmp = tempfile::tempdir().unwrap();
    let store = synthetic_store(&tmp.path().join("demos"));
    let (enc_vs, encoder) = build_vit("vit-ti16", 1);
    let (pol_vs, policy) = policy_for(encoder.as_ref(), 2);
    let cfg = config(Strategy::Frozen, &tmp.path().join("cache"), 12);
    let mut calls = Vec::new();
    let mut eval = |epoch: usize, _: &coinbench_train::optim::GroupedOptimizer| -> anyhow::Result<f64> {
        calls.push(epoch);
        Ok(match epoch {
            6 => 80.0,
            11 => 80.0,
            _ => 40.0,
        })
    };
    let mut seen = Vec::new();
    let summary = train(
        &cfg,
        Learner { encoder: encoder.as_ref(), encoder_vs: &enc_vs, policy: &policy, policy_vs: &pol_vs },
        &store,
        &mut eval,
        &mut |r| seen.push(r.epoch),
    )
    .unwrap();
    // CortexBench's 0-based `epoch % 5 == 0 and epoch > 0`, or the last: after 6, 11 and 12.
    assert_eq!(calls, [6, 11, 12]);
    assert_eq!(seen, (1..=12).collect::<Vec<_>>());
    assert_eq!(summary.best_score, Some(80.0));
    assert_eq!(summary.best_epoch, Some(11), "a tie goes to the later evaluation");
    let scored: Vec<usize> = summary.epochs.iter().filter(|r| r.score.is_some()).map(|r| r.epoch).collect();
    assert_eq!(scored, [6, 11, 12]);
}

#[test]
fn behaviour_cloning_fits_the_demos() {
    let _rng = crate::torch_rng();
    let tmp = tempfile::tempdir().unwrap();
    let store = synthetic_store(&tmp.path().join("demos"));
    let (enc_vs, encoder) = build_vit("vit-ti16", 1);
    let (pol_vs, policy) = policy_for(encoder.as_ref(), 2);
    let initial =
        bc_loss(encoder.as_ref(), &policy, &store, 0..store.num_frames(), SIZE as i64, Device::Cpu, 16).unwrap();
    let cfg = config(Strategy::Frozen, &tmp.path().join("cache"), 80);
    let summary = fit(&cfg, learner(encoder.as_ref(), &enc_vs, &policy, &pol_vs), &store).unwrap();
    let fitted =
        bc_loss(encoder.as_ref(), &policy, &store, 0..store.num_frames(), SIZE as i64, Device::Cpu, 16).unwrap();
    eprintln!("BC loss on the demos: {initial:.4} before, {fitted:.4} after training");
    assert!(fitted < 0.1 * initial, "loss {initial} → {fitted}");
    assert!(summary.epochs.last().unwrap().mean_loss < 0.2 * summary.epochs[0].mean_loss);
}

/// `act` against a computation written out here: each frame cropped at torchvision's
/// offsets and ImageNet-normalised by hand, encoded alone, and the three features of a
/// history fused as Flare's `[e1 − e0, e2 − e1, e2, proprio]` before the policy. Frames of
/// 35×36 make the crop real (surpluses 3 and 4: offsets round(1.5) = 2 and 2).
#[test]
fn act_runs_encoder_and_policy_on_frame_histories() {
    let _rng = crate::torch_rng();
    let (_enc_vs, encoder) = build_vit("vit-ti16", 1);
    // PyTorch's init (input BatchNorm γ = 1): under mjrl's γ = 0.01 the features move the
    // actions so little beside the output layer's bias that a wrong crop or normalisation
    // would hide inside the tolerance.
    tch::manual_seed(2);
    let pol_vs = nn::VarStore::new(Device::Cpu);
    let config = PolicyConfig::new(encoder.feature_dim(), PROPRIO_DIM as i64, ACTION_DIM as i64);
    let policy = Policy::new(&pol_vs.root(), config.with_init(PolicyInit::Torch));
    let (n, h, w, crop) = (2i64, 35i64, 36i64, SIZE as i64);
    let pixels: Vec<u8> = (0..n * 3 * h * w * 3).map(|i| ((i * 37 + (i / 97) * 11) % 256) as u8).collect();
    let frames = Tensor::from_slice(&pixels).view([n, 3, h, w, 3]);
    let proprio = Tensor::from_slice(&[0.1f32, 0.2, 0.3, 0.4, 0.5, 0.6]).view([n, PROPRIO_DIM as i64]);
    let actions = act(encoder.as_ref(), &policy, &frames, Some(&proprio), crop);
    assert_eq!(actions.size(), [n, ACTION_DIM as i64]);
    assert_eq!(actions.kind(), Kind::Float);

    // vit-ti16 is a timm ViT: ImageNet's mean and std on [0, 1] pixels.
    let mean = Tensor::from_slice(&[0.485f32, 0.456, 0.406]);
    let std = Tensor::from_slice(&[0.229f32, 0.224, 0.225]);
    let (top, left) = (2, 2);
    let encode_one = |frame: Tensor| {
        let x = frame.narrow(0, top, crop).narrow(1, left, crop).to_kind(Kind::Float) / 255.0;
        let x = ((x - &mean) / &std).permute([2, 0, 1]).unsqueeze(0);
        encoder.forward_t(&x, false).squeeze_dim(0)
    };
    let by_hand = |frames: &Tensor| {
        coinbench_models::no_grad(|| {
            let fused: Vec<Tensor> = (0..n)
                .map(|i| {
                    let e: Vec<Tensor> = (0..3).map(|t| encode_one(frames.get(i).get(t))).collect();
                    Tensor::cat(&[&e[1] - &e[0], &e[2] - &e[1], e[2].shallow_clone(), proprio.get(i)], 0)
                })
                .collect();
            policy.forward_t(&Tensor::stack(&fused, 0), false)
        })
    };
    let expected = by_hand(&frames);
    let scale = expected.abs().max().double_value(&[]);
    let err = (&actions - &expected).abs().max().double_value(&[]);
    assert!(err <= 1e-4 * scale, "act differs from the hand computation by {err} (actions up to {scale})");
    // The comparison can fail: the same frames in the other order give other actions.
    let reversed = by_hand(&frames.flip([1]));
    let moved = (&reversed - &expected).abs().max().double_value(&[]);
    eprintln!("act vs by hand: {err:.2e} (actions up to {scale:.3}); the history reversed moves them {moved:.3}");
    assert!(moved > 100.0 * err.max(1e-4 * scale), "order of the history changed the actions by only {moved}");
}

#[test]
fn a_policy_that_does_not_fit_the_demos_is_refused() {
    let _rng = crate::torch_rng();
    let tmp = tempfile::tempdir().unwrap();
    let store = synthetic_store(&tmp.path().join("demos"));
    let (enc_vs, encoder) = build_vit("vit-ti16", 1);
    let pol_vs = nn::VarStore::new(Device::Cpu);
    let policy = Policy::new(&pol_vs.root(), PolicyConfig::new(encoder.feature_dim(), PROPRIO_DIM as i64, 5));
    let cfg = config(Strategy::Frozen, &tmp.path().join("cache"), 1);
    let err = fit(&cfg, learner(encoder.as_ref(), &enc_vs, &policy, &pol_vs), &store).unwrap_err();
    assert!(err.to_string().contains("5 actions") && err.to_string().contains("have 2"), "{err}");
}

/// Finetunes a fresh ViT-Ti and policy for 4 epochs, resuming after `resume` (the weights
/// and, when `with_optimizer`, the optimiser state of epoch 2 from `dir`); returns every
/// variable at the end. The unbroken run (`resume` None) writes that epoch-2 snapshot.
fn finetune_four_epochs(
    dir: &Path,
    store: &DemoStore,
    resume: Option<bool>,
) -> (HashMap<String, Tensor>, HashMap<String, Tensor>) {
    let (mut enc_vs, encoder) = build_vit("vit-ti16", 1);
    let (mut pol_vs, policy) = policy_for(encoder.as_ref(), 2);
    let mut cfg = config(Strategy::Finetune, &dir.join("cache"), 4);
    cfg.recipe.eval_every = 1;
    let state = dir.join("optimizer.safetensors");
    if let Some(with_optimizer) = resume {
        coinbench_models::no_grad(|| {
            enc_vs.load(dir.join("encoder.safetensors")).unwrap();
            pol_vs.load(dir.join("policy.safetensors")).unwrap();
        });
        cfg.resume_after_epoch = 2;
        cfg.resume_optimizer = with_optimizer.then(|| state.clone());
    }
    let mut eval = |epoch: usize, optimizer: &coinbench_train::optim::GroupedOptimizer| -> anyhow::Result<f64> {
        if epoch == 2 && resume.is_none() {
            enc_vs.save(dir.join("encoder.safetensors"))?;
            pol_vs.save(dir.join("policy.safetensors"))?;
            optimizer.save_state(&state)?;
        }
        Ok(0.0)
    };
    let learner = learner(encoder.as_ref(), &enc_vs, &policy, &pol_vs);
    train(&cfg, learner, store, &mut eval, &mut |_| {}).unwrap();
    (snapshot(&enc_vs), snapshot(&pol_vs))
}

#[test]
fn a_resumed_run_equals_an_unbroken_one_bit_for_bit() {
    let _rng = crate::torch_rng();
    let tmp = tempfile::tempdir().unwrap();
    let store = synthetic_store(&tmp.path().join("demos"));
    let unbroken = finetune_four_epochs(tmp.path(), &store, None);
    let resumed = finetune_four_epochs(tmp.path(), &store, Some(true));
    let restarted = finetune_four_epochs(tmp.path(), &store, Some(false));
    let differing = |a: &HashMap<String, Tensor>, b: &HashMap<String, Tensor>| {
        let mut names: Vec<&String> = a.keys().filter(|n| !a[*n].equal(&b[*n])).collect();
        names.sort();
        names.into_iter().cloned().collect::<Vec<_>>()
    };
    assert!(differing(&unbroken.0, &resumed.0).is_empty(), "encoder: {:?}", differing(&unbroken.0, &resumed.0));
    assert!(differing(&unbroken.1, &resumed.1).is_empty(), "policy: {:?}", differing(&unbroken.1, &resumed.1));
    // Without the optimiser's moments the same weights and data order give other steps.
    assert!(!differing(&unbroken.1, &restarted.1).is_empty(), "restarting Adam's moments changed nothing");
}
