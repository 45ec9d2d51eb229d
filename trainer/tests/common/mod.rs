//! Helpers shared by the integration tests.

// Each test binary uses its own subset of the helpers.
#![allow(dead_code)]

use tch::{Kind, Tensor};

/// An f64 tensor of `shape` from `values`.
pub fn t(values: &[f64], shape: &[i64]) -> Tensor {
    Tensor::from_slice(values).view(shape)
}

/// The values of a tensor, flattened, as f64.
pub fn values(t: &Tensor) -> Vec<f64> {
    Vec::<f64>::try_from(&t.to_kind(Kind::Double).flatten(0, -1)).unwrap()
}

/// Asserts `|actual - expected| <= tol` elementwise.
pub fn assert_close(actual: &[f64], expected: &[f64], tol: f64) {
    assert_eq!(actual.len(), expected.len(), "{actual:?} vs {expected:?}");
    for (i, (a, e)) in actual.iter().zip(expected).enumerate() {
        assert!((a - e).abs() <= tol, "element {i}: {a} vs {e} (all: {actual:?} vs {expected:?})");
    }
}

/// Checks the autograd gradient of the scalar `f` at the f64 tensor `x` against central
/// finite differences with step 1e-6.
pub fn check_gradient(x: &Tensor, f: impl Fn(&Tensor) -> Tensor) {
    let shape = x.size();
    let leaf = x.detach().copy().set_requires_grad(true);
    f(&leaf).backward();
    let analytic = values(&leaf.grad());
    let base = values(x);
    let h = 1e-6;
    let at = |v: &[f64]| f(&Tensor::from_slice(v).view(shape.as_slice())).double_value(&[]);
    for i in 0..base.len() {
        let (mut plus, mut minus) = (base.clone(), base.clone());
        plus[i] += h;
        minus[i] -= h;
        let numeric = (at(&plus) - at(&minus)) / (2.0 * h);
        assert!(
            (analytic[i] - numeric).abs() <= 1e-6 * (1.0 + numeric.abs()),
            "d/dx[{i}]: autograd {} vs finite difference {numeric}",
            analytic[i]
        );
    }
}

/// Runs the `nrseg-train` binary.
pub fn nrseg_train(args: &[&str]) -> std::process::Output {
    nrseg_train_in(std::path::Path::new("."), args)
}

/// Runs the `nrseg-train` binary in the working directory `dir`.
pub fn nrseg_train_in(dir: &std::path::Path, args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_nrseg-train"))
        .args(args)
        .current_dir(dir)
        .env_remove("LD_LIBRARY_PATH")
        .env("RUST_LOG", "warn")
        // nextest runs two tests at once on CI's two cores: one libtorch thread each. More
        // threads than cores left OpenMP spinning and made every run about 2.6 times slower.
        .env("NRSEG_THREADS", "1")
        .output()
        .unwrap()
}

/// Runs `nrseg-train` and panics with its stderr unless it succeeds.
pub fn nrseg_train_ok(args: &[&str]) -> std::process::Output {
    let out = nrseg_train(args);
    assert!(out.status.success(), "nrseg-train {args:?} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    out
}

/// Runs `scripts/<script>` with the project's `.venv` Python and `args`; panics with its stderr
/// unless it succeeds.
pub fn run_project_script(script: &str, args: &[&str]) {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let python = root.join(".venv/bin/python");
    assert!(python.is_file(), "{} is missing: run `just setup`", python.display());
    let out = std::process::Command::new(&python).arg(root.join("scripts").join(script)).args(args).output().unwrap();
    assert!(out.status.success(), "{script} failed:\n{}", String::from_utf8_lossy(&out.stderr));
}

/// The JSON objects of a JSON-lines file.
pub fn read_jsonl(path: &std::path::Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

/// The fixture world's dataroot as a string.
pub fn dataroot() -> String {
    nrseg_fixtures::shared_world().display().to_string()
}

/// Writes a PGCM manifest for the fixture world `world` (a `worlds/<world>` root) covering the
/// samples of `scenes`, as `pgcm-score` would, with `pgcm.world` metadata from
/// `pgcm::world::World::new`. Instead of scoring, each frame's `R` comes from its recorded drift:
/// `max(0.2, 1 - 0.1 |shift| - 0.05 |rotation|)`, 0.3 for a gross error. Returns each sample's
/// token and `R`.
pub fn write_manifest(world: &str, scenes: &[&str], out: &std::path::Path) -> std::collections::HashMap<String, f64> {
    use nrseg_schemas::drift::{DriftFile, GrossError};
    use nrseg_schemas::manifest::{CameraScore, ManifestRow};
    use nrseg_schemas::nuscenes::CAMERAS;
    use nrseg_schemas::nuscenes::index::{NuScenesIndex, file_stem};

    let dataroot = nrseg_fixtures::shared_world();
    let index = NuScenesIndex::load(dataroot, nrseg_fixtures::VERSION).unwrap();
    let root = pgcm::world::World::default_root(dataroot, world, "");
    let w = pgcm::world::World::new(world, "", root.clone(), None, None).unwrap();
    let drift: DriftFile = serde_json::from_str(&std::fs::read_to_string(root.join("drift.json")).unwrap()).unwrap();
    let (mut rows, mut scores) = (Vec::new(), std::collections::HashMap::new());
    for name in scenes {
        let scene = index.scene_by_name(name).unwrap();
        for sample in index.scene_samples(scene) {
            let d = drift.frames.iter().find(|f| f.sample_token == sample.token).unwrap();
            let r = if d.gross_error == GrossError::None {
                (1.0 - 0.1 * d.shift_norm() - 0.05 * d.rotation_deg.abs()).max(0.2)
            } else {
                0.3
            };
            let cameras = CAMERAS
                .iter()
                .map(|ch| {
                    let sd = index.key_frame(sample.token, ch).unwrap();
                    CameraScore {
                        sample_data_token: sd.token.to_string(),
                        image: w.image_path(ch, file_stem(&sd.filename)).display().to_string(),
                        iou: Some(r),
                        ..CameraScore::default()
                    }
                })
                .collect();
            rows.push(ManifestRow {
                world: world.to_owned(),
                variant: String::new(),
                sample_token: sample.token.to_string(),
                scene_token: scene.token.to_string(),
                scene_name: scene.name.clone(),
                location: index.location(scene).unwrap().to_owned(),
                timestamp: sample.timestamp,
                cameras,
                r: Some(r),
                cameras_scored: 6,
                status: "ok".to_owned(),
                error: None,
                ..ManifestRow::default()
            });
            scores.insert(sample.token.to_string(), r);
        }
    }
    let metadata = [("pgcm.world".to_owned(), serde_json::to_string(&w).unwrap())].into_iter().collect();
    nrseg_schemas::manifest::write(out, &rows, &metadata).unwrap();
    scores
}

/// A dataset over the fixture world's real frames at 128 x 352 (evaluation view, default
/// views) with cameras placed by `camera_pose`; no perspective labels, no depth targets.
pub fn fixture_dataset(camera_pose: nrseg::data::sample::CameraPose) -> nrseg::data::Dataset {
    use pgcm::reference::{Reference, ReferenceSettings};
    nrseg::data::Dataset {
        reference: Reference::open(
            nrseg_fixtures::shared_world(),
            nrseg_fixtures::VERSION,
            ReferenceSettings::default(),
        )
        .unwrap(),
        synthetic: nrseg::data::manifest::SyntheticSet::default(),
        input_size: (352, 128),
        pv_stride: None,
        pv_masks: None,
        pv_labels: nrseg::data::perspective::PvLabelSource::default(),
        views: nrseg::data::views::Views::default(),
        camera_pose,
        depth: None,
    }
}

/// A labelled real frame of `sample` in the evaluation view.
pub fn eval_plan(sample: nrseg_schemas::Token) -> nrseg::data::FramePlan {
    nrseg::data::FramePlan {
        sample,
        images: nrseg::data::ImageChoice::Real,
        labelled: true,
        augment: nrseg::data::Augment::Eval,
        teacher_view: false,
        previous: None,
    }
}
