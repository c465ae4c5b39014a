//! Evaluation episodes as the policy saw them, for watching a rollout: the frames its
//! actor looked at (for the trained policy, the centre crop the encoder gets), one per
//! policy step, kept while an episode is in flight and handed on when it ends.
//!
//! Only an evaluation given a [`Recorder`] copies a frame; the others run as before.
//! An episode in flight holds its frames in memory (224×224×3 bytes a step: 22 MB for
//! 150 steps), so at most `eval_envs` episodes' worth at once.
//!
//! The file format is APNG, written with the `png` crate (already the workspace's PNG
//! writer): it is lossless, so each frame decodes to exactly the bytes the encoder
//! was given, where GIF's 256-colour palette would quantise the renders' smooth
//! shading; browsers play it, and any PNG reader shows its first frame.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result};
use coinbench_core::Metric;
use tch::{Kind, Tensor};

/// Frames per second of a written episode (each frame one policy step).
pub const VIDEO_FPS: u16 = 20;

/// The file extension of a written episode.
pub const VIDEO_EXTENSION: &str = "apng";

/// One episode's frames as its actor saw them, one per policy step.
pub struct EpisodeRecording {
    /// The episode's place in its evaluation (0-based).
    pub episode: usize,
    pub seed: u64,
    /// The episode's score in % (success: 0 or 100; DMC: the normalised return).
    pub score: f64,
    /// What the score is.
    pub metric: Metric,
    pub height: usize,
    pub width: usize,
    /// `num_frames × height × width × 3` uint8, oldest first.
    pub frames: Vec<u8>,
}

impl EpisodeRecording {
    pub fn frame_len(&self) -> usize {
        self.height * self.width * 3
    }

    pub fn num_frames(&self) -> usize {
        self.frames.len() / self.frame_len().max(1)
    }

    /// `episode03_seed103_success.apng` (or `_failure`; DMC: `_score87.4`).
    pub fn file_name(&self) -> String {
        let outcome = match self.metric {
            Metric::Success if self.score > 0.0 => "success".to_string(),
            Metric::Success => "failure".to_string(),
            Metric::NormalizedReturn => format!("score{:.1}", self.score),
        };
        format!("episode{:02}_seed{}_{outcome}.{VIDEO_EXTENSION}", self.episode, self.seed)
    }

    /// Writes the episode as an APNG that loops, [`VIDEO_FPS`] frames a second, atomically
    /// (a reader sees the old file or the whole new one).
    pub fn write_apng(&self, path: &Path) -> Result<()> {
        let mut bytes = Vec::new();
        let mut encoder = png::Encoder::new(&mut bytes, self.width as u32, self.height as u32);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        encoder.set_compression(png::Compression::Fast);
        encoder.set_animated(self.num_frames() as u32, 0)?;
        encoder.set_frame_delay(1, VIDEO_FPS)?;
        let mut writer = encoder.write_header()?;
        for frame in self.frames.chunks_exact(self.frame_len()) {
            writer.write_image_data(frame)?;
        }
        writer.finish()?;
        coinbench_core::write_atomic(path, &bytes).with_context(|| format!("writing {}", path.display()))
    }
}

/// The frames of an episode in flight.
struct InFlight {
    height: usize,
    width: usize,
    frames: Vec<u8>,
}

/// Records an evaluation's first `episodes` episodes and hands each to `on_episode`
/// as it ends (episodes run in parallel envs, so they may end out of order).
pub struct Recorder<'a> {
    episodes: usize,
    in_flight: BTreeMap<usize, InFlight>,
    on_episode: Box<dyn FnMut(EpisodeRecording) -> Result<()> + 'a>,
}

impl<'a> Recorder<'a> {
    pub fn new(episodes: usize, on_episode: impl FnMut(EpisodeRecording) -> Result<()> + 'a) -> Self {
        Recorder { episodes, in_flight: BTreeMap::new(), on_episode: Box::new(on_episode) }
    }

    /// Keeps row j of `seen` (`len×h×w×3` uint8, what the actor looked at this step)
    /// for `episodes[j]`, the episode its env plays, if that one is recorded.
    pub(crate) fn capture(&mut self, seen: &Tensor, episodes: impl Iterator<Item = Option<usize>>) -> Result<()> {
        let (_, height, width, channels) = seen.size4()?;
        anyhow::ensure!(
            seen.kind() == Kind::Uint8 && channels == 3,
            "an actor's seen frames must be N×H×W×3 uint8, not {:?} of {:?}",
            seen.kind(),
            seen.size()
        );
        for (row, episode) in episodes.enumerate() {
            let Some(episode) = episode.filter(|&k| k < self.episodes) else { continue };
            let frame = Vec::<u8>::try_from(seen.get(row as i64).contiguous().view([-1]))?;
            let (height, width) = (height as usize, width as usize);
            self.in_flight
                .entry(episode)
                .or_insert_with(|| InFlight { height, width, frames: Vec::new() })
                .frames
                .extend_from_slice(&frame);
        }
        Ok(())
    }

    /// Episode `episode` ended with `score` (a `metric`): hands its frames on, if it was recorded.
    pub(crate) fn finish(&mut self, episode: usize, seed: u64, score: f64, metric: Metric) -> Result<()> {
        match self.in_flight.remove(&episode) {
            Some(InFlight { height, width, frames }) => {
                (self.on_episode)(EpisodeRecording { episode, seed, score, metric, height, width, frames })
            }
            None => Ok(()),
        }
    }
}
