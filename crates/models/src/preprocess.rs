//! Frames as the simulator renders them (N×H×W×3 uint8) → encoder input.

use tch::{Kind, Tensor};

use crate::config::Normalization;

/// The centre `crop`×`crop` of N×H×W×C frames, as a view (no copy): offsets
/// `round((H-crop)/2)`, `round((W-crop)/2)` like torchvision's `CenterCrop` (256 → 224
/// crops 16 pixels a side). Frames already `crop` pixels square come back whole. What
/// the encoders see, and so what an evaluation's video shows.
pub fn center_crop(frames_nhwc: &Tensor, crop: i64) -> Tensor {
    let (_, h, w, _) = frames_nhwc.size4().expect("frames must be N×H×W×C");
    assert!(h >= crop && w >= crop, "frames {h}×{w} are smaller than the crop {crop}");
    if h == crop && w == crop {
        return frames_nhwc.shallow_clone();
    }
    // torchvision: top = round((H - crop) / 2).
    let top = ((h - crop) as f64 / 2.0).round() as i64;
    let left = ((w - crop) as f64 / 2.0).round() as i64;
    frames_nhwc.narrow(1, top, crop).narrow(2, left, crop)
}

/// [`center_crop`], scaled to [0, 1] and normalised: N×3×crop×crop float on the frames'
/// device.
pub fn crop_normalize(frames_nhwc_u8: &Tensor, crop: i64, norm: &Normalization) -> Tensor {
    let c = frames_nhwc_u8.size4().expect("frames must be N×H×W×3").3;
    assert_eq!(c, 3, "frames must have 3 channels, got {c}");
    let x = center_crop(frames_nhwc_u8, crop);
    let dev = frames_nhwc_u8.device();
    let mean = Tensor::from_slice(&norm.mean.map(|m| m as f32)).to_device(dev).reshape([1, 3, 1, 1]);
    let std = Tensor::from_slice(&norm.std.map(|s| (s * 255.0) as f32)).to_device(dev).reshape([1, 3, 1, 1]);
    // (x/255 - mean)/std == (x - 255·mean) / (255·std)
    let x = x.permute([0, 3, 1, 2]).to_kind(Kind::Float);
    (x - mean * 255.0) / std
}
