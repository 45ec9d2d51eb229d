//! Scores a data team can trust on real images (issue 25), on the fixture world with the
//! fixture segmenter: `r_real` from a real-image cache built once and reused by every world,
//! refused for another model; `r_rel` ranking drifted frames as R does; the real images scored
//! as a world; the leave-one-camera-out aligned score unbiased on frames without drift; and the
//! per-axis drift intervals on frames drifted along the road only.

use std::path::Path;
use std::process::{Command, Output};

mod common;

use nrseg_fixtures::{ALONG_ROAD_ROOT, VERSION, segmenter_model, shared_world};
use nrseg_schemas::drift::{DriftFrame, GrossError};
use nrseg_schemas::manifest::{self, ManifestRow};
use pgcm::geometry::camera::ImageTransform;
use pgcm::reference::{Reference, ReferenceSettings};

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

fn ranks(v: &[f64]) -> Vec<f64> {
    let mut idx: Vec<usize> = (0..v.len()).collect();
    idx.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut r = vec![0.0; v.len()];
    let mut i = 0;
    while i < idx.len() {
        let mut j = i;
        while j + 1 < idx.len() && v[idx[j + 1]] == v[idx[i]] {
            j += 1;
        }
        for k in i..=j {
            r[idx[k]] = (i + j) as f64 / 2.0;
        }
        i = j + 1;
    }
    r
}

fn spearman(a: &[f64], b: &[f64]) -> f64 {
    let (ra, rb) = (ranks(a), ranks(b));
    let (ma, mb) = (mean(ra.iter().copied()), mean(rb.iter().copied()));
    let cov: f64 = ra.iter().zip(&rb).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let var = |v: &[f64], m: f64| v.iter().map(|x| (x - m).powi(2)).sum::<f64>();
    cov / (var(&ra, ma) * var(&rb, mb)).sqrt()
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
        assert!(a.cameras[0].image.ends_with(".jpg") && a.cameras[0].image.contains("/samples/CAM_FRONT/"));
    }
    let o = Command::new(env!("CARGO_BIN_EXE_pgcm-score"))
        .args(["summary", s(&dir.path().join("p.parquet")), s(&dir.path().join("real.parquet"))])
        .output()
        .unwrap();
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(table.lines().next().unwrap().contains("mean R  r_real   r_rel"), "{table}");
    assert!(table.lines().any(|l| l.starts_with("real ") && l.contains(" 1.000 ")), "{table}");
}
