//! The evaluation protocol's constants (DESIGN §3), in one place.
//! Per-task values live in `envs/TASK.json`; training hyperparameters in the presets.

/// Frames are rendered at FRAME_SIZE × FRAME_SIZE ...
pub const FRAME_SIZE: usize = 256;
/// ... and centre-cropped to CROP × CROP before the encoder.
pub const CROP: usize = 224;
/// Training seeds of the paper's tables.
pub const SEEDS: [u64; 3] = [100, 200, 300];
/// Evaluate when `epoch % EVAL_EVERY == 0 && epoch > 0`, and at the last epoch.
pub const EVAL_EVERY: usize = 5;
/// Frames of history fused by the policy (Flare), padded by repeating the first.
pub const HISTORY: usize = 3;

/// Env seeds are split into disjoint ranges, so that no expert is scored, and no policy
/// evaluated, on an episode it was trained on. Evaluation uses `SEEDS[i] + k` (100–324).
/// Demo episode `k` uses `DEMO_SEED_BASE + k`.
pub const DEMO_SEED_BASE: u64 = 10_000;
/// An expert's recorded quality is measured on `EXPERT_QUALITY_SEED_BASE + k`.
pub const EXPERT_QUALITY_SEED_BASE: u64 = 20_000;
/// A learned expert picks its best snapshot on `EXPERT_SELECT_SEED_BASE + k`.
pub const EXPERT_SELECT_SEED_BASE: u64 = 30_000;
/// A learned expert's training episodes use `EXPERT_TRAIN_SEED_BASE + k`.
pub const EXPERT_TRAIN_SEED_BASE: u64 = 1_000_000;

/// Evaluation episode `k` of a run with seed `seed` uses this env seed.
pub fn episode_seed(seed: u64, k: usize) -> u64 {
    seed + k as u64
}

/// Whether training evaluates after `epoch` (1-based) of `epochs`, evaluating every
/// `every` epochs (EVAL_EVERY in the protocol; 0 = only after the last).
pub fn evaluates_after(epoch: usize, epochs: usize, every: usize) -> bool {
    epoch > 0 && ((every > 0 && epoch % every == 0) || epoch == epochs)
}

/// Top-left corner of the centre crop of `crop` out of `size` (both axes).
pub fn crop_offset(size: usize, crop: usize) -> usize {
    size.saturating_sub(crop) / 2
}

/// The centre `crop`×`crop` of an H×W×3 uint8 frame, as a new buffer.
pub fn center_crop(frame: &[u8], height: usize, width: usize, crop: usize) -> Vec<u8> {
    assert_eq!(frame.len(), height * width * 3, "frame is not {height}×{width}×3");
    let (top, left) = (crop_offset(height, crop), crop_offset(width, crop));
    let (rows, cols) = (crop.min(height), crop.min(width));
    let mut out = Vec::with_capacity(rows * cols * 3);
    for r in top..top + rows {
        let start = (r * width + left) * 3;
        out.extend_from_slice(&frame[start..start + cols * 3]);
    }
    out
}
