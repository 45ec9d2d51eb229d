//! The native ONNX Runtime is found and runs a model; without it the CLI explains how to
//! install it instead of panicking.

use std::path::Path;
use std::process::Command;

use ndarray::Array1;
use ort::session::Session;
use ort::value::Tensor;

#[test]
fn onnx_runtime_runs_the_add_one_model() {
    let rt = pgcm::runtime::load(None).expect("ONNX Runtime (run `just setup`)");
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/add_one.onnx");
    let mut session = Session::builder(&rt.env).unwrap().commit_from_file(&model).unwrap();
    let x = Tensor::from_array(Array1::from(vec![1.0_f32, -2.5, 40.0])).unwrap();
    let outputs = session.run(ort::inputs!["x" => x]).unwrap();
    let y = outputs["y"].try_extract_array::<f32>().unwrap();
    assert_eq!(y.iter().copied().collect::<Vec<_>>(), vec![2.0, -1.5, 41.0]);
}

/// Scoring flags that get as far as loading ONNX Runtime (it is loaded before anything else).
const SCORE_ARGS: [&str; 8] =
    ["--dataroot", "/nonexistent", "--world", "perldiff", "--model", "m.onnx", "--out", "o.parquet"];

#[test]
fn missing_runtime_prints_the_install_hint_and_exits_3() {
    // A copy of the binary outside the checkout, run from an empty directory, with no
    // ORT_DYLIB_PATH and no active venv, has nowhere to find ONNX Runtime.
    let dir = tempfile::tempdir().unwrap();
    let exe = dir.path().join("pgcm-score");
    std::fs::copy(env!("CARGO_BIN_EXE_pgcm-score"), &exe).unwrap();
    let out = Command::new(&exe)
        .args(SCORE_ARGS)
        .current_dir(dir.path())
        .env_remove("ORT_DYLIB_PATH")
        .env_remove("VIRTUAL_ENV")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(3), "stderr: {stderr}");
    assert!(stderr.contains("just setup"), "stderr: {stderr}");
    assert!(stderr.contains("onnxruntime==1.31.1"), "stderr: {stderr}");
    assert!(!stderr.contains("panicked"), "stderr: {stderr}");
}

#[test]
fn an_explicit_library_that_does_not_load_is_reported_not_replaced() {
    let out = Command::new(env!("CARGO_BIN_EXE_pgcm-score"))
        .args(["--ort-lib", "/nonexistent/libonnxruntime.so"])
        .args(SCORE_ARGS)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(3), "stderr: {stderr}");
    assert!(stderr.contains("/nonexistent/libonnxruntime.so"), "stderr: {stderr}");
}

#[test]
fn the_scorer_does_not_depend_on_libtorch() {
    let out = Command::new(env!("CARGO"))
        .args(["tree", "-p", "pgcm", "--edges", "normal,build", "--prefix", "none"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let tree = String::from_utf8_lossy(&out.stdout);
    assert!(tree.contains("ort v2.0.0-rc.15"), "{tree}");
    assert!(!tree.contains("torch-sys") && !tree.contains("tch v"), "{tree}");
}
