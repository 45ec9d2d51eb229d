//! PGCM scores: per-camera IoU(M_r, M_s) and the frame score R (paper, eq. for R).
//!
//! **Minimum mask area.** A mask smaller than a fraction of the camera's scored pixels
//! (`--min-mask-area`, [`DEFAULT_MIN_MASK_AREA`]) counts as empty, for M_r and M_s alike: a
//! camera whose two masks are both under the area has nothing to compare and follows the
//! empty-camera rule ([`EmptyRule`]), as one with two empty masks does. Without it a speckle of
//! segmented road in a camera whose reference is empty scores the camera 0 (a sixth of the
//! frame's R), and a strip of a few reference pixels beside a few segmented ones scores whatever
//! their overlap happens to be. A camera with a mask over the area is scored by the plain IoU,
//! in which a mask under the area weighs its own pixels: 150 reference pixels against 400
//! segmented ones score about 0.37, not a jump to 0.

use crate::masks::Mask;

/// The default `--min-mask-area`: 0.5 % of a camera's scored pixels (492 pixels at 384x256).
/// Chosen on the fixture's real images scored as a world (docs/scoring.md, "Minimum mask area"):
/// every real camera whose IoU was under 0.5 had a mask of at most 465 pixels, the smallest
/// mask of a well-scored camera with road had 822.
pub const DEFAULT_MIN_MASK_AREA: f64 = 0.005;

/// The pixel count below which a mask of a camera with `scored` pixels counts as empty under a
/// minimum area of `fraction` of them.
///
/// ```
/// assert_eq!(pgcm::score::min_pixels(0.005, 384 * 256), 492);
/// assert_eq!(pgcm::score::min_pixels(0.0, 384 * 256), 0);
/// ```
pub fn min_pixels(fraction: f64, scored: u64) -> u64 {
    (fraction * scored as f64).ceil() as u64
}

/// Checks a `--min-mask-area` (or `--min-object-area`) fraction.
///
/// ```
/// assert!(pgcm::score::check_area_fraction("--min-mask-area", 0.002).is_ok());
/// assert!(pgcm::score::check_area_fraction("--min-mask-area", 1.5).is_err());
/// ```
pub fn check_area_fraction(flag: &str, fraction: f64) -> Result<(), String> {
    if (0.0..=1.0).contains(&fraction) {
        Ok(())
    } else {
        Err(format!("{flag} {fraction}: a fraction of the scored pixels, 0 to 1"))
    }
}

/// What a camera whose M_r and M_s are both empty contributes to R.
///
/// The paper averages over all n cameras but does not say what IoU(∅, ∅) is, and the release
/// does not publish it. A rear camera facing a wall has no road in either mask, and counting it
/// as perfect agreement would lift R of frames that say nothing about the road; so by default
/// such cameras are skipped and R is the mean over the rest (`null` when every camera is empty).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "snake_case")]
pub enum EmptyRule {
    /// Leave the camera out of R.
    #[default]
    Skip,
    /// Count it as IoU = 1.
    Perfect,
}

/// Pixel counts behind one camera's IoU.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Counts {
    /// |M_r ∩ M_s|.
    pub intersection: u64,
    /// |M_r ∪ M_s|.
    pub union: u64,
    /// |M_r|.
    pub reference: u64,
    /// |M_s|.
    pub segmented: u64,
}

impl Counts {
    /// Counts two same-sized masks.
    ///
    /// ```
    /// use pgcm::masks::Mask;
    /// use pgcm::score::Counts;
    /// let r = Mask { width: 4, height: 1, data: vec![1, 1, 0, 0] };
    /// let s = Mask { width: 4, height: 1, data: vec![0, 1, 1, 0] };
    /// let c = Counts::of(&r, &s);
    /// assert_eq!((c.intersection, c.union, c.reference, c.segmented), (1, 3, 2, 2));
    /// ```
    pub fn of(reference: &Mask, segmented: &Mask) -> Counts {
        assert_eq!(
            (reference.width, reference.height),
            (segmented.width, segmented.height),
            "M_r and M_s must be at the scoring resolution"
        );
        // Masks hold 0 or 1, so 255 pixels sum in a byte: the inner loop runs on byte lanes
        // (it vectorises), and |M_r ∪ M_s| = |M_r| + |M_s| - |M_r ∩ M_s|.
        let (mut intersection, mut r_sum, mut s_sum) = (0u64, 0u64, 0u64);
        for (rc, sc) in reference.data.chunks(255).zip(segmented.data.chunks(255)) {
            let (mut i, mut r, mut s) = (0u8, 0u8, 0u8);
            for (&a, &b) in rc.iter().zip(sc) {
                (i, r, s) = (i.wrapping_add(a & b), r.wrapping_add(a), s.wrapping_add(b));
            }
            (intersection, r_sum, s_sum) = (intersection + u64::from(i), r_sum + u64::from(r), s_sum + u64::from(s));
        }
        Counts { intersection, union: r_sum + s_sum - intersection, reference: r_sum, segmented: s_sum }
    }

    /// IoU under `rule` with no minimum mask area; `None` when the camera is skipped.
    pub fn iou(&self, rule: EmptyRule) -> Option<f64> {
        self.iou_min(rule, 0)
    }

    /// IoU under `rule`, both masks under `min_pixels` pixels making the camera empty (module
    /// docs); `None` when the camera is skipped.
    ///
    /// ```
    /// use pgcm::score::{Counts, EmptyRule};
    /// // A speckle of 3 segmented pixels where the reference has none.
    /// let speckle = Counts { intersection: 0, union: 3, reference: 0, segmented: 3 };
    /// assert_eq!(speckle.iou(EmptyRule::Skip), Some(0.0));
    /// assert_eq!(speckle.iou_min(EmptyRule::Skip, 10), None);
    /// assert_eq!(speckle.iou_min(EmptyRule::Perfect, 10), Some(1.0));
    /// // A reference of 5 pixels, under the area, against 40 of road: the plain IoU.
    /// let strip = Counts { intersection: 5, union: 40, reference: 5, segmented: 40 };
    /// assert_eq!(strip.iou_min(EmptyRule::Skip, 10), Some(0.125));
    /// ```
    pub fn iou_min(&self, rule: EmptyRule, min_pixels: u64) -> Option<f64> {
        let empty = |n: u64| n < min_pixels.max(1);
        match (empty(self.reference) && empty(self.segmented), rule) {
            (true, EmptyRule::Skip) => None,
            (true, EmptyRule::Perfect) => Some(1.0),
            (false, _) => Some(self.intersection as f64 / self.union as f64),
        }
    }
}

/// Counts of two mask pairs taken together: the pooled IoU of several classes (the object
/// consistency's vehicles and pedestrians) is that of their summed counts.
///
/// ```
/// use pgcm::score::Counts;
/// let a = Counts { intersection: 2, union: 4, reference: 4, segmented: 2 };
/// let b = Counts { intersection: 1, union: 3, reference: 2, segmented: 2 };
/// assert_eq!((a + b).iou(pgcm::score::EmptyRule::Skip), Some(3.0 / 7.0));
/// ```
impl std::ops::Add for Counts {
    type Output = Counts;

    fn add(self, o: Counts) -> Counts {
        Counts {
            intersection: self.intersection + o.intersection,
            union: self.union + o.union,
            reference: self.reference + o.reference,
            segmented: self.segmented + o.segmented,
        }
    }
}

/// R: the mean of the cameras' IoUs that are present; `None` if none is.
///
/// ```
/// assert_eq!(pgcm::score::frame_score(&[Some(0.5), None, Some(1.0)]), Some(0.75));
/// assert_eq!(pgcm::score::frame_score(&[None, None]), None);
/// ```
pub fn frame_score(ious: &[Option<f64>]) -> Option<f64> {
    let scored: Vec<f64> = ious.iter().flatten().copied().collect();
    (!scored.is_empty()).then(|| scored.iter().sum::<f64>() / scored.len() as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_cameras_follow_the_rule() {
        let empty = Counts::default();
        assert_eq!(empty.iou(EmptyRule::Skip), None);
        assert_eq!(empty.iou(EmptyRule::Perfect), Some(1.0));
        let c = Counts { intersection: 3, union: 4, reference: 4, segmented: 3 };
        assert_eq!(c.iou(EmptyRule::Skip), Some(0.75));
    }
}
