//! Before a run scores anything: the geometry check ([`crate::bars`]) on a few frames spread
//! over each world's selection, so that a run whose files do not have the padding its geometry
//! states (MagicDrive 272x736 output scored as 224x400) stops at once (exit 2) with the preset or
//! `--geometry` that fits, instead of filling a manifest with error rows.

use nrseg_schemas::Token;
use nrseg_schemas::nuscenes::CAMERAS;
use nrseg_schemas::nuscenes::index::{NuScenesIndex, file_stem};
use rayon::prelude::*;

use crate::world::World;

/// Frames the check looks at per world, spread evenly over the selection.
pub const PREFLIGHT_FRAMES: usize = 6;

/// What the check found for one world.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Preflight {
    /// Frames with at least one image whose size fits the geometry.
    pub checked: usize,
    /// Of those, frames whose bars disagree with the geometry.
    pub mismatched: usize,
    /// The first disagreeing frame's message.
    pub first: Option<String>,
}

impl Preflight {
    /// Whether most checked frames disagree: the run is refused.
    pub fn refuses(&self) -> bool {
        self.checked > 0 && 2 * self.mismatched > self.checked
    }
}

/// Checks up to [`PREFLIGHT_FRAMES`] of `samples` (spread evenly) of `world`. Images that are
/// missing, unreadable or of a size the geometry does not take are left to the run, which
/// reports each in its row.
pub fn check(index: &NuScenesIndex, world: &World, samples: &[Token]) -> Preflight {
    let n = samples.len();
    let k = n.min(PREFLIGHT_FRAMES);
    let picked: Vec<Token> = (0..k).map(|i| samples[i * n / k]).collect();
    let results: Vec<Option<Option<String>>> = picked
        .par_iter()
        .map(|&sample| {
            let images: Vec<image::RgbImage> = CAMERAS
                .iter()
                .filter_map(|channel| {
                    let sd = index.key_frame(sample, channel).ok()?;
                    let img = image::open(world.image_path(channel, file_stem(&sd.filename))).ok()?.to_rgb8();
                    world.geometry.check(img.width(), img.height()).is_ok().then_some(img)
                })
                .collect();
            (!images.is_empty()).then(|| crate::bars::frame_mismatch(world, images.iter()))
        })
        .collect();
    let checked: Vec<Option<String>> = results.into_iter().flatten().collect();
    Preflight {
        checked: checked.len(),
        mismatched: checked.iter().filter(|m| m.is_some()).count(),
        first: checked.into_iter().flatten().next(),
    }
}
