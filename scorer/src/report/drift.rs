//! The drift section of a world, for manifests scored with `pgcm-score --drift`: how far the
//! world model moved the map, because a frame whose layout is off by a metre scores low for a
//! different reason than one that drew no road.
//!
//! Per (world, variant) with at least one estimate: how many frames have one; the mean R and the
//! mean `r_aligned` over the frames that have both (R at the estimated offset: how much of the
//! loss the drift explains); and two histograms of [`DRIFT_BINS`] equal bins, the translation
//! magnitude √(dx² + dy²) in metres over [0, √2 · range_m] (the corner of the searched square)
//! and |dyaw| in degrees over [0, range_deg], the range being the `--drift-range` recorded in
//! `pgcm.score_settings`, else [0, largest value seen]. Counting: [`crate::summary::bin_counts`].

use nrseg_schemas::manifest::{Drift, ManifestRow};

use super::GalleryEntry;
use crate::summary::{bin_counts, mean};

/// Bins of each drift histogram.
pub const DRIFT_BINS: usize = 12;

/// The translation the map moved by: √(dx² + dy²), metres.
///
/// ```
/// use nrseg_schemas::manifest::Drift;
/// let d = Drift { x_m: 3.0, y_m: -4.0, ..Drift::default() };
/// assert_eq!(pgcm::report::drift::translation_m(&d), 5.0);
/// ```
pub fn translation_m(d: &Drift) -> f64 {
    d.x_m.hypot(d.y_m)
}

/// The largest offset the scoring run searched (`--drift-range`), as recorded in its
/// `pgcm.score_settings`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Searched {
    /// Largest translation along each BEV axis, metres.
    pub metres: f64,
    /// Largest rotation, degrees.
    pub degrees: f64,
}

impl Searched {
    /// The larger range on each axis: the worlds of several manifests (shards, reruns) bin over
    /// the widest search among them.
    pub fn max(self, other: Searched) -> Searched {
        Searched { metres: self.metres.max(other.metres), degrees: self.degrees.max(other.degrees) }
    }
}

/// Where a drift histogram's range comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RangeFrom {
    /// The searched range recorded in the manifest's `pgcm.score_settings`.
    Settings,
    /// No range recorded: [0, largest value seen] (or [0, 1] when every value is 0).
    Observed,
}

/// One drift histogram: frames per bin, as plotted.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DriftHistogram {
    /// (lo, hi) of the binned axis; lo is 0.
    pub range: (f64, f64),
    /// Where `range` comes from.
    pub range_from: RangeFrom,
    /// Frames per bin ([`DRIFT_BINS`] equal, left-closed bins; hi counts in the last).
    pub counts: Vec<usize>,
}

impl DriftHistogram {
    fn of(values: &[f64], searched: Option<f64>) -> DriftHistogram {
        let (hi, range_from) = match searched {
            Some(hi) if hi > 0.0 => (hi, RangeFrom::Settings),
            _ => {
                let seen = values.iter().copied().filter(|v| v.is_finite()).fold(0.0, f64::max);
                (if seen > 0.0 { seen } else { 1.0 }, RangeFrom::Observed)
            }
        };
        DriftHistogram {
            range: (0.0, hi),
            range_from,
            counts: bin_counts(values.iter().copied(), (0.0, hi), DRIFT_BINS),
        }
    }
}

/// The relative paths of a world's drift plots.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DriftPlots {
    /// Translation histogram.
    pub translation: String,
    /// Rotation histogram.
    pub yaw: String,
}

/// What the report shows of a world's drift estimates.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DriftSection {
    /// Frames with an estimate.
    pub frames: usize,
    /// Of those, the frames with both R and `r_aligned`: the frames the two means are over.
    pub compared: usize,
    /// Mean R over the compared frames.
    pub mean_r: Option<f64>,
    /// Mean `r_aligned` over the compared frames.
    pub mean_r_aligned: Option<f64>,
    /// The searched range, if the manifests record one.
    pub searched: Option<Searched>,
    /// √(dx² + dy²), metres, over [0, √2 · searched metres].
    pub translation: DriftHistogram,
    /// |dyaw|, degrees, over [0, searched degrees].
    pub yaw: DriftHistogram,
    /// The frames with the largest translation, largest first (ties: larger |dyaw|).
    pub gallery: Vec<GalleryEntry>,
    /// Its plots.
    pub plots: DriftPlots,
}

/// The drift section of one group's rows, with an empty gallery; `None` when no row holds an
/// estimate (a run without `--drift`), so such a world shows no drift section at all.
pub fn section(rows: &[&ManifestRow], searched: Option<Searched>, plots: DriftPlots) -> Option<DriftSection> {
    let estimated: Vec<(&ManifestRow, &Drift)> = rows.iter().filter_map(|r| Some((*r, r.drift.as_ref()?))).collect();
    if estimated.is_empty() {
        return None;
    }
    let pairs: Vec<(f64, f64)> = estimated.iter().filter_map(|(r, d)| Some((r.r?, d.r_aligned?))).collect();
    let translations: Vec<f64> = estimated.iter().map(|(_, d)| translation_m(d)).collect();
    let yaws: Vec<f64> = estimated.iter().map(|(_, d)| d.yaw_deg.abs()).collect();
    Some(DriftSection {
        frames: estimated.len(),
        compared: pairs.len(),
        mean_r: mean(pairs.iter().map(|p| p.0)),
        mean_r_aligned: mean(pairs.iter().map(|p| p.1)),
        searched,
        translation: DriftHistogram::of(&translations, searched.map(|s| s.metres * std::f64::consts::SQRT_2)),
        yaw: DriftHistogram::of(&yaws, searched.map(|s| s.degrees)),
        gallery: Vec::new(),
        plots,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(r: Option<f64>, drift: Option<(f64, f64, f64, Option<f64>)>) -> ManifestRow {
        ManifestRow {
            r,
            drift: drift.map(|(x_m, y_m, yaw_deg, r_aligned)| Drift {
                x_m,
                y_m,
                yaw_deg,
                r_aligned,
                confidence: 0.5,
                ..Drift::default()
            }),
            ..ManifestRow::default()
        }
    }

    fn plots() -> DriftPlots {
        DriftPlots { translation: "t.svg".into(), yaw: "y.svg".into() }
    }

    #[test]
    fn no_estimate_no_section() {
        let rows = [row(Some(0.5), None), row(None, None)];
        let refs: Vec<&ManifestRow> = rows.iter().collect();
        assert!(section(&refs, Some(Searched { metres: 3.0, degrees: 3.0 }), plots()).is_none());
    }

    #[test]
    fn histograms_over_the_searched_range_and_means_over_the_compared_frames() {
        // Translations 0, 1, 2.5, 5 (3-4-5), 3√2 (the corner); |yaw| 0, 0.5, 1.5, 3, 2.9.
        let rows = [
            row(Some(0.9), Some((0.0, 0.0, 0.0, Some(0.9)))),
            row(Some(0.4), Some((1.0, 0.0, -0.5, Some(0.8)))),
            row(Some(0.3), Some((0.0, -2.5, 1.5, None))),
            row(Some(0.2), Some((3.0, 4.0, -3.0, Some(0.6)))),
            row(None, Some((-3.0, 3.0, 2.9, Some(0.5)))),
            row(Some(0.7), None),
        ];
        let refs: Vec<&ManifestRow> = rows.iter().collect();
        let s = section(&refs, Some(Searched { metres: 3.0, degrees: 3.0 }), plots()).unwrap();
        assert_eq!((s.frames, s.compared), (5, 3), "estimates; with both R and r_aligned");
        assert!((s.mean_r.unwrap() - 0.5).abs() < 1e-12); // (0.9 + 0.4 + 0.2) / 3
        assert!((s.mean_r_aligned.unwrap() - 2.3 / 3.0).abs() < 1e-12); // (0.9 + 0.8 + 0.6) / 3
        // Translation bins of 3√2 / 12 = 0.354 m: 0 -> 0, 1 -> 2 (2.83), 2.5 -> 7 (7.07),
        // 5 -> beyond the range, last bin; 3√2 -> hi, last bin.
        let t = &s.translation;
        assert_eq!((t.range_from, t.range.1), (RangeFrom::Settings, 3.0 * std::f64::consts::SQRT_2));
        let mut expected = vec![0; DRIFT_BINS];
        for k in [0, 2, 7, 11, 11] {
            expected[k] += 1;
        }
        assert_eq!(t.counts, expected);
        // Yaw bins of 0.25 degrees: 0 -> 0, 0.5 -> 2 (on the edge: left-closed), 1.5 -> 6,
        // 3 -> hi, last bin; 2.9 -> 11.
        let mut expected = vec![0; DRIFT_BINS];
        for k in [0, 2, 6, 11, 11] {
            expected[k] += 1;
        }
        assert_eq!(s.yaw.counts, expected);
    }

    #[test]
    fn without_a_recorded_range_the_bins_span_what_was_seen() {
        let rows = [row(Some(0.5), Some((3.0, 4.0, 0.0, None))), row(Some(0.5), Some((0.0, 0.0, 0.0, None)))];
        let refs: Vec<&ManifestRow> = rows.iter().collect();
        let s = section(&refs, None, plots()).unwrap();
        assert_eq!((s.translation.range_from, s.translation.range), (RangeFrom::Observed, (0.0, 5.0)));
        assert_eq!((s.translation.counts[0], s.translation.counts[DRIFT_BINS - 1]), (1, 1));
        assert_eq!(s.yaw.range, (0.0, 1.0), "every |yaw| is 0: [0, 1] rather than an empty range");
        assert_eq!(s.yaw.counts[0], 2);
        assert_eq!((s.compared, s.mean_r), (0, None), "no frame has an r_aligned");
    }
}
