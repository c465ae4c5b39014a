//! The encoders on CUDA give their CPU output in fp32 with TF32 off (matrix products and
//! cuDNN convolutions set to `ieee` through `fp32_precision`, as runs are by default):
//! cuDNN stays on, so the kernels compared are the ones training uses.
//! Every constant tensor is moved off its value first: as built, CoIn's and the
//! Injector's γ and the adapters' up-projections are 0, which multiplies the add-ons'
//! CUDA kernels (deformable attention, grid_sample, the adapters' MLPs) by zero. Each
//! add-on is checked to change the output by far more than the tolerance, so that a
//! wrong kernel would show. Also compared: the training input path (uint8 frames cropped
//! and normalised on the device, channels-last strided, as `encode_frames` feeds them),
//! one step's gradients, and the initial values of a model built for CUDA (`build_on`).
//! Needs a GPU: without one it reports `SKIPPED` (support/skip.rs), and fails under
//! `COINBENCH_REQUIRE_CUDA=1`. `make gpu-check` runs the full set at the paper's sizes,
//! with cuDNN's TF32 error reported too.

use crate::common;

#[path = "support/skip.rs"]
mod skip;

use coinbench_models::{build_encoder, build_on, preprocess, Addon, Encoder, ModelId};
use tch::{nn::VarStore, Device, Kind, Tensor};

/// The largest relative error a CUDA fp32 output may have.
const TOLERANCE: f64 = 1e-4;

#[test]
fn encoders_on_cuda_match_the_cpu() {
    if !skip::cuda_or_skip("the CUDA-against-CPU comparison") {
        return;
    }
    tf32_off();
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
}

/// fp32 everywhere: what a run uses unless `tf32` is set (the flags are process-wide, and
/// every test here wants them off).
fn tf32_off() {
    coinbench_sim::torch_state::set_torch_tf32(false, false).unwrap();
}

/// A model's store and encoder.
type Built = (VarStore, Box<dyn Encoder>);

/// A CPU model of `model` with its constants perturbed (seed 0), and the same on CUDA.
fn cpu_and_cuda(model: &str) -> (Built, Built) {
    let id = ModelId::parse(model).unwrap();
    tch::manual_seed(0);
    let cpu = build_on(Device::Cpu, |vs| build_encoder(&id, vs.root() / "encoder")).unwrap();
    common::perturb_constants(&cpu.0, 1);
    let cuda = build_on(Device::Cuda(0), |vs| {
        let encoder = build_encoder(&id, vs.root() / "encoder")?;
        vs.copy(&cpu.0)?;
        Ok(encoder)
    })
    .unwrap();
    (cpu, cuda)
}

/// uint8 frames `N×256×256×3`, centre-cropped to 224 and normalised on their device (the
/// training path: `crop_normalize`, as `encode_frames` runs it), then encoded.
fn encode_u8(encoder: &dyn Encoder, frames: &Tensor, train: bool) -> Tensor {
    encoder.forward_t(&preprocess::crop_normalize(frames, 224, &encoder.normalization()), train)
}

#[test]
fn uint8_frames_encode_on_cuda_as_on_the_cpu() {
    if !skip::cuda_or_skip("the CUDA-against-CPU comparison of uint8 frames") {
        return;
    }
    tf32_off();
    for model in ["vit-ti16", "vit-ti16+coin", "resnet50"] {
        let ((_cpu_vs, cpu), (_cuda_vs, cuda)) = cpu_and_cuda(model);
        let frames = Tensor::randint(256, [3, 256, 256, 3], (Kind::Uint8, Device::Cpu));
        let want = coinbench_models::no_grad(|| encode_u8(cpu.as_ref(), &frames, false));
        let got = coinbench_models::no_grad(|| encode_u8(cuda.as_ref(), &frames.to_device(Device::Cuda(0)), false));
        let err = common::rel_err(&got.to_device(Device::Cpu), &want);
        eprintln!("{model}: uint8 frames, CUDA against CPU, relative error {err:.2e}");
        assert!(err <= TOLERANCE, "{model}: {err}");
    }
}

/// One training step's gradients (encoder in training mode on uint8 frames, a fixed
/// random readout of the features): on CUDA as on the CPU, parameter by parameter, to a
/// backward's fp32 rounding (sums over the batch and the tokens in other orders).
#[test]
fn one_step_gradients_on_cuda_match_the_cpu() {
    if !skip::cuda_or_skip("the CUDA-against-CPU gradient comparison") {
        return;
    }
    tf32_off();
    const GRAD_TOLERANCE: f64 = 1e-3;
    for model in ["vit-ti16", "vit-ti16+coin", "resnet50"] {
        let ((cpu_vs, cpu), (cuda_vs, cuda)) = cpu_and_cuda(model);
        let frames = Tensor::randint(256, [4, 256, 256, 3], (Kind::Uint8, Device::Cpu));
        let readout = Tensor::randn([cpu.feature_dim(), 2], (Kind::Float, Device::Cpu));
        let grads = |encoder: &dyn Encoder, vs: &VarStore, device: Device| {
            let mut vars: Vec<(String, Tensor)> =
                vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
            vars.sort_by(|a, b| a.0.cmp(&b.0));
            let features = encode_u8(encoder, &frames.to_device(device), true);
            let loss = features.matmul(&readout.to_device(device)).square().mean(Kind::Float);
            let params: Vec<&Tensor> = vars.iter().map(|(_, t)| t).collect();
            let names: Vec<String> = vars.iter().map(|(n, _)| n.clone()).collect();
            (names, Tensor::run_backward(&[loss], &params, false, false))
        };
        let (names, want) = grads(cpu.as_ref(), &cpu_vs, Device::Cpu);
        let (_, got) = grads(cuda.as_ref(), &cuda_vs, Device::Cuda(0));
        // Gradients that are zero but for rounding (the key bias's, through the softmax)
        // get 1e-6 of the largest gradient norm as slack: their relative error is noise.
        let norm = |t: &Tensor| t.to_kind(Kind::Double).norm().double_value(&[]);
        let largest = want.iter().filter(|w| w.defined()).map(norm).fold(0.0, f64::max);
        let mut worst = (0.0, String::new());
        for ((name, w), g) in names.iter().zip(&want).zip(&got) {
            assert_eq!(w.defined(), g.defined(), "{model}: {name} has a gradient on one device only");
            if !w.defined() {
                continue;
            }
            let err = norm(&(g.to_device(Device::Cpu) - w)) / (norm(w) + 1e-6 * largest);
            if err > worst.0 {
                worst = (err, name.clone());
            }
        }
        eprintln!(
            "{model}: one step's gradients, CUDA against CPU, worst relative error {:.2e} ({})",
            worst.0, worst.1
        );
        assert!(worst.0 <= GRAD_TOLERANCE, "{model}: {} differs by {:.2e}", worst.1, worst.0);
    }
}

/// A model built for CUDA starts as the CPU-built one with the same seed, value for value:
/// its initialisation is drawn on the CPU (`build_on`), not from the CUDA generator.
#[test]
fn a_model_built_for_cuda_starts_as_on_the_cpu() {
    if !skip::cuda_or_skip("building a model for CUDA") {
        return;
    }
    let build = |device: Device| {
        tch::manual_seed(100);
        let id = ModelId::parse("vit-ti16+coin").unwrap();
        build_on(device, |vs| build_encoder(&id, vs.root() / "encoder")).unwrap().0
    };
    let (cpu, cuda) = (build(Device::Cpu), build(Device::Cuda(0)));
    for (name, t) in cuda.variables() {
        assert_eq!(t.device(), Device::Cuda(0), "{name} stayed on {:?}", t.device());
        assert!(t.to_device(Device::Cpu).equal(&cpu.variables()[&name]), "{name} differs from the CPU init");
    }
}
