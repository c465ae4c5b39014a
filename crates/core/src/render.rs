//! Render settings: the frame size and the quality switches that change the picture.
//!
//! Demos and evaluation must share them (a policy trained on shadowless frames
//! sees a different world with shadows), so they are recorded in the demo store
//! and compared before training or evaluating.

use serde::{Deserialize, Serialize};

use crate::spec::TaskSpec;

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RenderSettings {
    pub width: usize,
    pub height: usize,
    pub shadows: bool,
    pub reflections: bool,
    /// `model.vis.quality.shadowsize`; None keeps the model's own.
    pub shadow_size: Option<u32>,
    /// `model.vis.quality.offsamples` (multisampling); None keeps the model's own.
    pub offsamples: Option<u32>,
    /// Some(c): the renderer draws only the centre c×c of the width×height frame, in a
    /// c×c viewport whose field of view is narrowed to match (tan(fovy′/2) =
    /// tan(fovy/2)·c/height), so each pixel lies on the ray of the crop's pixel, and the
    /// harness's centre crop to c is the identity. None (the default, and every store
    /// and result made before the setting existed): the whole frame is rendered and the
    /// harness crops it. The two differ by at most a grey level or two on a few edge
    /// pixels (`coinbench bench sim --compare-viewport`), so stores record which it was.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub crop_viewport: Option<usize>,
}

impl RenderSettings {
    /// The simulators' own quality at the protocol's 256×256 (the paper preset).
    pub fn full(size: usize) -> Self {
        RenderSettings {
            width: size,
            height: size,
            shadows: true,
            reflections: true,
            shadow_size: None,
            offsamples: None,
            crop_viewport: None,
        }
    }

    /// Shadows, reflections and multisampling off: 5–10× cheaper on a CPU renderer.
    pub fn fast(size: usize) -> Self {
        RenderSettings {
            width: size,
            height: size,
            shadows: false,
            reflections: false,
            shadow_size: None,
            offsamples: Some(0),
            crop_viewport: None,
        }
    }

    /// These settings drawing only the centre `crop`×`crop` (see `crop_viewport`).
    pub fn with_crop_viewport(self, crop: usize) -> Self {
        RenderSettings { crop_viewport: Some(crop), ..self }
    }

    /// (height, width) of the frames the renderer hands back: the whole frame's, or the
    /// centre's with `crop_viewport`.
    pub fn frame_size(&self) -> (usize, usize) {
        match self.crop_viewport {
            Some(crop) => (crop, crop),
            None => (self.height, self.width),
        }
    }

    /// Bytes of one H×W×3 frame the renderer hands back.
    pub fn frame_bytes(&self) -> usize {
        let (height, width) = self.frame_size();
        height * width * 3
    }

    /// Everything that decides what a task's frames look like: these settings plus the
    /// task's camera and orientation. This is what demo stores record and compare.
    pub fn describe(&self, spec: &TaskSpec) -> serde_json::Value {
        let mut value = serde_json::to_value(self).expect("render settings serialise");
        let map = value.as_object_mut().expect("an object");
        map.insert("camera".into(), serde_json::to_value(&spec.camera).expect("camera serialises"));
        map.insert("rotate_180".into(), spec.rotate_180.into());
        value
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("render settings serialise")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn settings_without_crop_viewport_read_and_write_as_before_it_existed() {
        let before =
            r#"{"width":256,"height":256,"shadows":false,"reflections":false,"shadow_size":null,"offsamples":0}"#;
        let read: RenderSettings = serde_json::from_str(before).unwrap();
        assert_eq!(read, RenderSettings::fast(256));
        assert_eq!(read.to_json(), before, "the same bytes: stores and results keep comparing equal");
        assert_eq!(read.frame_size(), (256, 256));
    }

    #[test]
    fn a_crop_viewport_is_recorded_and_sets_the_frame_size() {
        let viewport = RenderSettings::fast(256).with_crop_viewport(224);
        assert_eq!((viewport.frame_size(), viewport.frame_bytes()), ((224, 224), 224 * 224 * 3));
        assert!(viewport.to_json().ends_with(r#","crop_viewport":224}"#), "{}", viewport.to_json());
        let read: RenderSettings = serde_json::from_str(&viewport.to_json()).unwrap();
        assert_eq!(read, viewport);
    }
}
