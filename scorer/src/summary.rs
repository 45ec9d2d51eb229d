//! Per-world statistics of a manifest: what `pgcm-score summary`, the demo and the report show.

use std::collections::BTreeMap;
use std::fmt::Write;

use nrseg_schemas::manifest::{ManifestRow, STATUS_OK};
use nrseg_schemas::nuscenes::CAMERAS;

/// The default `--threshold` of `summary` and `report`: NRSeg's synthetic-frame weight rule
/// (release `train_UDA.py`: weight 1 when R > 0.85, else R), so "share R<0.85" is the share of
/// frames whose loss NRSeg scales down.
pub const DEFAULT_THRESHOLD: f64 = 0.85;

/// Statistics of one (world, variant).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct WorldStats {
    /// World name.
    pub world: String,
    /// Variant, empty for the default generation.
    pub variant: String,
    /// Rows.
    pub frames: usize,
    /// Rows with status `error`.
    pub failed: usize,
    /// Mean R over rows that have one.
    pub mean_r: Option<f64>,
    /// Median R.
    pub median_r: Option<f64>,
    /// 10th percentile of R (linear interpolation between order statistics).
    pub p10_r: Option<f64>,
    /// Share of rows with R below `threshold` among rows with an R.
    pub below_threshold: Option<f64>,
    /// The threshold used.
    pub threshold: f64,
    /// Mean IoU per camera (cameras in [`CAMERAS`] order), over rows where it is present.
    pub camera_mean_iou: Vec<Option<f64>>,
    /// Mean `r_aligned` over rows that have one (`--drift`).
    pub mean_r_aligned: Option<f64>,
    /// Mean `r_objects` over rows that have one.
    pub mean_r_objects: Option<f64>,
    /// Mean `r_walkway` over rows that have one.
    pub mean_r_walkway: Option<f64>,
    /// Mean `r_real` (R of the real frames, `--real-cache`) over rows that have one.
    pub mean_r_real: Option<f64>,
    /// Mean `r_rel` (R over the real frame's R) over rows that have one.
    pub mean_r_rel: Option<f64>,
    /// Mean `r_aligned_cv` (leave-one-camera-out aligned R) over rows that have one.
    pub mean_r_aligned_cv: Option<f64>,
    /// `objects_missing` summed over the rows that have it.
    pub objects_missing: Option<u64>,
    /// `objects_extra` summed over the rows that have it.
    pub objects_extra: Option<u64>,
}

/// The sum of `v`; `None` when it is empty.
fn sum(v: impl Iterator<Item = u32>) -> Option<u64> {
    v.fold(None, |s, x| Some(s.unwrap_or(0) + u64::from(x)))
}

/// The `q`-quantile of sorted values (0 <= q <= 1), linearly interpolated.
///
/// ```
/// assert_eq!(pgcm::summary::quantile(&[1.0, 2.0, 3.0, 4.0, 5.0], 0.1), Some(1.4));
/// assert_eq!(pgcm::summary::quantile(&[], 0.5), None);
/// ```
pub fn quantile(sorted: &[f64], q: f64) -> Option<f64> {
    let n = sorted.len();
    if n == 0 {
        return None;
    }
    let pos = q * (n - 1) as f64;
    let (i, f) = (pos.floor() as usize, pos - pos.floor());
    Some(if i + 1 < n { sorted[i] * (1.0 - f) + sorted[i + 1] * f } else { sorted[i] })
}

/// The mean of `v`; `None` when it is empty.
///
/// Non-finite values are left out, as in every other statistic here: the manifest readers refuse
/// them, and a NaN that reached a mean would print beside a finite median.
pub(crate) fn mean(v: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = v.filter(|x| x.is_finite()).fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / n as f64)
}

/// Row indices per (world, variant), in name order (rows within a group in file order): the
/// grouping every per-world view (summary, report, gallery) shares.
pub fn world_groups(rows: &[ManifestRow]) -> BTreeMap<(&str, &str), Vec<usize>> {
    let mut groups: BTreeMap<(&str, &str), Vec<usize>> = BTreeMap::new();
    for (i, r) in rows.iter().enumerate() {
        groups.entry((&r.world, &r.variant)).or_default().push(i);
    }
    groups
}

/// Statistics of one group's rows.
pub fn group_stats(world: &str, variant: &str, rows: &[&ManifestRow], threshold: f64) -> WorldStats {
    // A failed row has no R (the validation refuses one that has); never count it.
    let mut rs: Vec<f64> = rows
        .iter()
        .filter(|r| r.status != nrseg_schemas::manifest::STATUS_ERROR)
        .filter_map(|r| r.r)
        .filter(|r| r.is_finite())
        .collect();
    rs.sort_by(f64::total_cmp);
    WorldStats {
        world: world.to_owned(),
        variant: variant.to_owned(),
        frames: rows.len(),
        failed: rows.iter().filter(|r| r.status != STATUS_OK).count(),
        mean_r: mean(rs.iter().copied()),
        median_r: quantile(&rs, 0.5),
        p10_r: quantile(&rs, 0.1),
        below_threshold: (!rs.is_empty())
            .then(|| rs.iter().filter(|&&r| r < threshold).count() as f64 / rs.len() as f64),
        threshold,
        camera_mean_iou: (0..CAMERAS.len()).map(|c| mean(rows.iter().filter_map(|r| r.cameras.get(c)?.iou))).collect(),
        mean_r_aligned: mean(rows.iter().filter_map(|r| r.drift?.r_aligned)),
        mean_r_objects: mean(rows.iter().filter_map(|r| r.r_objects)),
        mean_r_walkway: mean(rows.iter().filter_map(|r| r.r_walkway)),
        mean_r_real: mean(rows.iter().filter_map(|r| r.r_real)),
        mean_r_rel: mean(rows.iter().filter_map(|r| r.r_rel)),
        mean_r_aligned_cv: mean(rows.iter().filter_map(|r| r.drift?.r_aligned_cv)),
        objects_missing: sum(rows.iter().filter_map(|r| r.objects_missing)),
        objects_extra: sum(rows.iter().filter_map(|r| r.objects_extra)),
    }
}

/// Statistics per (world, variant), in name order.
pub fn world_stats(rows: &[ManifestRow], threshold: f64) -> Vec<WorldStats> {
    world_groups(rows)
        .into_iter()
        .map(|((world, variant), idx)| {
            let group: Vec<&ManifestRow> = idx.iter().map(|&i| &rows[i]).collect();
            group_stats(world, variant, &group, threshold)
        })
        .collect()
}

/// How many R values fall in each of `bins` equal bins over [0, 1] (R = 1 counts in the last
/// bin); rows without an R are not counted. The report's histograms are drawn from exactly these
/// counts.
///
/// ```
/// use nrseg_schemas::manifest::ManifestRow;
/// let rows: Vec<ManifestRow> = [Some(0.05), Some(0.5), Some(1.0), None]
///     .into_iter()
///     .map(|r| ManifestRow { r, ..ManifestRow::default() })
///     .collect();
/// let refs: Vec<&ManifestRow> = rows.iter().collect();
/// assert_eq!(pgcm::summary::histogram(&refs, 4), vec![1, 0, 1, 1]);
/// ```
pub fn histogram(rows: &[&ManifestRow], bins: usize) -> Vec<usize> {
    bin_counts(rows.iter().filter_map(|r| r.r), (0.0, 1.0), bins)
}

/// How many `values` fall in each of `bins` equal, left-closed bins over `range` = (lo, hi):
/// bin k holds [lo + k w, lo + (k + 1) w) with w = (hi - lo) / bins. Values outside the range
/// count in the nearest end bin (hi itself in the last), NaN in none. Every histogram of the
/// report (R, and the drift's translation and rotation) is counted by this one function; a
/// degenerate range (hi <= lo) or `bins` = 0 counts nothing.
///
/// ```
/// let counts = pgcm::summary::bin_counts([0.0, 0.5, 1.49, 1.5, 3.0, 7.0].into_iter(), (0.0, 3.0), 6);
/// assert_eq!(counts, vec![1, 1, 1, 1, 0, 2]);
/// ```
pub fn bin_counts(values: impl Iterator<Item = f64>, (lo, hi): (f64, f64), bins: usize) -> Vec<usize> {
    let mut counts = vec![0; bins];
    let width = hi - lo;
    if bins == 0 || width.is_nan() || width <= 0.0 {
        return counts;
    }
    for v in values.filter(|v| !v.is_nan()) {
        // (v - lo) * bins / (hi - lo) rather than (v - lo) / w: exact for values on the edges of
        // a search lattice (multiples of 0.25 m or 0.5 degrees over an integer range).
        let k = ((v.clamp(lo, hi) - lo) * bins as f64 / width) as usize;
        counts[k.min(bins - 1)] += 1;
    }
    counts
}

/// R along one scene of a group: what shows whether a world model drifts as a scene goes on.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SceneSeries {
    /// `scene.name`.
    pub scene_name: String,
    /// Rows of the scene.
    pub frames: usize,
    /// Mean R over the scene's rows that have one.
    pub mean_r: Option<f64>,
    /// Lowest R of the scene.
    pub min_r: Option<f64>,
    /// (seconds since the scene's first row, R) for the rows that have an R, in time order.
    pub points: Vec<(f64, f64)>,
}

/// The group's rows per scene, in scene-name order.
pub fn scene_series(rows: &[&ManifestRow]) -> Vec<SceneSeries> {
    let mut scenes: BTreeMap<&str, Vec<&ManifestRow>> = BTreeMap::new();
    for r in rows {
        scenes.entry(&r.scene_name).or_default().push(r);
    }
    scenes
        .into_iter()
        .map(|(name, mut rows)| {
            rows.sort_by_key(|r| r.timestamp);
            let t0 = rows[0].timestamp;
            let points: Vec<(f64, f64)> =
                rows.iter().filter_map(|r| Some(((r.timestamp - t0) as f64 * 1e-6, r.r?))).collect();
            SceneSeries {
                scene_name: name.to_owned(),
                frames: rows.len(),
                mean_r: mean(points.iter().map(|p| p.1)),
                min_r: points.iter().map(|p| p.1).min_by(f64::total_cmp),
                points,
            }
        })
        .collect()
}

/// A plain-text table of the statistics: R and its real-frame baseline side by side (`r_real`,
/// `r_rel`), then the spread of R, the aligned scores, the objects and the walkway; the share
/// column's header names `threshold`.
///
/// ```
/// let table = pgcm::summary::render_table(&[], 0.85);
/// assert!(table.lines().next().unwrap().contains("R<0.85"));
/// ```
pub fn render_table(stats: &[WorldStats], threshold: f64) -> String {
    let f = |v: Option<f64>| v.map_or_else(|| "-".to_owned(), |v| format!("{v:.3}"));
    let n = |v: Option<u64>| v.map_or_else(|| "-".to_owned(), |v| v.to_string());
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{:<22} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>9} {:>9} {:>9} {:>9} {:>7} {:>7} {:>9}",
        "world",
        "frames",
        "failed",
        "mean R",
        "r_real",
        "r_rel",
        "median",
        "p10",
        format!("R<{threshold}"),
        "aligned",
        "cv",
        "objects",
        "missing",
        "extra",
        "walkway"
    );
    for s in stats {
        let name = if s.variant.is_empty() { s.world.clone() } else { format!("{}-{}", s.world, s.variant) };
        let below = s.below_threshold.map_or_else(|| "-".to_owned(), |b| format!("{:.1}%", 100.0 * b));
        let _ = writeln!(
            out,
            "{name:<22} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {below:>9} {:>9} {:>9} {:>9} {:>7} {:>7} {:>9}",
            s.frames,
            s.failed,
            f(s.mean_r),
            f(s.mean_r_real),
            f(s.mean_r_rel),
            f(s.median_r),
            f(s.p10_r),
            f(s.mean_r_aligned),
            f(s.mean_r_aligned_cv),
            f(s.mean_r_objects),
            n(s.objects_missing),
            n(s.objects_extra),
            f(s.mean_r_walkway)
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(world: &str, r: Option<f64>, front: Option<f64>) -> ManifestRow {
        let mut cameras = vec![nrseg_schemas::manifest::CameraScore::default(); 6];
        cameras[0].iou = front;
        ManifestRow {
            world: world.into(),
            r,
            status: if r.is_some() { "ok" } else { "error" }.into(),
            cameras,
            ..ManifestRow::default()
        }
    }

    #[test]
    fn statistics_per_world() {
        let rows = vec![
            row("a", Some(0.2), Some(0.1)),
            row("a", Some(0.8), None),
            row("a", None, None),
            row("b", Some(1.0), Some(1.0)),
        ];
        let s = world_stats(&rows, 0.5);
        assert_eq!(s.len(), 2);
        let a = &s[0];
        assert_eq!((a.frames, a.failed), (3, 1));
        assert!((a.mean_r.unwrap() - 0.5).abs() < 1e-12);
        assert!((a.p10_r.unwrap() - 0.26).abs() < 1e-12); // 0.2 + 0.1 * (0.8 - 0.2)
        assert_eq!(a.below_threshold, Some(0.5));
        assert_eq!(a.camera_mean_iou[0], Some(0.1));
        assert_eq!(a.camera_mean_iou[1], None);
        assert!(render_table(&s, 0.5).lines().next().unwrap().contains(" R<0.5 "), "the header names the threshold");
        assert!(render_table(&s, 0.5).lines().nth(1).unwrap().starts_with("a "));
        // Without --drift or trainId maps the later columns are empty.
        assert_eq!((a.mean_r_aligned, a.mean_r_objects, a.mean_r_walkway), (None, None, None));
        assert_eq!((a.mean_r_real, a.mean_r_rel, a.objects_missing), (None, None, None));
        let line = render_table(&s, 0.5).lines().nth(1).unwrap().to_owned();
        assert!(line.ends_with("-         -         -       -       -         -"), "{line}");
    }

    #[test]
    fn beyond_r_means_count_only_rows_that_have_the_value() {
        let mut rows = vec![row("a", Some(0.2), None), row("a", Some(0.8), None), row("a", Some(0.5), None)];
        rows[0].drift = Some(nrseg_schemas::manifest::Drift { r_aligned: Some(0.9), ..Default::default() });
        rows[1].drift = Some(nrseg_schemas::manifest::Drift { r_aligned: Some(0.6), ..Default::default() });
        rows[2].drift = Some(nrseg_schemas::manifest::Drift { r_aligned: None, ..Default::default() });
        (rows[0].r_objects, rows[2].r_objects) = (Some(0.4), Some(1.0));
        (rows[0].objects_missing, rows[2].objects_missing, rows[2].objects_extra) = (Some(1), Some(2), Some(0));
        rows[1].r_walkway = Some(0.25);
        (rows[0].r_real, rows[0].r_rel, rows[1].r_real, rows[1].r_rel) =
            (Some(0.8), Some(0.25), Some(0.9), Some(0.875));
        let a = &world_stats(&rows, 0.5)[0];
        assert!((a.mean_r_aligned.unwrap() - 0.75).abs() < 1e-12);
        assert!((a.mean_r_objects.unwrap() - 0.7).abs() < 1e-12);
        assert_eq!(a.mean_r_walkway, Some(0.25));
        assert!((a.mean_r_real.unwrap() - 0.85).abs() < 1e-12 && (a.mean_r_rel.unwrap() - 0.5625).abs() < 1e-12);
        assert_eq!((a.objects_missing, a.objects_extra), (Some(3), Some(0)));
        let line = render_table(std::slice::from_ref(a), 0.5).lines().nth(1).unwrap().to_owned();
        assert!(line.contains("0.500   0.850   0.562"), "R, r_real and r_rel side by side: {line}");
        assert!(line.ends_with("0.750         -     0.700       3       0     0.250"), "{line}");
    }

    #[test]
    fn scenes_are_in_time_order_from_their_first_frame() {
        let mk = |scene: &str, t: i64, r: Option<f64>| ManifestRow {
            scene_name: scene.into(),
            timestamp: t,
            ..row("a", r, None)
        };
        let rows = [mk("s2", 5_000_000, Some(0.4)), mk("s1", 3_000_000, Some(1.0)), mk("s1", 1_000_000, Some(0.5))];
        let refs: Vec<&ManifestRow> = rows.iter().collect();
        let s = scene_series(&refs);
        assert_eq!(s.iter().map(|s| s.scene_name.as_str()).collect::<Vec<_>>(), ["s1", "s2"]);
        assert_eq!(s[0].points, vec![(0.0, 0.5), (2.0, 1.0)]);
        assert_eq!((s[0].mean_r, s[0].min_r), (Some(0.75), Some(0.5)));
        assert_eq!(s[1].points, vec![(0.0, 0.4)]);
    }
}
