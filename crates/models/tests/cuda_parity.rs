//! The encoders on CUDA give their CPU output (fp32, TF32 out of the way: cuDNN off, so
//! convolutions take libtorch's own kernels, and matrix products default to fp32).
//! Every constant tensor is moved off its value first: as built, CoIn's and the
//! Injector's γ and the adapters' up-projections are 0, which multiplies the add-ons'
//! CUDA kernels (deformable attention, grid_sample, the adapters' MLPs) by zero. Each
//! add-on is checked to change the output by far more than the tolerance, so that a
//! wrong kernel would show.
//! Needs a GPU: without one it reports `SKIPPED` (support/skip.rs), and fails under
//! `COINBENCH_REQUIRE_CUDA=1`. `make gpu-check` runs the full set at the paper's sizes,
//! with cuDNN's TF32 error reported too.

use crate::common;

#[path = "support/skip.rs"]
mod skip;

use coinbench_models::{build_encoder, Addon, ModelId};
use tch::{nn::VarStore, Device, Kind, Tensor};

/// The largest relative error a CUDA fp32 output may have.
const TOLERANCE: f64 = 1e-4;

#[test]
fn encoders_on_cuda_match_the_cpu() {
    if !skip::cuda_or_skip("the CUDA-against-CPU comparison") {
        return;
    }
    tch::Cuda::set_user_enabled_cudnn(false);
    let device = Device::Cuda(0);
    for model in ["vit-ti16", "vit-ti16+coin", "vit-ti16+vitadapter", "vit-ti16+adaptformer64", "resnet50"] {
        let id = ModelId::parse(model).unwrap();
        tch::manual_seed(0);
        let cpu_vs = VarStore::new(Device::Cpu);
        let cpu = build_encoder(&id, cpu_vs.root() / "encoder").unwrap();
        // γ, the zero up-projections, biases and unit norms, the BatchNorm statistics.
        common::perturb_constants(&cpu_vs, 1);
        let mut gpu_vs = VarStore::new(device);
        let gpu = build_encoder(&id, gpu_vs.root() / "encoder").unwrap();
        gpu_vs.copy(&cpu_vs).unwrap();
        let images = Tensor::randn([2, 3, 224, 224], (Kind::Float, Device::Cpu));
        let want = coinbench_models::no_grad(|| cpu.forward_t(&images, false));
        if id.addon != Addon::None {
            // The same backbone weights without the add-on: were the add-on's CUDA path to
            // add nothing, the CUDA output would differ from the CPU's by this much.
            let plain_id = ModelId { addon: Addon::None, ..id };
            let mut plain_vs = VarStore::new(Device::Cpu);
            let plain = build_encoder(&plain_id, plain_vs.root() / "encoder").unwrap();
            plain_vs.copy(&cpu_vs).unwrap();
            let without = coinbench_models::no_grad(|| plain.forward_t(&images, false));
            let effect = common::rel_err(&want, &without);
            eprintln!("{model}: the add-on changes the CPU output by {effect:.2e}");
            assert!(
                effect > 100.0 * TOLERANCE,
                "{model}: the add-on changes the output by {effect:.2e} only, too little for the comparison to see \
                 its CUDA kernels"
            );
        }
        let got = coinbench_models::no_grad(|| gpu.forward_t(&images.to_device(device), false)).to_device(Device::Cpu);
        let err = common::rel_err(&got, &want);
        eprintln!("{model}: CUDA against CPU, relative error {err:.2e}");
        assert!(err <= TOLERANCE, "{model}: {err}");
    }
    tch::Cuda::set_user_enabled_cudnn(true);
}
