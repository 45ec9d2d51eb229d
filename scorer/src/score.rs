//! PGCM scores: per-camera IoU(M_r, M_s) and the frame score R (paper, eq. for R).

use crate::masks::Mask;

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

    /// IoU under `rule`; `None` when the camera is skipped.
    pub fn iou(&self, rule: EmptyRule) -> Option<f64> {
        match (self.union, rule) {
            (0, EmptyRule::Skip) => None,
            (0, EmptyRule::Perfect) => Some(1.0),
            (u, _) => Some(self.intersection as f64 / u as f64),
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
