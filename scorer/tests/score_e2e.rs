//! `pgcm-score` end to end on the fixture world with the fixture segmenter: scores follow the
//! injected drift, bad images become error rows, and interrupted runs resume to the same file.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

mod common;
mod spearman;

use common::drift;
use nalgebra::{Point2, Vector2};
use nrseg_fixtures::{VERSION, segmenter_model, shared_world};
use nrseg_schemas::drift::{DriftFrame, GrossError};
use nrseg_schemas::manifest::{self, ManifestRow};
use pgcm::bev::BevClass;
use pgcm::drift::Offset;
use pgcm::frame::FrameGeometry;
use pgcm::geometry::GroundPose;
use pgcm::geometry::camera::ImageTransform;
use pgcm::reference::{Reference, ReferenceSettings};
use spearman::spearman;

/// Segmentation flags for tests that check something other than segmentation: the fixture
/// segmenter at NRSeg's 1536x1024 (the default `--preprocess nrseg`) costs 16 times as much as
/// at the scoring size, and these tests only need a segmentation, not NRSeg's.
const FAST_SEGMENTATION: [&str; 4] = ["--preprocess", "direct", "--input-size", "384x256"];

fn pgcm(args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_pgcm-score"));
    c.args(["--dataroot", shared_world().to_str().unwrap(), "--version", VERSION, "--quiet"]).args(args);
    c
}

fn run(args: &[&str]) -> Output {
    pgcm(args).output().unwrap()
}

fn model() -> String {
    segmenter_model().display().to_string()
}

/// Runs the scorer and returns the rows of its output (a file, or a directory of shards).
fn score(world: &str, out: &Path, extra: &[&str]) -> Vec<ManifestRow> {
    let m = model();
    let o = run(&[&["--world", world, "--model", &m, "--out", out.to_str().unwrap()], extra].concat());
    assert_eq!(o.status.code(), Some(0), "{}", String::from_utf8_lossy(&o.stderr));
    manifest::read_all(&[out.to_path_buf()]).unwrap().rows
}

/// Compares manifests row by row with a short message instead of a dump of both.
fn assert_same_rows(a: &[ManifestRow], b: &[ManifestRow]) {
    assert_eq!(a.len(), b.len(), "row counts differ");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        if x != y {
            let (dx, dy) = (format!("{x:?}"), format!("{y:?}"));
            let at = dx.bytes().zip(dy.bytes()).position(|(a, b)| a != b).unwrap_or(0);
            let window = |d: &str| d[at.saturating_sub(80)..(at + 80).min(d.len())].to_owned();
            panic!("row {i} differs near: {} | {}", window(&dx), window(&dy));
        }
    }
}

/// Scores a world with `--drift` and checks R against the injected drift: zero-drift frames
/// score high; over the rigidly drifted frames R ranks like the drift's geometric effect (the IoU
/// loss the moved map causes in the cameras, from `drift.json`), and gross errors score below
/// every rigid frame. Frames with an object drift are left out of the map's checks (their error
/// is one the map's geometry does not predict) and checked by [`check_objects`] instead, on the
/// same rows. Then [`check_drift_estimates`].
fn check_world(world: &str) {
    let dir = tempfile::tempdir().unwrap();
    let rows = score(world, &dir.path().join("s.parquet"), &["--drift"]);
    let truth = drift(world);
    assert_eq!(rows.len(), truth.frames.len(), "one row per synthetic frame");
    let r_of = |f: &DriftFrame| rows.iter().find(|r| r.sample_token == f.sample_token.to_string()).unwrap().r.unwrap();
    let rigid: Vec<&DriftFrame> =
        truth.frames.iter().filter(|f| f.gross_error == GrossError::None && !f.has_object_drift()).collect();
    for f in rigid.iter().filter(|f| f.is_exact()) {
        assert!(r_of(f) >= 0.95, "{world}: zero-drift frame {} scores {:.3}", f.sample_token, r_of(f));
    }
    let reference = Reference::open(shared_world(), VERSION, ReferenceSettings::default()).unwrap();
    let t = ImageTransform::resize(1600, 900, 384, 256);
    let (severity, r): (Vec<f64>, Vec<f64>) =
        rigid.iter().map(|f| (1.0 - common::mean(&common::predicted_ious(&reference, f, &t).0), r_of(f))).unzip();
    let rho = spearman(&severity, &r);
    eprintln!("{world}: Spearman(drift severity, R) = {rho:.3}");
    assert!(rho <= -0.9, "{world}: Spearman(drift severity, R) = {rho:.3}\n severity {severity:.3?}\n R {r:.3?}");
    let lowest_rigid = r.iter().copied().fold(f64::INFINITY, f64::min);
    for f in truth.frames.iter().filter(|f| f.gross_error != GrossError::None) {
        assert!(
            r_of(f) < lowest_rigid,
            "{world}: gross error {:?} scores {:.3} above a rigid frame ({lowest_rigid:.3})",
            f.gross_error,
            r_of(f)
        );
    }
    check_drift_estimates(world, &rows, &rigid, &reference);
    check_objects(world, &rows);
}

/// The drift estimates against the injected drift: for at least 90 % of the rigidly drifted
/// frames inside the search range (±3 m, ±3°), within 0.25 m and 0.5° of it (`drift.json`
/// records the motion in the global frame about the LIDAR_TOP ego position; the estimate is in
/// the BEV frame); re-aligned, those frames score higher; and the sample's labels moved by the
/// estimate (what `nrseg-train --realign` trains on) are closer, class by class, to the layout
/// the frame shows than the labels as annotated.
fn check_drift_estimates(world: &str, rows: &[ManifestRow], rigid: &[&DriftFrame], reference: &Reference) {
    let row_of = |f: &DriftFrame| rows.iter().find(|r| r.sample_token == f.sample_token.to_string()).unwrap();
    let (mut good, mut errors) = (0, Vec::new());
    let (mut r_sum, mut aligned_sum) = (0.0, 0.0);
    // Per class: Σ IoU with the frame's true labels of the labels as annotated and realigned.
    let mut label_iou = [[0.0; 2]; BevClass::ALL.len()];
    let mut label_frames = [0usize; BevClass::ALL.len()];
    for f in rigid {
        let frame = reference.frame(f.sample_token).unwrap();
        let yaw = frame.bev.yaw;
        let (s, c) = yaw.sin_cos();
        let [gx, gy] = f.shift_m;
        let (tx, ty, tr) = (c * gx + s * gy, -s * gx + c * gy, f.rotation_deg);
        if tx.abs() > 3.0 || ty.abs() > 3.0 || tr.abs() > 3.0 {
            continue;
        }
        let row = row_of(f);
        let d = row.drift.unwrap_or_else(|| panic!("{world}: no drift estimate for {}", f.sample_token));
        let (em, edeg) = ((d.x_m - tx).hypot(d.y_m - ty), (d.yaw_deg - tr).abs());
        good += usize::from(em <= 0.25 + 1e-9 && edeg <= 0.5 + 1e-9);
        errors.push((em, edeg));
        if !f.is_exact() {
            r_sum += row.r.unwrap();
            aligned_sum += d.r_aligned.unwrap();
            let truth = reference.bev_labels(&FrameGeometry { bev: true_labels_frame(f, &frame.bev), ..frame.clone() });
            let truth = truth.unwrap();
            let offset = Offset::from(&d);
            let labels = [reference.bev_labels(&frame).unwrap(), reference.bev_labels_moved(&frame, &offset).unwrap()];
            for (k, class) in BevClass::ALL.into_iter().enumerate() {
                if truth.count(class) > 0 {
                    label_frames[k] += 1;
                    for (sum, l) in label_iou[k].iter_mut().zip(&labels) {
                        *sum += iou(&l.channel(class), &truth.channel(class));
                    }
                }
            }
        }
    }
    for (k, class) in BevClass::ALL.into_iter().enumerate() {
        let n = label_frames[k].max(1) as f64;
        let [annotated, realigned] = label_iou[k].map(|s| s / n);
        eprintln!(
            "{world}: {} labels vs the true layout, mean IoU over {} frames: as annotated {annotated:.3}, realigned {realigned:.3}",
            class.name(),
            label_frames[k]
        );
        assert!(
            label_frames[k] == 0 || realigned > annotated,
            "{world}: realigned {} labels ({realigned:.3}) are no closer to the true layout than as annotated ({annotated:.3})",
            class.name()
        );
    }
    let shown: Vec<String> = errors.iter().map(|(m, d)| format!("{m:.2} m {d:.2} deg")).collect();
    eprintln!("{world}: drift estimate errors {}", shown.join(", "));
    assert!(
        10 * good >= 9 * errors.len(),
        "{world}: {good} of {} estimates within 0.25 m, 0.5 deg: {shown:?}",
        errors.len()
    );
    assert!(aligned_sum > r_sum, "{world}: re-aligned R {aligned_sum:.3} is no better than R {r_sum:.3} (summed)");
}

/// IoU of two 0/1 masks; 1 when both are empty.
pub fn iou(a: &[u8], b: &[u8]) -> f64 {
    let (i, u) = a.iter().zip(b).fold((0u64, 0u64), |(i, u), (&x, &y)| (i + u64::from(x & y), u + u64::from(x | y)));
    if u == 0 { 1.0 } else { i as f64 / u as f64 }
}

/// The frame in which the true map reads as the map `f` drew reads in the sample's frame `bev`:
/// `drift.json`'s motion `T(p) = pivot + Rot(θ)(p - pivot) + shift` (global frame) undone,
/// `T⁻¹ ∘ bev`, written out here from the fixture's definition rather than through the
/// scorer's `Offset` (which it checks).
fn true_labels_frame(f: &DriftFrame, bev: &GroundPose) -> GroundPose {
    let theta = f.rotation_deg.to_radians();
    let (s, c) = (-theta).sin_cos();
    let d = Vector2::new(bev.origin.x - f.shift_m[0] - f.pivot[0], bev.origin.y - f.shift_m[1] - f.pivot[1]);
    GroundPose {
        yaw: bev.yaw - theta,
        origin: Point2::new(f.pivot[0] + c * d.x - s * d.y, f.pivot[1] + s * d.x + c * d.y),
    }
}

#[test]
fn perldiff_map_and_object_scores_follow_the_injected_drift() {
    check_world("perldiff");
}

#[test]
fn magicdrive_map_and_object_scores_follow_the_injected_drift() {
    check_world("magicdrive");
}

/// The object consistency against the fixture's recorded object drift (`drift.json`: a car left
/// out of one exact frame, a car drawn where no box is in another; nothing else differs in those
/// frames). Asserted:
/// - every object-drift frame has a lower `r_objects` than every other frame of the world, drifted
///   and gross frames included: the map drift moves the road, not the objects, so only a scorer
///   that compares the objects themselves separates these frames, and one that compared the
///   wrong classes, missed the added car or the removed one, or averaged them away would rank
///   them among the rest and fail;
/// - the exact frames (no error of any kind) have `r_objects` and `r_walkway` of at least 0.8
///   (the boxes and walkways project where the renderer drew them);
/// - objects counted as objects: the frame with a car removed has `objects_missing` >= 1, the
///   one with a car added `objects_extra` >= 1, and every frame without object drift (map
///   drift and gross errors included) counts none of either.
fn check_objects(world: &str, rows: &[ManifestRow]) {
    let truth = drift(world);
    let row_of = |f: &DriftFrame| rows.iter().find(|r| r.sample_token == f.sample_token.to_string()).unwrap();
    let r_objects = |f: &DriftFrame| row_of(f).r_objects.unwrap();
    let (edited, others): (Vec<&DriftFrame>, Vec<&DriftFrame>) =
        truth.frames.iter().partition(|f| f.has_object_drift());
    assert!(edited.iter().any(|f| !f.objects_removed.is_empty()), "{world}: no frame with a car removed");
    assert!(edited.iter().any(|f| !f.objects_added.is_empty()), "{world}: no frame with a car added");
    let mut rest: Vec<f64> = others.iter().map(|f| r_objects(f)).collect();
    rest.sort_by(f64::total_cmp);
    let shown: Vec<String> = edited.iter().map(|f| format!("{:.3}", r_objects(f))).collect();
    eprintln!(
        "{world}: r_objects of the object-drift frames {shown:?}; of the others lowest {:.3}, median {:.3}",
        rest[0],
        rest[rest.len() / 2]
    );
    for f in &edited {
        assert!(
            r_objects(f) < rest[0],
            "{world}: object-drift frame {} (removed {:?}, added {}) has r_objects {:.3}, not below every other frame              (lowest {:.3})",
            f.sample_token,
            f.objects_removed,
            f.objects_added.len(),
            r_objects(f),
            rest[0]
        );
    }
    for f in &truth.frames {
        let row = row_of(f);
        let (missing, extra) = (row.objects_missing.unwrap(), row.objects_extra.unwrap());
        match (f.objects_removed.is_empty(), f.objects_added.is_empty()) {
            (true, true) => assert_eq!(
                (missing, extra),
                (0, 0),
                "{world}: frame {} without object drift counts missing/extra objects",
                f.sample_token
            ),
            (none_removed, none_added) => {
                eprintln!("{world}: object-drift frame {}: {missing} missing, {extra} extra", f.sample_token);
                assert!(none_removed || missing >= 1, "{world}: the removed car of {} is not missing", f.sample_token);
                assert!(none_added || extra >= 1, "{world}: the added car of {} is not extra", f.sample_token);
            }
        }
    }
    for f in truth.frames.iter().filter(|f| f.is_exact()) {
        let row = row_of(f);
        let (o, w) = (row.r_objects.unwrap(), row.r_walkway.unwrap());
        eprintln!("{world}: exact frame {}: r_objects {o:.3}, r_walkway {w:.3}", f.sample_token);
        assert!(o >= 0.8 && w >= 0.8, "{world}: exact frame {}: r_objects {o:.3}, r_walkway {w:.3}", f.sample_token);
    }
}

/// A copy of a world root that a test may damage.
fn copy_root(world: &str) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let src = shared_world().join("worlds").join(world);
    for e in walk(&src) {
        let dst = dir.path().join(e.strip_prefix(&src).unwrap());
        std::fs::create_dir_all(dst.parent().unwrap()).unwrap();
        std::fs::copy(&e, &dst).unwrap();
    }
    dir
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() { out.extend(walk(&p)) } else { out.push(p) }
    }
    out
}

#[test]
fn a_corrupt_image_is_one_error_row_and_exit_code_1() {
    let root = copy_root("perldiff");
    let images: Vec<PathBuf> =
        walk(&root.path().join("samples")).into_iter().filter(|p| p.extension().is_some_and(|e| e == "png")).collect();
    let victim = images.iter().min().unwrap();
    let bytes = std::fs::read(victim).unwrap();
    std::fs::write(victim, &bytes[..bytes.len() / 3]).unwrap();
    let out = tempfile::tempdir().unwrap();
    let o = run(&[
        "--world",
        "perldiff",
        "--world-root",
        root.path().to_str().unwrap(),
        "--model",
        &model(),
        "--out",
        out.path().join("s.parquet").to_str().unwrap(),
        FAST_SEGMENTATION[0],
        FAST_SEGMENTATION[1],
        FAST_SEGMENTATION[2],
        FAST_SEGMENTATION[3],
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", String::from_utf8_lossy(&o.stderr));
    let rows = manifest::read(&out.path().join("s.parquet")).unwrap().rows;
    assert_eq!(rows.len(), drift("perldiff").frames.len());
    let errors: Vec<&ManifestRow> = rows.iter().filter(|r| r.status == "error").collect();
    assert_eq!(errors.len(), 1);
    let e = errors[0].error.as_deref().unwrap();
    assert!(e.contains(victim.file_name().unwrap().to_str().unwrap()) && e.contains("cannot be decoded"), "{e}");
    assert!(errors[0].r.is_none());
    assert!(rows.iter().filter(|r| r.status == "ok").all(|r| r.r.is_some()));
}

#[test]
fn a_killed_run_resumes_to_the_same_manifest() {
    let dir = tempfile::tempdir().unwrap();
    let m = model();
    let full = dir.path().join("full.parquet");
    let fast = FAST_SEGMENTATION;
    let expected = score("magicdrive", &full, &[&["--workers", "1", "--threads", "1"][..], &fast].concat());

    let out = dir.path().join("resumed.parquet");
    let journal = pgcm::pipeline::journal::journal_path(&out);
    let base =
        [
            &[
                "--world",
                "magicdrive",
                "--model",
                &m,
                "--out",
                out.to_str().unwrap(),
                "--workers",
                "1",
                "--threads",
                "1",
            ][..],
            &fast,
        ]
        .concat();
    let mut child = pgcm(&base).spawn().unwrap();
    let start = Instant::now();
    loop {
        let lines = std::fs::read_to_string(&journal).map_or(0, |s| s.lines().count());
        if lines >= 3 {
            break;
        }
        assert!(child.try_wait().unwrap().is_none(), "the run finished before it could be killed");
        assert!(start.elapsed() < Duration::from_mins(2), "no progress");
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    assert!(!out.exists(), "a killed run leaves no manifest behind");
    let o = run(&[&base[..], &["--resume", "--json"]].concat());
    assert_eq!(o.status.code(), Some(0), "{}", String::from_utf8_lossy(&o.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(summary["scored_now"].as_u64().unwrap() < expected.len() as u64, "{summary}");
    assert_same_rows(&manifest::read(&out).unwrap().rows, &expected);
    assert!(!journal.exists());
}

#[test]
fn shards_together_are_the_whole_run() {
    let dir = tempfile::tempdir().unwrap();
    let fast = FAST_SEGMENTATION;
    let whole = score("perldiff", &dir.path().join("all.parquet"), &fast);
    let shards = dir.path().join("shards");
    for k in ["0/3", "1/3", "2/3"] {
        score("perldiff", &shards, &[&["--shard", k][..], &fast].concat());
    }
    let mut parts = manifest::read_all(std::slice::from_ref(&shards)).unwrap().rows;
    assert_eq!(std::fs::read_dir(&shards).unwrap().count(), 3, "one file per shard");
    parts.sort_by_key(|r| r.timestamp);
    let mut whole_sorted = whole.clone();
    whole_sorted.sort_by_key(|r| r.timestamp);
    assert_same_rows(&parts, &whole_sorted);
}

#[test]
fn precomputed_masks_and_custom_layouts_score_the_real_images() {
    // The real images against the renderer's own trainId labels through a custom world layout:
    // only geometry is left, so every frame scores close to 1.
    let dir = tempfile::tempdir().unwrap();
    let root = shared_world().to_str().unwrap();
    let out = dir.path().join("real.parquet");
    let o = run(&[
        "--world",
        "real",
        "--world-root",
        root,
        "--layout",
        "samples/{camera}/{basename}.jpg",
        "--masks",
        "{root}/labels/{camera}/{basename}.png",
        "--split",
        "all",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", String::from_utf8_lossy(&o.stderr));
    let rows = manifest::read(&out).unwrap().rows;
    assert_eq!(rows.len(), 60);
    let rs: Vec<f64> = rows.iter().map(|r| r.r.unwrap()).collect();
    let (worst, mean) = (rs.iter().copied().fold(1.0, f64::min), rs.iter().sum::<f64>() / rs.len() as f64);
    eprintln!("real images vs renderer labels: mean R {mean:.4}, lowest {worst:.4}");
    assert!(mean > 0.95 && worst > 0.8, "mean R {mean:.3}, lowest {worst:.3}");
    // The object consistency reads trainId maps, so it works from label files too, and here
    // checks the projection of the boxes and the walkways against the independent renderer.
    // Walkways match everywhere; boxes lose where scenery the map does not know hides an
    // object (the labels show the building), so a few cameras are far below the mean.
    let mean_of = |f: fn(&ManifestRow) -> Option<f64>| {
        let v: Vec<f64> = rows.iter().filter_map(f).collect();
        (v.iter().sum::<f64>() / v.len() as f64, v.iter().copied().fold(1.0, f64::min))
    };
    let ((objects, _), (walkway, lowest_walkway)) = (mean_of(|r| r.r_objects), mean_of(|r| r.r_walkway));
    eprintln!(
        "real images vs renderer labels: mean r_objects {objects:.4}, r_walkway {walkway:.4} (lowest {lowest_walkway:.4})"
    );
    assert!(objects > 0.9, "mean r_objects {objects:.3}");
    assert!(walkway > 0.95 && lowest_walkway > 0.9, "r_walkway mean {walkway:.3}, lowest {lowest_walkway:.3}");
    let meta = manifest::read(&out).unwrap().metadata;
    assert!(meta["pgcm.score_settings"].contains("labels/{camera}"), "{meta:?}");
    assert!(!meta.contains_key("pgcm.model_sha256"));
}

#[test]
fn usage_errors_stop_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.parquet");
    let m = model();
    for (args, needle) in [
        (vec!["--world", "sora", "--model", &m], "unknown world `sora`"),
        (vec!["--world", "perldiff"], "--model"),
        (vec!["--world", "perldiff", "--model", &m, "--split", "nope"], "no split `nope`"),
        (vec!["--world", "perldiff", "--model", "/no/such.onnx"], "/no/such.onnx"),
    ] {
        let o = run(&[&args[..], &["--out", out.to_str().unwrap()]].concat());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(matches!(o.status.code(), Some(2 | 3)), "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
        assert!(!out.exists());
    }
    let o = Command::new(env!("CARGO_BIN_EXE_pgcm-score"))
        .args([
            "--dataroot",
            "/no/dataset",
            "--world",
            "perldiff",
            "--world-root",
            "/tmp",
            "--masks",
            "nrseg",
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("/no/dataset"));
}

/// The road pixels (trainId 0) of a saved trainId map.
fn road_pixels(path: &Path) -> u64 {
    let ids = image::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).to_luma8();
    assert_eq!(ids.dimensions(), (384, 256), "{}", path.display());
    ids.pixels().filter(|p| p.0[0] == 0).count() as u64
}

#[test]
fn saved_trainids_are_the_maps_each_camera_was_scored_on() {
    let dir = tempfile::tempdir().unwrap();
    let ids = dir.path().join("ids");
    let extra = [
        &["--limit", "2", "--reference-mode", "real", "--save-trainids", ids.to_str().unwrap()][..],
        &FAST_SEGMENTATION,
    ]
    .concat();
    let rows = score("perldiff", &dir.path().join("s.parquet"), &extra);
    assert_eq!(rows.len(), 2);
    for row in &rows {
        for cam in &row.cameras {
            let stem = Path::new(&cam.image).file_stem().unwrap().to_str().unwrap().to_owned();
            let channel = Path::new(&cam.image).parent().unwrap().file_name().unwrap().to_str().unwrap().to_owned();
            // The synthetic image's map is M_s, the real one's the reference (trainId 0 = road).
            let synthetic = ids.join("perldiff").join(&channel).join(format!("{stem}.png"));
            let real = ids.join("real").join(&channel).join(format!("{stem}.png"));
            assert_eq!(road_pixels(&synthetic), cam.segmented_pixels, "{}", synthetic.display());
            assert_eq!(road_pixels(&real), cam.reference_pixels, "{}", real.display());
        }
    }
    // Without a model there is nothing to save.
    let o = run(&[
        "--world",
        "perldiff",
        "--masks",
        "x/{camera}/{basename}.png",
        "--save-trainids",
        "ids",
        "--out",
        "x.parquet",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", String::from_utf8_lossy(&o.stderr));
}
