//! Timing work that may run on a GPU: CUDA kernels run asynchronously, so a clock read
//! right after launching them measures the launches. Every timing waits for the
//! device's queue first ([`sync`]); on the CPU that is nothing.

use std::time::Instant;

use tch::Device;

/// Waits for the work queued on `device`, so that a timing covers it (a no-op off CUDA).
pub fn sync(device: Device) {
    if let Device::Cuda(i) = device {
        tch::Cuda::synchronize(i as i64);
    }
}

/// Seconds since `start`, once the work queued on `device` has finished.
pub fn synced_seconds(device: Device, start: Instant) -> f64 {
    sync(device);
    start.elapsed().as_secs_f64()
}
