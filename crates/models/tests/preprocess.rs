use coinbench_models::preprocess::crop_normalize;
use coinbench_models::Normalization;
use tch::{Device, Kind, Tensor};

#[test]
fn centre_crop_and_normalise() {
    let frames = Tensor::arange(2 * 6 * 8 * 3, (Kind::Int64, Device::Cpu))
        .remainder(251)
        .to_kind(Kind::Uint8)
        .reshape([2, 6, 8, 3]);
    let norm = Normalization::IMAGENET;
    let out = crop_normalize(&frames, 4, &norm);
    assert_eq!(out.size(), [2, 3, 4, 4]);
    // Pixel (i, j) of the crop is frame pixel (i + 1, j + 2).
    for c in 0..3i64 {
        let raw = frames.int64_value(&[1, 2, 3, c]) as f64;
        let want = (raw / 255.0 - norm.mean[c as usize]) / norm.std[c as usize];
        let got = out.double_value(&[1, c, 1, 1]);
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    }
    let same = crop_normalize(&frames.narrow(2, 0, 6), 6, &norm);
    assert_eq!(same.size(), [2, 3, 6, 6]);
}
