//! The exact chunked encoder backward (`encoder_chunk`) gives the unchunked step's
//! gradients and Adam update, for every trainable parameter, with a chunk smaller than
//! the batch's distinct frames that does not divide them: ViT-Ti/16 finetuned, ViT-Ti/16
//! with CoIn under PEFT, and ResNet-50 finetuned (its BatchNorms on their running
//! statistics: `encoder_batch_norm: running`). Frames are 32×32, so each case is cheap.

use coinbench_models::{build_encoder, Encoder, ModelId};
use coinbench_train::optim::{GroupedOptimizer, OptimConfig};
use coinbench_train::policy::{Policy, PolicyConfig};
use coinbench_train::trainer::{batch_gradients, EncoderBatchNorm, Learner, Strategy, TrainConfig, TrainRecipe};
use tch::{nn, Device, Tensor};

use crate::trainer_strategies::synthetic_store;

/// Samples of the synthetic store (episodes of 8 steps): their histories' distinct frames
/// are rows 0, 1, 2, 3, 8, 9, 10: 7 frames, chunked by 3 as 3 + 3 + 1.
const BATCH: [usize; 5] = [0, 2, 3, 9, 10];
const CHUNK: usize = 3;
/// fp32 sums in another order (convolutions pick other algorithms for 3 frames than for 7):
/// a gradient's error relative to its norm, measured up to 1.6e-4 (ResNet-50, whose
/// activations grow through 50 layers at random init); the last chunk (1 of 7 frames)
/// left out is off by about 0.1. Gradients that are zero but for rounding (the key bias's,
/// through the softmax) get `1e-6` of the largest gradient norm as slack.
const GRAD_RTOL: f64 = 1e-3;
/// Adam's first update is lr · g / (|g| + ε) per element: ≈ ±lr (1e-3) where |g| ≫ ε, where
/// the rounding above moves it by under 1e-7; where |g| is rounding noise near ε it is noise
/// too, so the step is compared where |g| > 100 ε. A missing chunk moves it by up to 2 lr.
const STEP_ATOL: f64 = 1e-6;
const GRAD_FLOOR: f64 = 1e-6;

struct Model {
    enc_vs: nn::VarStore,
    encoder: Box<dyn Encoder>,
    pol_vs: nn::VarStore,
    policy: Policy,
}

/// The same model every call (seeded), with only what `strategy` trains requiring grad.
fn model(id: &str, strategy: Strategy) -> Model {
    tch::manual_seed(7);
    let enc_vs = nn::VarStore::new(Device::Cpu);
    let encoder = build_encoder(&ModelId::parse(id).unwrap(), enc_vs.root()).unwrap();
    for (name, t) in enc_vs.variables() {
        if t.requires_grad() && strategy == Strategy::Peft && !encoder.is_added(&name) {
            let _ = t.set_requires_grad(false);
        }
    }
    let pol_vs = nn::VarStore::new(Device::Cpu);
    let policy = Policy::new(&pol_vs.root(), PolicyConfig::new(encoder.feature_dim(), 3, 2));
    Model { enc_vs, encoder, pol_vs, policy }
}

/// The trainable variables in the optimiser's order: the encoder's by name, then the policy's.
fn trainable(m: &Model) -> Vec<Tensor> {
    let sorted = |vs: &nn::VarStore| {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        vars.into_iter().map(|(_, t)| t)
    };
    sorted(&m.enc_vs).chain(sorted(&m.pol_vs)).collect()
}

/// One step's gradients (each parameter's, in the optimiser's order) and the parameters
/// after its Adam update, in the same order.
fn step(
    m: &Model,
    cfg: &TrainConfig,
    store: &coinbench_demos::store::DemoStore,
    chunk: Option<usize>,
) -> (Vec<Tensor>, Vec<Tensor>) {
    let encoder = Some((m.encoder.as_ref(), &m.enc_vs));
    let mut optimizer = GroupedOptimizer::for_encoder_and_policy(encoder, &m.pol_vs, &OptimConfig::paper()).unwrap();
    let learner =
        Learner { encoder: m.encoder.as_ref(), encoder_vs: &m.enc_vs, policy: &m.policy, policy_vs: &m.pol_vs };
    let (_, grads) = batch_gradients(cfg, learner, store, &optimizer, &BATCH, chunk);
    let copies = grads.tensors().iter().map(|g| if g.defined() { g.copy() } else { Tensor::new() }).collect();
    optimizer.step_with(&grads);
    (copies, trainable(m).iter().map(|t| t.detach().copy()).collect())
}

/// Whether `a` equals `b` to within `rtol` of `b`'s norm plus `atol` (both L2).
fn close(a: &Tensor, b: &Tensor, rtol: f64, atol: f64) -> bool {
    (a - b).norm().double_value(&[]) <= rtol * b.norm().double_value(&[]) + atol
}

fn chunked_equals_whole(id: &str, strategy: Strategy, batch_norm: Option<EncoderBatchNorm>) {
    let tmp = tempfile::tempdir().unwrap();
    let store = synthetic_store(&tmp.path().join("demos"));
    let recipe = TrainRecipe { batch_size: BATCH.len(), encoder_batch_norm: batch_norm, ..TrainRecipe::paper() };
    let cfg = TrainConfig {
        crop: 32,
        show_progress: false,
        ..TrainConfig::with_recipe(recipe, strategy, Device::Cpu, 0, id)
    };
    let (whole_grads, whole_params) = step(&model(id, strategy), &cfg, &store, None);
    let (chunk_grads, chunk_params) = step(&model(id, strategy), &cfg, &store, Some(CHUNK));
    let largest = whole_grads.iter().filter(|g| g.defined()).map(|g| g.norm().double_value(&[])).fold(0.0, f64::max);
    let reached = whole_grads.iter().filter(|g| g.defined()).count();
    assert!(
        reached * 2 > whole_grads.len(),
        "{id}: most parameters get a gradient ({reached} of {})",
        whole_grads.len()
    );
    for (i, (w, c)) in whole_grads.iter().zip(&chunk_grads).enumerate() {
        assert_eq!(w.defined(), c.defined(), "{id}: gradient {i} defined on one side only");
        assert!(
            !w.defined() || close(c, w, GRAD_RTOL, 1e-6 * largest),
            "{id}: gradient {i} differs by {:e} of {:e} (L2)",
            (c - w).norm().double_value(&[]),
            w.norm().double_value(&[])
        );
    }
    assert_eq!(whole_params.len(), whole_grads.len());
    for (i, ((w, c), g)) in whole_params.iter().zip(&chunk_params).zip(&whole_grads).enumerate() {
        let compared = if g.defined() { g.abs().gt(GRAD_FLOOR) } else { w.ones_like().to_kind(tch::Kind::Bool) };
        let off = ((c - w).abs() * compared.to_kind(tch::Kind::Float)).max().double_value(&[]);
        assert!(off <= STEP_ATOL, "{id}: parameter {i} differs after the step by {off:e}");
    }
}

#[test]
fn chunked_vit_finetune_equals_the_whole_batch() {
    let _rng = crate::torch_rng();
    chunked_equals_whole("vit-ti16", Strategy::Finetune, None);
}

#[test]
fn chunked_vit_coin_peft_equals_the_whole_batch() {
    let _rng = crate::torch_rng();
    chunked_equals_whole("vit-ti16+coin", Strategy::Peft, Some(EncoderBatchNorm::Running));
}

#[test]
fn chunked_resnet_finetune_equals_the_whole_batch() {
    let _rng = crate::torch_rng();
    chunked_equals_whole("resnet50", Strategy::Finetune, Some(EncoderBatchNorm::Running));
}

/// An encoder whose BatchNorms use batch statistics (CoIn's CNN, by default) cannot be
/// chunked exactly: an explicit `encoder_chunk` is refused with the fix before training.
#[test]
fn a_chunk_of_an_encoder_with_batch_statistics_is_refused() {
    let _rng = crate::torch_rng();
    let tmp = tempfile::tempdir().unwrap();
    let store = synthetic_store(&tmp.path().join("demos"));
    let m = model("vit-ti16+coin", Strategy::Peft);
    let recipe = TrainRecipe { batch_size: 4, encoder_chunk: Some(CHUNK), ..TrainRecipe::paper() };
    let cfg = TrainConfig {
        crop: 32,
        show_progress: false,
        ..TrainConfig::with_recipe(recipe, Strategy::Peft, Device::Cpu, 0, "vit-ti16+coin")
    };
    let learner =
        Learner { encoder: m.encoder.as_ref(), encoder_vs: &m.enc_vs, policy: &m.policy, policy_vs: &m.pol_vs };
    let err = coinbench_train::trainer::train(&cfg, learner, &store, &mut |_, _| Ok(0.0), &mut |_| {}).unwrap_err();
    assert!(err.to_string().contains("set `encoder_batch_norm` to `running`"), "{err}");
}
