//! Helpers of the report tests: score fixture worlds with the real binary, build reports, read
//! `report.json`.

#![allow(dead_code)] // each test binary uses its own subset

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use nrseg_fixtures::{VERSION, segmenter_model, shared_world};

/// `pgcm-score` with the fixture dataroot.
pub fn pgcm(args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_pgcm-score"));
    c.args(args);
    c
}

fn dataset() -> [String; 4] {
    ["--dataroot".into(), shared_world().display().to_string(), "--version".into(), VERSION.into()]
}

/// Scores `world` of the fixture world into `dir/<world>.parquet` with the fixture segmenter.
pub fn score(world: &str, dir: &Path) -> PathBuf {
    let out = dir.join(format!("{world}.parquet"));
    let model = segmenter_model().display().to_string();
    // The fixture segmenter at the scoring size: the reports are about manifests, not M_s.
    let o = pgcm(&["--world", world, "--model", &model, "--out", out.to_str().unwrap(), "--quiet"])
        .args(["--preprocess", "direct", "--input-size", "384x256"])
        .args(dataset())
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", String::from_utf8_lossy(&o.stderr));
    out
}

/// Runs `pgcm-score report` on `manifests` into `out`.
pub fn report(manifests: &[PathBuf], out: &Path, extra: &[&str]) -> Output {
    let mut c = pgcm(&["report"]);
    c.args(manifests).args(dataset()).args(["--out", out.to_str().unwrap()]).args(extra);
    c.output().unwrap()
}

/// Runs the report and checks that it succeeded.
pub fn report_ok(manifests: &[PathBuf], out: &Path, extra: &[&str]) -> serde_json::Value {
    let o = report(manifests, out, extra);
    assert_eq!(o.status.code(), Some(0), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap()
}
