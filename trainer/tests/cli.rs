//! `nrseg-train label-stats` end to end: on a directory of `.npy` label rasters, and on the
//! fixture world's dataroot against the rasters nuscenes-devkit's own `get_map_mask` makes.

use std::path::Path;

use tch::{Kind, Tensor};

mod common;
use common::{dataroot, nrseg_train, nrseg_train_ok, run_project_script};

/// A 6-class 200 x 200 raster: drivable on rows 0..100, walkway on rows 150..200, a divider
/// on rows 40..42 (inside drivable), nothing else.
fn raster() -> Tensor {
    let grid = Tensor::zeros([6, 200, 200], (Kind::Uint8, tch::Device::Cpu));
    let _ = grid.get(0).narrow(0, 0, 100).fill_(1_i64);
    let _ = grid.get(2).narrow(0, 150, 50).fill_(1_i64);
    let _ = grid.get(5).narrow(0, 40, 2).fill_(1_i64);
    grid
}

#[test]
fn label_stats_reads_npy_rasters_and_writes_text_and_json() {
    let dir = tempfile::tempdir().unwrap();
    for token in ["0a1b", "9f8e"] {
        raster().write_npy(dir.path().join(format!("{token}.npy"))).unwrap();
    }
    let json = dir.path().join("report.json");
    let out = nrseg_train(&["label-stats", "--labels", dir.path().to_str().unwrap(), "--json", json.to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("2 samples, 80000 cells"), "{stdout}");
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    // Per sample: drivable 100 x 200, walkway 50 x 200, divider 2 x 200, all inside drivable.
    assert_eq!(report["class_cells"], serde_json::json!([40000, 0, 20000, 0, 0, 800]));
    assert_eq!(report["cooccurrence"][0][5], 800);
    let pairs = report["pairs"].as_array().unwrap();
    let pair = |a: &str, b: &str| pairs.iter().find(|p| p["classes"] == serde_json::json!([a, b])).unwrap().clone();
    assert_eq!(pair("drivable", "walkway")["exclusive"], true);
    assert_eq!(pair("drivable", "divider")["exclusive"], false);
    assert_eq!(pair("drivable", "divider")["overlap_fraction"], 1.0);
}

#[test]
fn label_stats_needs_exactly_one_source_and_names_a_missing_one() {
    let out = nrseg_train(&["label-stats"]);
    assert!(!out.status.success());
    let out = nrseg_train(&["label-stats", "--dataroot", "/data/nuscenes"]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("/data/nuscenes/v1.0-trainval") && stderr.contains("does not exist"), "{stderr}");
    let dir = tempfile::tempdir().unwrap();
    let out = nrseg_train(&["label-stats", "--labels", dir.path().to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no .npy label rasters"));
}

/// The JSON report of `label-stats` with `args`.
fn label_stats_json(args: &[&str], json: &Path) -> serde_json::Value {
    let mut all = vec!["label-stats"];
    all.extend_from_slice(args);
    all.extend_from_slice(&["--json", json.to_str().unwrap()]);
    nrseg_train_ok(&all);
    serde_json::from_slice(&std::fs::read(json).unwrap()).unwrap()
}

/// Every number of a JSON value, nested arrays flattened in order.
fn numbers(v: &serde_json::Value) -> Vec<f64> {
    match v.as_array() {
        Some(items) => items.iter().flat_map(numbers).collect(),
        None => vec![v.as_f64().unwrap()],
    }
}

#[test]
fn label_stats_of_a_dataroot_are_the_statistics_of_the_devkits_own_labels() {
    let dir = tempfile::tempdir().unwrap();
    let world = dataroot();
    let devkit = dir.path().join("devkit");
    std::fs::create_dir(&devkit).unwrap();
    let args = ["--dataroot", &world, "--version", "v1.0-mini", "--out", devkit.to_str().unwrap()];
    run_project_script("devkit_bev_labels.py", &args);

    let expected = label_stats_json(&["--labels", devkit.to_str().unwrap()], &dir.path().join("devkit.json"));
    let ours = label_stats_json(&["--dataroot", &world, "--version", "v1.0-mini"], &dir.path().join("ours.json"));
    assert_eq!(ours["samples"], 60);
    assert_eq!(ours["samples"], expected["samples"]);
    // The same cells, up to the few divider cells where pgcm's line drawing and OpenCV's differ
    // (scorer/tests/devkit_labels.rs bounds the per-sample IoU): within 0.5 % of each count.
    for key in ["class_cells", "cooccurrence"] {
        let (got, want) = (numbers(&ours[key]), numbers(&expected[key]));
        assert_eq!(got.len(), want.len(), "{key}");
        for (a, e) in got.iter().zip(want) {
            assert!((a - e).abs() <= 0.005 * e, "{key}: {a} cells, the devkit's labels {e}");
        }
    }
    let verdicts = |r: &serde_json::Value| {
        r["pairs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| (p["classes"].clone(), p["exclusive"].clone()))
            .collect::<Vec<_>>()
    };
    assert_eq!(verdicts(&ours), verdicts(&expected));
    let groups = |r: &serde_json::Value| {
        r["exclusive_groups"].as_array().unwrap().iter().map(|g| g["classes"].clone()).collect::<Vec<_>>()
    };
    assert_eq!(groups(&ours), groups(&expected));

    // The devkit fills a polygon with its boundary cells, so a road and the walkway beside it
    // share a row of cells; the centre rule gives a cell to one side only.
    let pair = |r: &serde_json::Value, a: &str, b: &str| {
        r["pairs"].as_array().unwrap().iter().find(|p| p["classes"] == serde_json::json!([a, b])).unwrap().clone()
    };
    assert_eq!(pair(&ours, "drivable", "walkway")["exclusive"], false);
    let centre = label_stats_json(
        &["--dataroot", &world, "--version", "v1.0-mini", "--raster", "centre"],
        &dir.path().join("centre.json"),
    );
    assert_eq!(pair(&centre, "drivable", "walkway")["overlap_fraction"], 0.0);
}
