//! The gallery: which frames a person looks at (the worst k, and a random sample for comparison)
//! and their images. Only the frames shown are drawn, so a report of a long run costs little
//! more than one of a short run.
//!
//! A frame is redrawn with the scorer's own stages ([`prepare`], the model, [`camera_masks`]),
//! so M_r and M_s in the pictures are the masks the frame was scored on.

use std::collections::HashSet;
use std::path::Path;

use image::{Rgb, RgbImage};
use nrseg_schemas::Token;
use nrseg_schemas::manifest::ManifestRow;
use nrseg_schemas::nuscenes::index::file_stem;
use rayon::prelude::*;
use sha2::Digest;

use crate::bev::{BevClass, BevLabels};
use crate::inspect::read_rgb;
use crate::io::{write_atomic, write_png_atomic};
use crate::overlay::overlay;
use crate::pipeline::stages::{Prepared, ScoreSettings, StageTimes, camera_masks, prepare};
use crate::reference::Reference;
use crate::score::Counts;
use crate::segment::{QueryLogits, Segmenter};
use crate::world::World;

/// Width of the real image as shown beside the overlays (16:9, like the camera).
const REAL_WIDTH: u32 = 384;
/// JPEG quality of the gallery images.
const JPEG_QUALITY: u8 = 88;

/// BEV class colours of the detail pages, in [`BevClass::ALL`] order; later classes are painted
/// over earlier ones.
pub const BEV_COLOURS: [[u8; 3]; 6] =
    [[128, 64, 128], [230, 230, 230], [244, 35, 232], [255, 60, 60], [230, 220, 40], [255, 160, 0]];

/// The rows a group's gallery shows, as indices into the rows.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Selection {
    /// The `worst` lowest R, lowest first (ties by sample token).
    pub worst: Vec<usize>,
    /// A random sample of the other rows with an R, in sampled order.
    pub random: Vec<usize>,
}

/// A frame's position in the seeded random order: a hash, so the sample does not depend on the
/// order of the rows and the same seed shows the same frames again.
fn sample_key(seed: u64, token: &str) -> [u8; 32] {
    let mut h = sha2::Sha256::new();
    h.update(seed.to_le_bytes());
    h.update(token.as_bytes());
    h.finalize().into()
}

/// Chooses the gallery of one group (`group`: indices into `rows`). Rows without an R cannot be
/// ranked and are left out (the report lists failed frames separately); each sample is shown once.
pub fn select(rows: &[ManifestRow], group: &[usize], worst: usize, random: usize, seed: u64) -> Selection {
    let mut ranked: Vec<usize> = group.iter().copied().filter(|&i| rows[i].r.is_some()).collect();
    ranked.sort_by(|&a, &b| {
        let (ra, rb) = (&rows[a], &rows[b]);
        ra.r.unwrap().total_cmp(&rb.r.unwrap()).then_with(|| ra.sample_token.cmp(&rb.sample_token))
    });
    let mut seen = HashSet::new();
    ranked.retain(|&i| seen.insert(rows[i].sample_token.as_str()));
    let rest = ranked.split_off(worst.min(ranked.len()));
    let mut sampled: Vec<([u8; 32], usize)> =
        rest.into_iter().map(|i| (sample_key(seed, &rows[i].sample_token), i)).collect();
    sampled.sort_unstable();
    Selection { worst: ranked, random: sampled.into_iter().take(random).map(|(_, i)| i).collect() }
}

/// The `k` frames of a group (`group`: indices into `rows`) whose estimated drift
/// (`pgcm-score --drift`) moved the map furthest: largest translation √(dx² + dy²) first, ties
/// by larger |dyaw|, then by sample token; each sample once, rows without an estimate left out.
pub fn select_drift(rows: &[ManifestRow], group: &[usize], k: usize) -> Vec<usize> {
    let key = |i: usize| rows[i].drift.as_ref().map(|d| (super::drift::translation_m(d), d.yaw_deg.abs()));
    let mut ranked: Vec<(f64, f64, usize)> = group.iter().filter_map(|&i| key(i).map(|(t, yaw)| (t, yaw, i))).collect();
    ranked.sort_by(|a, b| {
        b.0.total_cmp(&a.0).then(b.1.total_cmp(&a.1)).then_with(|| rows[a.2].sample_token.cmp(&rows[b.2].sample_token))
    });
    let mut seen = HashSet::new();
    ranked.into_iter().map(|(_, _, i)| i).filter(|&i| seen.insert(rows[i].sample_token.as_str())).take(k).collect()
}

/// What was drawn of one camera; paths are relative to the report's root.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DrawnCamera {
    /// Channel.
    pub channel: &'static str,
    /// M_r (green) and M_s (blue) outlined on the synthetic image, their disagreement magenta.
    pub overlay: Option<String>,
    /// The real camera image.
    pub real: Option<String>,
    /// IoU of the redrawn masks under the run's empty-camera rule (equals the manifest's unless
    /// the model or the data changed since scoring).
    pub iou: Option<f64>,
    /// What could not be drawn, and why.
    pub error: Option<String>,
}

/// What was drawn of one frame.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DrawnFrame {
    /// The BEV labels as a colour composite (front up, left on the left).
    pub bev: Option<String>,
    /// Why the BEV labels could not be drawn.
    pub bev_error: Option<String>,
    /// The six cameras in [`nrseg_schemas::nuscenes::CAMERAS`] order.
    pub cameras: Vec<DrawnCamera>,
}

/// One frame to draw.
#[derive(Debug, Clone)]
pub struct Job<'a> {
    /// Dataset and reference settings of its manifest.
    pub reference: &'a Reference,
    /// The world whose images are drawn.
    pub world: &'a World,
    /// Its run's score settings.
    pub settings: &'a ScoreSettings,
    /// Index of its model in the segmenters passed to [`draw_all`]; `None` with precomputed masks.
    pub segmenter: Option<usize>,
    /// The sample.
    pub token: Token,
    /// Directory of its images, relative to the report root.
    pub dir: String,
}

/// Draws `jobs` into `root`, a few frames at a time (preparation and drawing on all cores,
/// inference on this thread), so memory stays bounded however many frames are shown. A frame
/// that cannot be drawn gets the reason instead of stopping the report.
pub fn draw_all(jobs: &[Job<'_>], segmenters: &mut [Segmenter], root: &Path) -> Vec<Result<DrawnFrame, String>> {
    let times = StageTimes::default();
    let mut out = Vec::with_capacity(jobs.len());
    for chunk in jobs.chunks(2 * rayon::current_num_threads()) {
        let prepared: Vec<Prepared> =
            chunk.par_iter().map(|j| prepare(j.reference, j.world, j.settings, j.token, &times)).collect();
        let logits: Vec<Result<Vec<QueryLogits>, String>> =
            chunk.iter().zip(&prepared).map(|(j, p)| infer(p, j.segmenter.map(|s| &mut segmenters[s]))).collect();
        let drawn: Vec<Result<DrawnFrame, String>> =
            chunk.par_iter().zip(prepared).zip(logits).map(|((j, p), logits)| draw(j, &p, logits?, root)).collect();
        out.extend(drawn);
    }
    out
}

fn infer(p: &Prepared, segmenter: Option<&mut Segmenter>) -> Result<Vec<QueryLogits>, String> {
    let inputs = p.tensors();
    match (segmenter, inputs.is_empty()) {
        (_, true) => Ok(Vec::new()),
        (Some(seg), false) => seg.infer(&inputs).map_err(|e| e.to_string()),
        (None, false) => Err("no segmentation model to draw M_s with".to_owned()),
    }
}

fn draw(job: &Job<'_>, p: &Prepared, logits: Vec<QueryLogits>, root: &Path) -> Result<DrawnFrame, String> {
    let masks = camera_masks(p, logits, job.settings)?;
    let frame = job.reference.frame(job.token).map_err(|e| e.to_string())?;
    let dir = root.join(&job.dir);
    let rel = |name: &str| format!("{}/{name}", job.dir);
    let (bev, bev_error) = match job.reference.bev_labels(&frame) {
        Ok(labels) => match write_png_atomic(&dir.join("bev.png"), &bev_image(&labels).into()) {
            Ok(()) => (Some(rel("bev.png")), None),
            Err(e) => (None, Some(format!("cannot write bev.png: {e}"))),
        },
        Err(e) => (None, Some(e.to_string())),
    };
    let cameras = frame
        .cameras
        .iter()
        .zip(masks)
        .enumerate()
        .map(|(i, (view, masks))| {
            let ch = view.channel;
            let mut errors = Vec::new();
            let mut cam = DrawnCamera { channel: ch, overlay: None, real: None, iou: None, error: None };
            match masks {
                Ok((mr, ms)) => {
                    let min = job.settings.min_pixels(p.scored_region(i).unwrap_or((0, mr.width, 0, mr.height)));
                    cam.iou = Counts::of(&mr, &ms).iou_min(job.settings.empty_rule, min.mask);
                    let name = format!("{ch}.jpg");
                    let path = job.world.image_path(ch, file_stem(&view.filename));
                    match read_rgb(&path)
                        .map_err(|e| e.to_string())
                        .and_then(|img| write_jpeg(&dir.join(&name), &overlay(&img, &mr, None, Some(&ms))))
                    {
                        Ok(()) => cam.overlay = Some(rel(&name)),
                        Err(e) => errors.push(e),
                    }
                }
                Err(e) => errors.push(e),
            }
            let name = format!("{ch}_real.jpg");
            let real = job.reference.index.dataroot().join(&view.filename);
            match read_rgb(&real).map_err(|e| e.to_string()).and_then(|img| {
                let h = (REAL_WIDTH as f64 * f64::from(img.height()) / f64::from(img.width())).round() as u32;
                let small = image::imageops::resize(&img, REAL_WIDTH, h.max(1), image::imageops::FilterType::Triangle);
                write_jpeg(&dir.join(&name), &small)
            }) {
                Ok(()) => cam.real = Some(rel(&name)),
                Err(e) => errors.push(e),
            }
            cam.error = (!errors.is_empty()).then(|| errors.join("; "));
            cam
        })
        .collect();
    Ok(DrawnFrame { bev, bev_error, cameras })
}

/// Encodes without chroma subsampling, so the one-pixel mask outlines keep their colour.
fn write_jpeg(path: &Path, img: &RgbImage) -> Result<(), String> {
    let mut buf = Vec::new();
    let mut encoder = jpeg_encoder::Encoder::new(&mut buf, JPEG_QUALITY);
    encoder.set_sampling_factor(jpeg_encoder::SamplingFactor::F_1_1);
    let (w, h) = (img.width() as u16, img.height() as u16);
    encoder
        .encode(img.as_raw(), w, h, jpeg_encoder::ColorType::Rgb)
        .map_err(|e| format!("cannot encode {}: {e}", path.display()))?;
    write_atomic(path, &buf).map_err(|e| format!("cannot write {}: {e}", path.display()))
}

/// The six classes as one colour image seen from above: front up, left on the left (label rows
/// run along ego x with the front last, columns along ego y to the left), the ego a white dot.
pub fn bev_image(labels: &BevLabels) -> RgbImage {
    let n = labels.grid.size;
    let mut img = RgbImage::from_pixel(n as u32, n as u32, Rgb([40, 40, 40]));
    for (class, colour) in BevClass::ALL.into_iter().zip(BEV_COLOURS) {
        for row in 0..n {
            for col in 0..n {
                if labels.get(row, col, class) {
                    img.put_pixel((n - 1 - col) as u32, (n - 1 - row) as u32, Rgb(colour));
                }
            }
        }
    }
    if let Some((row, col)) = labels.grid.cell(nalgebra::Point2::origin()) {
        let (x, y) = ((n - 1 - col) as i64, (n - 1 - row) as i64);
        for (dx, dy) in (-1..=1).flat_map(|dx| (-1..=1).map(move |dy| (dx, dy))) {
            let (px, py) = (x + dx, y + dy);
            if (0..n as i64).contains(&px) && (0..n as i64).contains(&py) {
                img.put_pixel(px as u32, py as u32, Rgb([255, 255, 255]));
            }
        }
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(rs: &[(&str, Option<f64>)]) -> Vec<ManifestRow> {
        rs.iter().map(|&(t, r)| ManifestRow { sample_token: t.into(), r, ..ManifestRow::default() }).collect()
    }

    #[test]
    fn worst_first_then_a_seeded_sample_of_the_rest() {
        let rows = rows(&[
            ("a", Some(0.9)),
            ("b", Some(0.1)),
            ("c", None),
            ("d", Some(0.1)),
            ("e", Some(0.5)),
            ("f", Some(0.7)),
        ]);
        let all: Vec<usize> = (0..rows.len()).collect();
        let s = select(&rows, &all, 3, 10, 0);
        assert_eq!(s.worst, vec![1, 3, 4], "lowest R first, ties by token, no row without R");
        let mut random = s.random.clone();
        random.sort_unstable();
        assert_eq!(random, vec![0, 5], "the sample comes from the other rows with an R");
        assert_eq!(select(&rows, &all, 3, 10, 0), s, "the same seed gives the same sample");
        let reversed: Vec<usize> = all.iter().rev().copied().collect();
        assert_eq!(select(&rows, &reversed, 3, 10, 0), s, "row order does not matter");
        assert_eq!(select(&rows, &all, 3, 1, 0).random.len(), 1);
    }

    #[test]
    fn largest_drift_first_ties_by_yaw_then_token() {
        let drift = |x_m: f64, y_m: f64, yaw_deg: f64| {
            Some(nrseg_schemas::manifest::Drift { x_m, y_m, yaw_deg, ..Default::default() })
        };
        let mut rows = rows(&[
            ("a", Some(0.9)),
            ("b", Some(0.1)),
            ("c", None),
            ("d", Some(0.5)),
            ("e", Some(0.5)),
            ("f", Some(0.7)),
            ("g", Some(0.2)),
            ("h", Some(0.3)),
        ]);
        let drifts = [
            drift(0.5, 0.0, 0.0),  // a: 0.5 m
            drift(0.0, -2.0, 0.5), // b: 2 m, |yaw| 0.5
            None,                  // c: no estimate
            drift(0.0, 2.0, 0.0),  // d: 2 m, |yaw| 0
            drift(2.0, 0.0, -1.5), // e: 2 m, |yaw| 1.5
            drift(0.0, 0.0, 3.0),  // f: 0 m
            drift(3.0, 4.0, 0.0),  // g: 5 m
            drift(-2.0, 0.0, 1.5), // h: as e, so by token
        ];
        for (r, d) in rows.iter_mut().zip(drifts) {
            r.drift = d;
        }
        let all: Vec<usize> = (0..rows.len()).collect();
        assert_eq!(
            select_drift(&rows, &all, 10),
            vec![6, 4, 7, 1, 3, 0, 5],
            "by magnitude, ties by larger |yaw|, then token"
        );
        assert_eq!(select_drift(&rows, &all, 2), vec![6, 4]);
        let reversed: Vec<usize> = all.iter().rev().copied().collect();
        assert_eq!(select_drift(&rows, &reversed, 10), select_drift(&rows, &all, 10), "row order does not matter");
        assert!(select_drift(&rows, &[2], 3).is_empty(), "no estimate, nothing shown");
    }

    #[test]
    fn bev_composite_puts_the_front_up_and_the_left_left() {
        let grid = crate::bev::BevGrid { lo: -2.0, resolution: 1.0, size: 5 };
        let mut labels = BevLabels::empty(grid);
        labels.packed_mut()[4 * 5 + 4] = BevClass::Walkway.bit(); // front-left cell (row 4, col 4)
        labels.packed_mut()[1] = BevClass::Drivable.bit(); // back-right cell (row 0, col 1)
        let img = bev_image(&labels);
        assert_eq!(img.get_pixel(0, 0).0, BEV_COLOURS[2]);
        assert_eq!(img.get_pixel(3, 4).0, BEV_COLOURS[0]);
        assert_eq!(img.get_pixel(2, 2).0, [255, 255, 255], "the ego in the middle");
    }
}
