//! The integration tests of `sim`, one binary so that libtorch and the
//! crate graph are linked once (each module was a binary of its own).

mod bridge;
mod crop_viewport;
mod egl_devices;
