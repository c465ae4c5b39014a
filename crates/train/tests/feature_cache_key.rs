//! The frozen-feature cache key names the device kind and the fp32 precision: features
//! made on the CPU are not reused by a CUDA run, nor TF32 ones by an IEEE run (they differ
//! at fp32 rounding, ≈1e-3 with TF32), while settings that do not change the numbers on a
//! device (TF32 on the CPU) keep the key.

use coinbench_models::{build_encoder, ModelId};
use coinbench_train::trainer::{feature_cache_key, Strategy, TrainConfig, TrainRecipe};
use tch::{nn, Device};

use crate::trainer_strategies::synthetic_store;

#[test]
fn the_cache_key_changes_with_the_device_kind_and_the_precision() {
    let _rng = crate::torch_rng();
    let tmp = tempfile::tempdir().unwrap();
    let store = synthetic_store(&tmp.path().join("demos"));
    tch::manual_seed(1);
    let vs = nn::VarStore::new(Device::Cpu);
    let encoder = build_encoder(&ModelId::parse("vit-ti16").unwrap(), vs.root()).unwrap();
    let key = |device: Device, tf32: Option<bool>| {
        let recipe = TrainRecipe { tf32, ..TrainRecipe::paper() };
        let cfg = TrainConfig::with_recipe(recipe, Strategy::Frozen, device, 100, "vit-ti16 random");
        feature_cache_key(&cfg, encoder.as_ref(), &vs, &store)
    };
    let cpu = key(Device::Cpu, None);
    assert_eq!(cpu, key(Device::Cpu, Some(true)), "TF32 changes nothing on the CPU");
    let cuda = key(Device::Cuda(0), None);
    assert_ne!(cpu, cuda, "CPU and CUDA features share a key");
    assert_eq!(cuda, key(Device::Cuda(1), Some(false)), "another GPU index or an explicit off is the same numerics");
    assert_ne!(cuda, key(Device::Cuda(0), Some(true)), "TF32 features share the IEEE key");
}
