//! Scores a data team can trust on real images (issue 25), on the fixture world with the
//! fixture segmenter: `r_real` from a real-image cache built once and reused by every world,
//! refused for another model; `r_rel` ranking drifted frames as R does; the real images scored
//! as a world; the leave-one-camera-out aligned score unbiased on frames without drift; and the
//! per-axis drift intervals on frames drifted along the road only.

use std::path::Path;
use std::process::{Command, Output};

mod common;
mod spearman;

use nrseg_fixtures::{ALONG_ROAD_ROOT, LABELS_DIR, VERSION, segmenter_model, shared_world};
use nrseg_schemas::drift::{DriftFrame, GrossError};
use nrseg_schemas::manifest::{self, ManifestRow};
use pgcm::geometry::camera::ImageTransform;
use pgcm::reference::{Reference, ReferenceSettings};
use spearman::spearman;

/// The model at the scoring size: these tests check the scores built on M_s, not NRSeg's
/// segmentation (the fixture segmenter costs 16 times as much at 1536x1024).
const FAST_SEGMENTATION: [&str; 4] = ["--preprocess", "direct", "--input-size", "384x256"];

fn pgcm(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pgcm-score"))
        .args(["--dataroot", shared_world().to_str().unwrap(), "--version", VERSION, "--quiet"])
        .args(FAST_SEGMENTATION)
        .args(args)
        .output()
        .unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Scores `world` into `out` with `extra` flags; returns the rows and the log.
fn score(world: &[&str], out: &Path, extra: &[&str]) -> (Vec<ManifestRow>, String) {
    let model = segmenter_model().display().to_string();
    let o = pgcm(&[world, &["--model", &model, "--out", s(out)], extra].concat());
    let log = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(o.status.code(), Some(0), "{log}");
    (manifest::read(out).unwrap().rows, log)
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    s / n as f64
}

/// A copy of the fixture segmenter that is another file: the same graph with a `doc_string`
/// appended (ONNX's ModelProto field 6, length-delimited; a protobuf parser merges a field
/// appended to a message), so its SHA-256 differs while it segments alike.
fn other_model(dir: &Path) -> std::path::PathBuf {
    let mut bytes = std::fs::read(segmenter_model()).unwrap();
    bytes.extend_from_slice(&[0x32, 0x05]);
    bytes.extend_from_slice(b"other");
    let path = dir.join("other.onnx");
    std::fs::write(&path, bytes).unwrap();
    path
}

#[test]
fn r_real_comes_from_a_cache_built_once_reused_by_every_world_and_refused_for_another_model() {
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("real-cache");
    let (perldiff, log) = score(&["--world", "perldiff"], &dir.path().join("p.parquet"), &["--real-cache", s(&cache)]);
    assert!(perldiff.iter().all(|r| r.r_real.is_some() && r.r_rel.is_some()), "r_real for every frame");
    assert!(log.contains("real images: 120 segmented and cached, 0 read from the cache"), "{log}");
    for r in &perldiff {
        let (real, rel) = (r.r_real.unwrap(), r.r_rel.unwrap());
        assert!(real >= 0.9, "{}: the real frame matches its map: r_real {real:.3}", r.sample_token);
        assert!((rel - r.r.unwrap() / real).abs() < 1e-12);
        assert!(r.cameras.iter().all(|c| c.iou_real.is_some() || c.reference_pixels == 0));
    }

    // MagicDrive pairs with the same samples: nothing is segmented again, and r_real (the real
    // frames' R, whatever the world) is the same figure.
    let (magicdrive, log) =
        score(&["--world", "magicdrive"], &dir.path().join("m.parquet"), &["--real-cache", s(&cache)]);
    assert!(
        log.contains("all 120 read from the cache") && log.contains("segmentation of real images skipped"),
        "{log}"
    );
    for (m, p) in magicdrive.iter().zip(&perldiff) {
        assert_eq!((&m.sample_token, m.r_real), (&p.sample_token, p.r_real));
    }

    // Another model (another SHA-256) is refused, naming the key's field; so is another scoring size.
    let other = other_model(dir.path());
    let o = pgcm(&[
        "--world",
        "perldiff",
        "--model",
        s(&other),
        "--real-cache",
        s(&cache),
        "--out",
        s(&dir.path().join("x.parquet")),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("model_sha256: cache") && err.contains(s(&cache)), "{err}");
    let model = segmenter_model().display().to_string();
    let o = pgcm(&[
        "--world",
        "perldiff",
        "--model",
        &model,
        "--score-size",
        "192x128",
        "--real-cache",
        s(&cache),
        "--out",
        s(&dir.path().join("y.parquet")),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("segmentation.output: cache [384,256], this run [192,128]"), "{err}");
    assert!(!dir.path().join("x.parquet").exists() && !dir.path().join("y.parquet").exists());
}

#[test]
fn r_rel_ranks_the_drifted_frames_as_r_does_and_the_real_world_is_its_own_baseline() {
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("real-cache");
    let (rows, _) = score(&["--world", "perldiff"], &dir.path().join("p.parquet"), &["--real-cache", s(&cache)]);
    let truth = common::drift("perldiff");
    let reference = Reference::open(shared_world(), VERSION, ReferenceSettings::default()).unwrap();
    let t = ImageTransform::resize(1600, 900, 384, 256);
    let row_of = |f: &DriftFrame| rows.iter().find(|r| r.sample_token == f.sample_token.to_string()).unwrap();
    let rigid: Vec<&DriftFrame> =
        truth.frames.iter().filter(|f| f.gross_error == GrossError::None && !f.has_object_drift()).collect();
    let severity: Vec<f64> =
        rigid.iter().map(|f| 1.0 - common::mean(&common::predicted_ious(&reference, f, &t).0)).collect();
    let r: Vec<f64> = rigid.iter().map(|f| row_of(f).r.unwrap()).collect();
    let rel: Vec<f64> = rigid.iter().map(|f| row_of(f).r_rel.unwrap()).collect();
    let (rho_r, rho_rel) = (spearman(&severity, &r), spearman(&severity, &rel));
    eprintln!("Spearman with the drift's severity over {} frames: R {rho_r:.3}, r_rel {rho_rel:.3}", rigid.len());
    assert!(rho_rel <= rho_r + 0.05, "r_rel ranks the drift worse than R: {rho_rel:.3} vs {rho_r:.3}");

    // The real images as a world, from the same cache: no segmentation at all, and every figure
    // is its own baseline (r = r_real, r_rel = 1).
    let (real, log) = score(&["--world", "real"], &dir.path().join("real.parquet"), &["--real-cache", s(&cache)]);
    assert!(log.contains("segmentation of real images skipped"), "{log}");
    assert_eq!(real.len(), rows.len());
    for (a, b) in real.iter().zip(&rows) {
        assert_eq!((&a.sample_token, a.r), (&b.sample_token, b.r_real), "the real world's R is r_real");
        assert_eq!(a.r_rel, Some(1.0));
        assert!(
            std::path::Path::new(&a.cameras[0].image).extension().is_some_and(|e| e == "jpg")
                && a.cameras[0].image.contains("/samples/CAM_FRONT/")
        );
    }
    let o = Command::new(env!("CARGO_BIN_EXE_pgcm-score"))
        .args(["summary", s(&dir.path().join("p.parquet")), s(&dir.path().join("real.parquet"))])
        .output()
        .unwrap();
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(table.lines().next().unwrap().contains("mean R  r_real   r_rel"), "{table}");
    assert!(table.lines().any(|l| l.starts_with("real ") && l.contains(" 1.000 ")), "{table}");
}

/// The fixture's label images of every real image (the renderer's own segmentation: no drift,
/// no segmentation error) at the scoring size, each camera's map shifted by a random 0-3 pixels
/// on each axis, as a segmenter's or a calibration's error shifts a whole mask, written as
/// `dir/<CAM>/<basename>.png`. Independent per camera: no offset of the map explains them.
fn jittered_labels(dir: &Path) {
    let mut state: u64 = 0x9e37_79b9_7f4a_7c15;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state % 7) as i64 - 3
    };
    let labels = shared_world().join(LABELS_DIR);
    let mut cameras: Vec<_> = std::fs::read_dir(&labels).unwrap().map(|e| e.unwrap().path()).collect();
    cameras.sort();
    for cam in cameras {
        let mut files: Vec<_> = std::fs::read_dir(&cam).unwrap().map(|e| e.unwrap().path()).collect();
        files.sort();
        let out = dir.join(cam.file_name().unwrap());
        std::fs::create_dir_all(&out).unwrap();
        for f in files {
            let ids = image::open(&f).unwrap().to_luma8();
            let (w, h) = ids.dimensions();
            let (dx, dy) = (next(), next());
            // Nearest at pixel centres to 384x256 (as the scorer reads label maps), then shifted
            // with the border repeated.
            let small = image::GrayImage::from_fn(384, 256, |x, y| {
                let sx = (i64::from(x) - dx).clamp(0, 383) as u32;
                let sy = (i64::from(y) - dy).clamp(0, 255) as u32;
                let u = ((f64::from(sx) + 0.5) * f64::from(w) / 384.0) as u32;
                let v = ((f64::from(sy) + 0.5) * f64::from(h) / 256.0) as u32;
                *ids.get_pixel(u.min(w - 1), v.min(h - 1))
            });
            small.save(out.join(f.file_name().unwrap())).unwrap();
        }
    }
}

#[test]
fn without_drift_the_leave_one_camera_out_score_is_unbiased_and_r_aligned_is_not() {
    // Every real frame of the fixture (60, no drift of any kind), segmented by the renderer's
    // label images with each camera's map shifted by up to 3 pixels.
    let dir = tempfile::tempdir().unwrap();
    let masks = dir.path().join("masks");
    jittered_labels(&masks);
    let template = format!("{}/{{camera}}/{{basename}}.png", masks.display());
    let o = Command::new(env!("CARGO_BIN_EXE_pgcm-score"))
        .args(["--dataroot", shared_world().to_str().unwrap(), "--version", VERSION, "--quiet"])
        .args(["--world", "real", "--split", "all", "--masks", &template, "--drift"])
        .args(["--out", s(&dir.path().join("real.parquet"))])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", String::from_utf8_lossy(&o.stderr));
    let rows = manifest::read(&dir.path().join("real.parquet")).unwrap().rows;
    assert_eq!(rows.len(), 60);
    let diff = |f: &dyn Fn(&ManifestRow) -> f64| mean(rows.iter().map(|r| f(r) - r.r.unwrap()));
    let aligned = diff(&|r| r.drift.unwrap().r_aligned.unwrap());
    let cv = diff(&|r| r.drift.unwrap().r_aligned_cv.unwrap());
    eprintln!(
        "over {} frames without drift: mean r_aligned - r {aligned:+.4}, mean r_aligned_cv - r {cv:+.4}",
        rows.len()
    );
    assert!(cv.abs() <= 0.005, "r_aligned_cv is biased: {cv:+.4}");
    assert!(aligned >= 0.002 && aligned > 2.0 * cv.abs(), "r_aligned - r {aligned:+.4} against {cv:+.4}");
}

#[test]
fn a_drift_along_the_road_is_pinned_across_it_and_determined_along_it_only_where_the_road_says() {
    // Every frame of this root is drawn shifted along the ego's heading, by up to 2.5 m.
    let dir = tempfile::tempdir().unwrap();
    let root = shared_world().join(ALONG_ROAD_ROOT);
    let (rows, _) =
        score(&["--world", "perldiff", "--world-root", s(&root)], &dir.path().join("a.parquet"), &["--drift"]);
    let truth: nrseg_schemas::drift::DriftFile =
        serde_json::from_slice(&std::fs::read(root.join("drift.json")).unwrap()).unwrap();
    let reference = Reference::open(shared_world(), VERSION, ReferenceSettings::default()).unwrap();
    let (mut longer, mut free) = (0, Vec::new());
    for f in &truth.frames {
        let row = rows.iter().find(|r| r.sample_token == f.sample_token.to_string()).unwrap();
        let d = row.drift.unwrap();
        let yaw = reference.frame(f.sample_token).unwrap().bev.yaw;
        // The drawn shift along the heading, from drift.json (global frame).
        let along_truth = f.shift_m[0] * yaw.cos() + f.shift_m[1] * yaw.sin();
        let (along, across) = (d.along_m.unwrap(), d.across_m.unwrap());
        let (sa, sc) = (d.sigma_along_m.unwrap(), d.sigma_across_m.unwrap());
        eprintln!(
            "{}: drawn {along_truth:+.2} m along; estimated {along:+.2} ± {sa:.2} along, {across:+.2} ± {sc:.2} across \
             (axis {:+.1} deg)",
            &row.sample_token[..6],
            d.axis_deg.unwrap()
        );
        assert!(across.abs() <= 0.1 && sc <= 0.35, "{}: across {across:+.2} ± {sc:.2}", row.sample_token);
        assert!(
            (along - along_truth).abs() <= 0.25 + 1e-9,
            "{}: along {along:+.2} vs {along_truth:+.2}",
            row.sample_token
        );
        longer += usize::from(sa > sc);
        if sa >= 0.5 {
            free.push(sa / sc);
        }
    }
    let n = truth.frames.len();
    eprintln!("along sigma above across in {longer} of {n} frames; {} frames with along sigma >= 0.5 m", free.len());
    assert!(4 * longer >= 3 * n, "{longer} of {n}");
    assert!(free.len() >= 4 && free.iter().all(|&k| k >= 5.0), "along / across where the road is straight: {free:.1?}");
}
