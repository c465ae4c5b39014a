//! The encoders on CUDA give their CPU output (fp32, TF32 out of the way: cuDNN off, so
//! convolutions take libtorch's own kernels, and matrix products default to fp32).
//! Needs a GPU: without one it prints that it was skipped. `make gpu-check` runs the
//! full set at the paper's sizes, with cuDNN's TF32 error reported too.

mod common;

use coinbench_models::{build_encoder, ModelId};
use tch::{nn::VarStore, Device, Kind, Tensor};

#[test]
fn encoders_on_cuda_match_the_cpu() {
    if !tch::Cuda::is_available() {
        eprintln!("skipped: no CUDA device visible (encoders_on_cuda_match_the_cpu needs one)");
        return;
    }
    tch::Cuda::set_user_enabled_cudnn(false);
    let device = Device::Cuda(0);
    for model in ["vit-ti16", "vit-ti16+coin", "vit-ti16+vitadapter", "vit-ti16+adaptformer64", "resnet50"] {
        let id = ModelId::parse(model).unwrap();
        tch::manual_seed(0);
        let cpu_vs = VarStore::new(Device::Cpu);
        let cpu = build_encoder(&id, cpu_vs.root() / "encoder").unwrap();
        let mut gpu_vs = VarStore::new(device);
        let gpu = build_encoder(&id, gpu_vs.root() / "encoder").unwrap();
        gpu_vs.copy(&cpu_vs).unwrap();
        let images = Tensor::randn([2, 3, 224, 224], (Kind::Float, Device::Cpu));
        let want = tch::no_grad(|| cpu.forward_t(&images, false));
        let got = tch::no_grad(|| gpu.forward_t(&images.to_device(device), false)).to_device(Device::Cpu);
        let err = common::rel_err(&got, &want);
        eprintln!("{model}: CUDA against CPU, relative error {err:.2e}");
        assert!(err <= 1e-4, "{model}: {err}");
    }
    tch::Cuda::set_user_enabled_cudnn(true);
}
