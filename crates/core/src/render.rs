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
        }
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
