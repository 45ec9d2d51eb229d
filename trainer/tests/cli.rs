//! `nrseg-train label-stats` end to end on a directory of `.npy` label rasters.

use std::process::{Command, Output};

use tch::{Kind, Tensor};

fn nrseg_train(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_nrseg-train")).args(args).env_remove("LD_LIBRARY_PATH").output().unwrap()
}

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
