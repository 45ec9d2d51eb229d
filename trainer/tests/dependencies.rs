//! The trainer builds only the part of `pgcm` it uses (geometry, BEV labels, reference masks,
//! world adapters, manifest filtering): `pgcm`'s ONNX Runtime, segmentation preprocessing and
//! report layers sit behind features the trainer does not enable (`docs/architecture.md`).

use std::process::Command;

#[test]
fn the_trainer_does_not_build_the_scorers_runtime_or_report() {
    let out = Command::new(env!("CARGO"))
        .args(["tree", "-p", "nrseg", "--edges", "normal", "--prefix", "none"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let tree = String::from_utf8_lossy(&out.stdout);
    assert!(tree.lines().any(|l| l.starts_with("pgcm v")), "the trainer uses pgcm:\n{tree}");
    assert!(tree.lines().any(|l| l.starts_with("tch v")), "the tree is the trainer's:\n{tree}");
    for heavy in ["ort v", "ort-sys v", "plotters v", "jpeg-encoder v", "fast_image_resize v", "ndarray v0.17"] {
        assert!(!tree.lines().any(|l| l.starts_with(heavy)), "`{heavy}` is in the trainer's tree:\n{tree}");
    }
}
