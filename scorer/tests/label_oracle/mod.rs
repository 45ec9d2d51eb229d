//! Runs one of the Python label oracles (`scripts/devkit_bev_labels.py`,
//! `scripts/release_bev_labels.py`) over the fixture world and reads back the labels it wrote.

use std::path::{Path, PathBuf};
use std::process::Command;

use nrseg_fixtures::{VERSION, shared_world};
use pgcm::bev::{BevGrid, BevLabels};

/// The checkout's root.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// `scripts/<script>` with `extra` arguments, writing into `dir`: the labels of every sample,
/// as `(token, labels)` in table order.
pub fn labels(script: &str, dir: &Path, extra: &[&str]) -> Vec<(String, BevLabels)> {
    let python = repo_root().join(".venv/bin/python");
    assert!(python.is_file(), "{} is missing: run `just setup-test`", python.display());
    let out = Command::new(&python)
        .arg(repo_root().join("scripts").join(script))
        .arg("--dataroot")
        .arg(shared_world())
        .args(["--version", VERSION, "--out"])
        .arg(dir)
        .args(extra)
        .output()
        .unwrap();
    assert!(out.status.success(), "{script} failed ({}):\n{}", out.status, String::from_utf8_lossy(&out.stderr));
    let tokens: Vec<String> =
        serde_json::from_str(&std::fs::read_to_string(dir.join("samples.json")).unwrap()).unwrap();
    assert_eq!(tokens.len(), 60, "the fixture world has 60 samples");
    tokens
        .into_iter()
        .map(|t| {
            let labels = pgcm::bev::precomputed::read_npy(&dir.join(format!("{t}.npy")), BevGrid::default()).unwrap();
            (t, labels)
        })
        .collect()
}
