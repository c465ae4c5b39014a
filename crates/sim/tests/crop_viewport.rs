//! `render.crop_viewport` on the real renderer: drawing only the centre 224×224 (a
//! narrowed field of view) gives the frame that rendering 256×256 and cropping gives,
//! to within the grey level or two on a few edge pixels that `coinbench bench sim
//! --compare-viewport` measured on all 12 tasks (results/bench/viewport.json).

use coinbench_core::protocol::{center_crop, crop_offset, CROP, FRAME_SIZE};
use coinbench_core::{RenderSettings, TaskSpec};
use coinbench_sim::bench::wave;
use coinbench_sim::{Placement, TaskEnv, VecEnv};

/// Per channel, the largest and the mean absolute difference of two H×W×3 frames.
fn differences(a: &[u8], b: &[u8]) -> ([u8; 3], [f64; 3]) {
    assert_eq!(a.len(), b.len());
    let (mut max, mut sum) = ([0u8; 3], [0u64; 3]);
    for (i, (&x, &y)) in a.iter().zip(b).enumerate() {
        let d = x.abs_diff(y);
        max[i % 3] = max[i % 3].max(d);
        sum[i % 3] += d as u64;
    }
    let pixels = (a.len() / 3) as f64;
    (max, sum.map(|s| s as f64 / pixels))
}

/// The crop of a 256×256 frame whose corner is `shift` pixels down and right of the centre's.
fn crop_shifted(frame: &[u8], shift: usize) -> Vec<u8> {
    let top = crop_offset(FRAME_SIZE, CROP) + shift;
    let row = FRAME_SIZE * 3;
    (top..top + CROP).flat_map(|r| frame[r * row + top * 3..r * row + (top + CROP) * 3].to_vec()).collect()
}

#[test]
fn the_crop_viewport_draws_the_centre_crop_of_the_whole_frame_in_each_domain() {
    let whole = RenderSettings::fast(FRAME_SIZE);
    let viewport = whole.clone().with_crop_viewport(CROP);
    for task in ["adroit-pen", "metaworld-drawer-open", "dmc-walker-walk"] {
        let spec = TaskSpec::load(task).unwrap();
        let (mut full, mut narrow) = (TaskEnv::new(&spec, &whole).unwrap(), TaskEnv::new(&spec, &viewport).unwrap());
        full.reset(3).unwrap();
        narrow.reset(3).unwrap();
        for t in 0..2 {
            assert_eq!(narrow.frame_shape(), [CROP, CROP, 3], "{task}");
            let crop = center_crop(full.pixels(), FRAME_SIZE, FRAME_SIZE, CROP);
            let (max, mean) = differences(&crop, narrow.pixels());
            // Measured on all 12 tasks: at most 2 grey levels, per-channel means ≤ 0.001.
            assert!(max.iter().all(|&m| m <= 2) && mean.iter().all(|&m| m < 0.01), "{task} t={t}: {max:?} {mean:?}");
            // The control: a crop one pixel off the centre is far from the viewport.
            let (_, off) = differences(&crop_shifted(full.pixels(), 1), narrow.pixels());
            assert!(off.iter().sum::<f64>() / 3.0 > 1.0, "{task} t={t}: one pixel off differs only by {off:?}");
            full.step(&wave(spec.action_dim, t)).unwrap();
            narrow.step(&wave(spec.action_dim, t)).unwrap();
        }
    }
}

#[test]
fn a_worker_vector_hands_back_crop_viewport_frames_whole() {
    let spec = TaskSpec::load("dmc-cheetah-run").unwrap();
    let viewport = RenderSettings::fast(FRAME_SIZE).with_crop_viewport(CROP);
    let mut vector = VecEnv::new(&spec, &viewport, 1, Placement::Workers).unwrap();
    let mut env = TaskEnv::new(&spec, &viewport).unwrap();
    vector.reset(&[Some(5)]).unwrap();
    env.reset(5).unwrap();
    assert_eq!(vector.frame_len(), CROP * CROP * 3);
    assert_eq!(vector.frame(0), env.pixels(), "the worker's frame is the in-process env's");
}
