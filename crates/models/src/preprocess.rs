//! Frames as the simulator renders them (N×H×W×3 uint8) → encoder input.

use tch::{Kind, Tensor};

use crate::config::Normalization;

/// Centre-crops `crop`×`crop` (offsets `round((H-crop)/2)`, `round((W-crop)/2)`
/// like torchvision's `CenterCrop`; 256 → 224 crops 16 pixels a side), scales to [0, 1] and
/// normalises: N×3×crop×crop float on the frames' device. Frames already
/// `crop` pixels square are only normalised.
pub fn crop_normalize(frames_nhwc_u8: &Tensor, crop: i64, norm: &Normalization) -> Tensor {
    let (_, h, w, c) = frames_nhwc_u8.size4().expect("frames must be N×H×W×3");
    assert_eq!(c, 3, "frames must have 3 channels, got {c}");
    assert!(h >= crop && w >= crop, "frames {h}×{w} are smaller than the crop {crop}");
    let x = if h == crop && w == crop {
        frames_nhwc_u8.shallow_clone()
    } else {
        // torchvision: top = round((H - crop) / 2).
        let top = ((h - crop) as f64 / 2.0).round() as i64;
        let left = ((w - crop) as f64 / 2.0).round() as i64;
        frames_nhwc_u8.narrow(1, top, crop).narrow(2, left, crop)
    };
    let dev = frames_nhwc_u8.device();
    let mean = Tensor::from_slice(&norm.mean.map(|m| m as f32)).to_device(dev).reshape([1, 3, 1, 1]);
    let std = Tensor::from_slice(&norm.std.map(|s| (s * 255.0) as f32)).to_device(dev).reshape([1, 3, 1, 1]);
    // (x/255 - mean)/std == (x - 255·mean) / (255·std)
    let x = x.permute([0, 3, 1, 2]).to_kind(Kind::Float);
    (x - mean * 255.0) / std
}
