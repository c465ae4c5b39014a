//! Frames as the simulator renders them (N×H×W×3 uint8) → encoder input.

use coinbench_core::protocol::crop_offset;
use tch::{Kind, Tensor};

use crate::config::Normalization;

/// The centre `crop`×`crop` of N×H×W×C frames, as a view (no copy), at the offsets of
/// [`crop_offset`] (torchvision's `CenterCrop`; 256 → 224 crops 16 pixels a side), as
/// the demo stores' frames are cropped. Frames already `crop` pixels square come back
/// whole. What the encoders see, and so what an evaluation's video shows.
pub fn center_crop(frames_nhwc: &Tensor, crop: i64) -> Tensor {
    let (_, h, w, _) = frames_nhwc.size4().expect("frames must be N×H×W×C");
    assert!(h >= crop && w >= crop, "frames {h}×{w} are smaller than the crop {crop}");
    if h == crop && w == crop {
        return frames_nhwc.shallow_clone();
    }
    let top = crop_offset(h as usize, crop as usize) as i64;
    let left = crop_offset(w as usize, crop as usize) as i64;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tensor_crop_is_the_demo_stores_crop_for_every_surplus() {
        for (h, w) in [(256, 256), (225, 227), (229, 230)] {
            let frame: Vec<u8> = (0..h * w * 3).map(|i| (i * 7 % 251) as u8).collect();
            let stored = coinbench_core::protocol::center_crop(&frame, h, w, 224);
            let frames = Tensor::from_slice(&frame).reshape([1, h as i64, w as i64, 3]);
            let cropped = Vec::<u8>::try_from(center_crop(&frames, 224).contiguous().flatten(0, -1)).unwrap();
            assert!(cropped == stored, "{h}×{w}: the encoders' crop differs from the demo store's");
        }
    }
}
