//! The analyses on inputs whose answer is known, and their determinism.

use std::f64::consts::PI;
use std::path::Path;

use coinbench_analysis::equivariance::{correlations, layer_grids, ShiftMode};
use coinbench_analysis::fourier::{frequencies, log_amplitude_sum, relative_diagonal};
use coinbench_analysis::inputs::{frames_from_store, load_model};
use coinbench_analysis::rollout::{keep_top, rollout, Fusion};
use coinbench_analysis::{equivariance, fourier, rollout as rollout_analysis};
use coinbench_demos::store::{DemoMeta, DemoSource, DemoWriter, EpisodeData, ExpertInfo};
use coinbench_models::{build_encoder_with, AddonConfig, EncoderConfig, Flavour, ViTConfig};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

const CPU: (Kind, Device) = (Kind::Float, Device::Cpu);

fn argmax(v: &[f64]) -> usize {
    (0..v.len()).max_by(|&a, &b| v[a].total_cmp(&v[b])).unwrap()
}

#[test]
fn a_sinusoid_peaks_at_its_own_frequency() {
    let _rng = crate::torch_rng();
    let h = 14;
    assert_eq!(frequencies(h).len(), 8);
    assert_eq!(*frequencies(h).last().unwrap(), 1.0, "the axis ends at π");
    for f in 1..=7i64 {
        // cos(2πf(x+y)/h + phase): all its energy at frequency (f, f) and (−f, −f), on the diagonal.
        let (b, c) = (2i64, 3i64);
        let y = Tensor::arange(h, CPU).reshape([1, 1, h, 1]);
        let x = Tensor::arange(h, CPU).reshape([1, 1, 1, h]);
        let phase = Tensor::arange(b * c, CPU).reshape([b, c, 1, 1]) * 0.4;
        let maps = ((&x + &y) * (2.0 * PI * f as f64 / h as f64) + phase).cos();
        let curve = relative_diagonal(&(log_amplitude_sum(&maps) / (b * c) as f64));
        assert_eq!(curve[0], 0.0, "relative to frequency 0");
        assert_eq!(argmax(&curve), f as usize, "frequency {f}: {curve:?}");
        let runner_up =
            curve.iter().enumerate().filter(|&(k, _)| k != f as usize).map(|(_, v)| *v).fold(f64::MIN, f64::max);
        assert!(curve[f as usize] > runner_up + 5.0, "frequency {f} stands out: {curve:?}");
    }
}

/// A purely convolutional stand-in: a stride-16 patchifying convolution, then two
/// 3×3 convolutions with circular padding. Exactly equivariant to circular shifts
/// by whole patches.
fn conv_layers(vs: &nn::VarStore) -> impl Fn(&Tensor) -> anyhow::Result<Vec<Tensor>> {
    let p = vs.root();
    let patchify = nn::conv2d(&p / "patch", 3, 32, 16, nn::ConvConfig { stride: 16, ..Default::default() });
    let c1 = nn::conv2d(&p / "c1", 32, 32, 3, Default::default());
    let c2 = nn::conv2d(&p / "c2", 32, 32, 3, Default::default());
    move |x| {
        let z0 = patchify.forward(x);
        let z1 = c1.forward(&z0.pad([1, 1, 1, 1], "circular", None)).gelu("none");
        let z2 = c2.forward(&z1.pad([1, 1, 1, 1], "circular", None)).gelu("none");
        Ok(vec![z0, z1, z2])
    }
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

#[test]
fn circular_shifts_keep_a_cnn_equivariant_and_break_learned_positions() {
    let _rng = crate::torch_rng();
    tch::set_num_threads(1);
    tch::manual_seed(1);
    let images = Tensor::randn([2, 3, 96, 96], CPU);
    let shifts = [1, 2];

    let conv_vs = nn::VarStore::new(Device::Cpu);
    let conv = correlations(&conv_layers(&conv_vs), &images, &shifts, ShiftMode::Circular).unwrap();

    // A small ViT whose positional embedding is as large as a trained one's.
    let mut vit = ViTConfig::custom(Flavour::Timm, 64, 3, 2, 16);
    vit.image_size = 96;
    let cfg = EncoderConfig::Vit { vit, addon: AddonConfig::None };
    let vs = nn::VarStore::new(Device::Cpu);
    let enc = build_encoder_with(&cfg, vs.root()).unwrap();
    let vit_layers = |x: &Tensor| Ok(layer_grids(&coinbench_models::no_grad(|| enc.trace(x)).unwrap()));
    let pos = vs.variables()["pos_embed"].shallow_clone();
    coinbench_models::no_grad(|| pos.shallow_clone().copy_(&Tensor::zeros_like(&pos)));
    let without_positions = correlations(&vit_layers, &images, &shifts, ShiftMode::Circular).unwrap();
    coinbench_models::no_grad(|| pos.shallow_clone().copy_(&(Tensor::randn_like(&pos) * 1.0)));
    let with_positions = correlations(&vit_layers, &images, &shifts, ShiftMode::Circular).unwrap();

    for (s, shift) in shifts.iter().enumerate() {
        let r = |c: &Vec<Vec<Vec<f64>>>| c[s].iter().map(|l| mean(l)).collect::<Vec<_>>();
        let (cnn, plain, learned) = (r(&conv), r(&without_positions), r(&with_positions));
        println!("shift {shift}: cnn {cnn:.4?}, vit without positions {plain:.4?}, with {learned:.4?}");
        assert!(cnn.iter().all(|&r| r > 0.9999), "the CNN is equivariant: {cnn:?}");
        // Attention treats tokens as a set: only the positions break equivariance.
        assert!(plain.iter().all(|&r| r > 0.9999), "a ViT without positions is equivariant: {plain:?}");
        assert_eq!(learned.len(), 4, "the embedded tokens and 3 blocks");
        assert!(learned.iter().all(|&r| r < 0.8), "learned positions break equivariance: {learned:?}");
    }
}

#[test]
fn identity_attention_rolls_out_to_the_identity() {
    let _rng = crate::torch_rng();
    let (b, heads, t) = (2, 3, 10);
    let eye = Tensor::eye(t, CPU).expand([b, heads, t, t], false);
    for fusion in [Fusion::Max, Fusion::Min, Fusion::Mean] {
        let r = rollout(&[eye.copy(), eye.copy(), eye.copy(), eye.copy()], fusion);
        let want = Tensor::eye(t, (Kind::Double, Device::Cpu)).expand([b, t, t], false);
        assert!(r.allclose(&want, 1e-12, 1e-12, false), "{fusion:?}: {r}");
    }
    // Uniform attention: (1/T + I)/2 after one block, still row-stochastic after several.
    let uniform = Tensor::full([b, heads, t, t], 1.0 / t as f64, CPU);
    let want = (Tensor::full([b, t, t], 1.0 / t as f64, (Kind::Double, Device::Cpu))
        + Tensor::eye(t, (Kind::Double, Device::Cpu)))
        / 2.0;
    let one = rollout(&[uniform], Fusion::Max);
    assert!(one.allclose(&want, 1e-7, 1e-7, false), "(1/T + I)/2 after one block: {one}");
    tch::manual_seed(2);
    let random = Tensor::rand([b, heads, t, t], CPU).softmax(-1, Kind::Float);
    let r = rollout(&[random.copy(), random.copy(), random], Fusion::Max);
    let rows = r.sum_dim_intlist(-1, false, Kind::Double);
    assert!((rows - 1.0).abs().max().double_value(&[]) < 1e-9);
    assert!(r.min().double_value(&[]) > 0.0);
}

/// 3×3 matrices for the rollout computed by hand.
type M3 = [[f64; 3]; 3];

fn matmul3(a: &M3, b: &M3) -> M3 {
    let mut c = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            c[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    c
}

/// The rollout in plain f64, independently of the harness's tensors: per block, the
/// heads fused element-wise, the identity added (`residual`), each row divided by its
/// sum; the blocks multiplied later on the left (`later_left`) or, wrongly, on the right.
fn rollout_by_hand(blocks: &[[M3; 2]], fusion: Fusion, later_left: bool, residual: bool) -> M3 {
    let mut r: M3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for [h0, h1] in blocks {
        let mut a = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                a[i][j] = match fusion {
                    Fusion::Max => h0[i][j].max(h1[i][j]),
                    Fusion::Min => h0[i][j].min(h1[i][j]),
                    Fusion::Mean => (h0[i][j] + h1[i][j]) / 2.0,
                } + if residual && i == j { 1.0 } else { 0.0 };
            }
            let sum: f64 = a[i].iter().sum();
            a[i].iter_mut().for_each(|v| *v /= sum);
        }
        r = if later_left { matmul3(&a, &r) } else { matmul3(&r, &a) };
    }
    r
}

fn distance(a: &M3, b: &M3) -> f64 {
    a.iter().flatten().zip(b.iter().flatten()).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

fn to_m3(t: &Tensor) -> M3 {
    let v = Vec::<f64>::try_from(t.reshape([9])).unwrap();
    [[v[0], v[1], v[2]], [v[3], v[4], v[5]], [v[6], v[7], v[8]]]
}

/// A 2-block, 2-head, T = 3 rollout against [`rollout_by_hand`], R = Â₂Â₁ with
/// Â = norm(fuse(A) + I), for each fusion. The attention is chosen (in eighths, exact in
/// float) so that each rule matters: Â₂Â₁ ≠ Â₁Â₂, dropping the identity changes R, and
/// the three fusions give three different R.
#[test]
fn rollout_matches_a_rollout_by_hand() {
    let _rng = crate::torch_rng();
    let e = |v: [[f64; 3]; 3]| v.map(|row| row.map(|x| x / 8.0));
    let block1 = [
        e([[4.0, 4.0, 0.0], [0.0, 8.0, 0.0], [2.0, 2.0, 4.0]]),
        e([[0.0, 4.0, 4.0], [4.0, 4.0, 0.0], [0.0, 8.0, 0.0]]),
    ];
    let block2 = [
        e([[1.0, 1.0, 6.0], [6.0, 1.0, 1.0], [2.0, 4.0, 2.0]]),
        e([[6.0, 2.0, 0.0], [1.0, 1.0, 6.0], [0.0, 2.0, 6.0]]),
    ];
    let blocks = [block1, block2];
    let as_tensor = |heads: &[M3; 2]| {
        let flat: Vec<f32> = heads.iter().flatten().flatten().map(|&x| x as f32).collect();
        Tensor::from_slice(&flat).reshape([1, 2, 3, 3])
    };
    let attentions = [as_tensor(&block1), as_tensor(&block2)];
    let mut results = Vec::new();
    for fusion in [Fusion::Max, Fusion::Min, Fusion::Mean] {
        let want = rollout_by_hand(&blocks, fusion, true, true);
        // The controls: with these matrices a swapped order or a dropped residual shows.
        let swapped = rollout_by_hand(&blocks, fusion, false, true);
        let no_residual = rollout_by_hand(&blocks, fusion, true, false);
        assert!(distance(&want, &swapped) > 1e-2, "{fusion:?}: Â₂Â₁ = Â₁Â₂ for these matrices");
        assert!(distance(&want, &no_residual) > 1e-2, "{fusion:?}: the identity does not matter here");
        let got = to_m3(&rollout(&attentions, fusion).get(0));
        println!("{fusion:?}: rollout {got:.4?}");
        assert!(distance(&got, &want) < 1e-12, "{fusion:?}: rollout {got:?}, by hand {want:?}");
        results.push((fusion, got));
    }
    for (i, (fa, a)) in results.iter().enumerate() {
        for (fb, b) in &results[i + 1..] {
            assert!(distance(a, b) > 1e-2, "{fa:?} and {fb:?} fusions give the same rollout");
        }
    }
}

/// `keep_top` keeps exactly ceil(10%) of the pixels, the largest of the upsampled map, at
/// their values: the smallest kept is at least the largest dropped.
#[test]
fn keep_top_keeps_the_largest_pixels() {
    let _rng = crate::torch_rng();
    tch::manual_seed(4);
    let maps = Tensor::rand([2, 14, 14], CPU);
    let kept = keep_top(&maps, 224, 0.1);
    let up = maps.unsqueeze(1).upsample_bilinear2d([224, 224], false, None, None).squeeze_dim(1);
    for i in 0..2 {
        let (k, u) = (kept.get(i), up.get(i));
        let mask = k.ne(0.0);
        assert_eq!(mask.sum(Kind::Int64).int64_value(&[]), 224 * 224 / 10 + 1, "ceil(10% of 224²) in map {i}");
        assert!(k.masked_select(&mask).equal(&u.masked_select(&mask)), "map {i}: kept pixels keep their value");
        let min_kept = u.masked_select(&mask).min().double_value(&[]);
        let max_dropped = u.masked_select(&mask.logical_not()).max().double_value(&[]);
        assert!(min_kept >= max_dropped, "map {i}: kept {min_kept} < dropped {max_dropped}");
    }
}

/// A small demo store of smooth, distinct frames (the real format; the CLI test uses rendered frames).
fn write_store(dir: &Path) {
    let meta = DemoMeta::new(
        "metaworld-drawer-open",
        coinbench_core::Domain::Metaworld,
        [224, 224, 3],
        4,
        4,
        serde_json::json!({"test": true}),
        ExpertInfo { name: "test".into(), quality: serde_json::Value::Null, weights_sha256: None },
        DemoSource::Generated,
    );
    let mut writer = DemoWriter::create(dir, meta).unwrap();
    let steps = 6;
    let frames: Vec<u8> = (0..steps)
        .flat_map(|t| {
            (0..224 * 224 * 3).map(move |i| {
                let (y, x, c) = (i / (224 * 3), (i / 3) % 224, i % 3);
                (128.0 + 100.0 * ((x as f64 * 0.07 + t as f64) * (c + 1) as f64).sin() * ((y as f64 * 0.05).cos()))
                    as u8
            })
        })
        .collect();
    writer
        .push_episode(&EpisodeData {
            seed: 1,
            init_state: &[0.0],
            frames: &frames,
            actions: &vec![0.0; steps * 4],
            proprio: &vec![0.0; steps * 4],
            rewards: &vec![0.0; steps],
            successes: &vec![false; steps],
            success: true,
        })
        .unwrap();
    writer.finish().unwrap();
}

#[test]
fn outputs_repeat_for_the_same_frames_and_weights() {
    let _rng = crate::torch_rng();
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("store");
    write_store(&store);
    let run = |name: &str| {
        let out = tmp.path().join(name);
        // Models and frames are loaded afresh each time: random init is seeded.
        let models = vec![load_model("vit-ti16", "none", Device::Cpu).unwrap()];
        let frames = vec![frames_from_store(&store, 2).unwrap()];
        let mut files = fourier::run(&models, &frames, &out).unwrap();
        files.extend(equivariance::run(&models, &frames, &[1], ShiftMode::Crop, &out).unwrap());
        files.extend(rollout_analysis::run(&models, &frames, None, 0.1, &out).unwrap());
        files
    };
    let (a, b) = (run("a"), run("b"));
    assert_eq!(a.len(), 8, "{a:?}");
    assert_eq!(b.len(), a.len(), "{b:?}");
    for (x, y) in a.iter().zip(&b) {
        let (bx, by) = (std::fs::read(x).unwrap(), std::fs::read(y).unwrap());
        assert!(bx.len() > 100, "{} is nearly empty", x.display());
        assert!(bx == by, "{} and {} differ", x.display(), y.display());
    }
}
