//! `--pv`, `--stream` and both, for every task, on the fixture world with the tiny model and
//! a PGCM manifest: each run exits 0 and logs the terms its flags switch on (a supervised `--pv`
//! run once panicked in libtorch on the absent target frames).

mod common;

use common::{dataroot, nrseg_train, read_jsonl, write_manifest};
use serde_json::Value;

/// The flag sets every task runs with.
const FLAGS: [&[&str]; 3] =
    [&["--pv"], &["--stream", "--random-epochs", "0"], &["--stream", "--pv", "--random-epochs", "0"]];

/// Runs `task` with each of [`FLAGS`] for 2 iterations; returns each run's summary and log.
fn runs(task: &[&str], manifest_scenes: &[&str]) -> Vec<(Vec<&'static str>, Value, Vec<Value>)> {
    let dir = tempfile::tempdir().unwrap();
    let manifest = dir.path().join("perldiff.parquet");
    write_manifest("perldiff", manifest_scenes, &manifest);
    let root = dataroot();
    FLAGS
        .iter()
        .enumerate()
        .map(|(i, flags)| {
            let out = dir.path().join(format!("run{i}"));
            let mut args = vec!["train", "--version", nrseg_fixtures::VERSION, "--dataroot", &root];
            args.extend(["--encoder", "tiny", "--image-size", "64x192", "--workers", "1", "--quiet", "--json"]);
            args.extend(["--iterations", "2", "--batch", "2", "--target-batch", "1", "--seed", "1"]);
            args.extend(["--manifest", manifest.to_str().unwrap(), "--out", out.to_str().unwrap()]);
            args.extend(task);
            args.extend(flags.iter());
            let o = nrseg_train(&args);
            let stderr = String::from_utf8_lossy(&o.stderr);
            assert_eq!(o.status.code(), Some(0), "nrseg-train {args:?}:\n{stderr}");
            assert!(!stderr.contains("panicked"), "{stderr}");
            let summary: Value = serde_json::from_slice(&o.stdout).unwrap();
            (flags.to_vec(), summary, read_jsonl(&out.join("train.jsonl")))
        })
        .collect()
}

/// Each run logged 2 iterations with the perspective and temporal terms its flags ask for.
fn check_terms(runs: &[(Vec<&str>, Value, Vec<Value>)], target: bool) {
    for (flags, summary, log) in runs {
        assert_eq!(summary["end_iteration"], 2, "{flags:?}");
        assert_eq!(log.len(), 2, "{flags:?}");
        for line in log {
            assert_eq!(!line["pv"].is_null(), flags.contains(&"--pv"), "{flags:?}: {line}");
            assert_eq!(!line["temporal"].is_null(), flags.contains(&"--stream"), "{flags:?}: {line}");
            assert_eq!(!line["temporal_target"].is_null(), target && flags.contains(&"--stream"), "{flags:?}");
            assert_eq!(!line["pl"].is_null(), target, "{flags:?}: {line}");
            assert!(line["pv_target"].is_null(), "no masks, no target perspective labels: {line}");
        }
    }
}

#[test]
fn supervised_runs_with_pv_stream_and_both() {
    // The paper's protocol keeps the val scenes' synthetic frames (the evaluation split is val).
    let r = runs(&["--task", "supervised", "--protocol", "paper"], &["scene-9002", "scene-9004"]);
    check_terms(&r, false);
    let s = &r[0].1;
    assert_eq!(s["synthetic_frames_from_eval_scenes"], 20);
    assert_eq!(s["leaked_scenes"], serde_json::json!(["scene-9002", "scene-9004"]));
    let sets = s["sets"].as_array().unwrap();
    assert_eq!(sets[1]["name"], "perldiff");
    assert_eq!(sets[1]["frames"], 20);
    assert_eq!(sets[1]["streams"], 2, "one run per rendered scene");
}

#[test]
fn uda_runs_with_pv_stream_and_both() {
    let r = runs(&["--task", "uda", "--source", "boston", "--target", "singapore"], &["scene-9004"]);
    check_terms(&r, true);
    assert_eq!(r[0].1["synthetic_frames_from_eval_scenes"], 0);
}

#[test]
fn ssl_runs_with_pv_stream_and_both() {
    let r = runs(&["--task", "ssl", "--labelled", "1/2", "--protocol", "paper"], &["scene-9004"]);
    check_terms(&r, true);
}

#[test]
fn uda_with_mask_labels_supervises_the_perspective_of_synthetic_and_target_frames() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = dir.path().join("perldiff.parquet");
    write_manifest("perldiff", &["scene-9004"], &manifest);
    // A `pgcm-score --save-trainids` directory: the fixture's trainId maps of the real images
    // stand in for both sets.
    let labels = nrseg_fixtures::shared_world().join(nrseg_fixtures::LABELS_DIR);
    let ids = dir.path().join("ids");
    std::fs::create_dir(&ids).unwrap();
    for set in ["real", "perldiff"] {
        std::os::unix::fs::symlink(&labels, ids.join(set)).unwrap();
    }
    let template = format!("{}/{{set}}/{{camera}}/{{basename}}.png", ids.display());
    let root = dataroot();
    let out = dir.path().join("run");
    let base = |template: &str, out: &std::path::Path| -> Vec<String> {
        let mut args: Vec<String> = ["train", "--version", nrseg_fixtures::VERSION, "--dataroot", &root]
            .iter()
            .map(|s| (*s).to_owned())
            .collect();
        for a in ["--encoder", "tiny", "--image-size", "64x192", "--workers", "1", "--quiet", "--json"] {
            args.push(a.to_owned());
        }
        for a in ["--iterations", "2", "--batch", "2", "--target-batch", "1", "--seed", "1", "--task", "uda"] {
            args.push(a.to_owned());
        }
        for a in ["--source", "boston", "--target", "singapore", "--pv", "--pv-labels", "masks", "--pv-masks", template]
        {
            args.push(a.to_owned());
        }
        args.extend([
            "--manifest".to_owned(),
            manifest.display().to_string(),
            "--out".to_owned(),
            out.display().to_string(),
        ]);
        args
    };
    let args = base(&template, &out);
    let o = nrseg_train(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(o.status.code(), Some(0), "{}", String::from_utf8_lossy(&o.stderr));
    let log = read_jsonl(&out.join("train.jsonl"));
    assert_eq!(log.len(), 2);
    for line in &log {
        assert!(!line["pv"].is_null() && !line["pv_target"].is_null(), "both passes have perspective labels: {line}");
    }
    // A template that finds no map fails, naming the file.
    let nowhere = format!("{}/none/{{camera}}/{{basename}}.png", dir.path().display());
    let args = base(&nowhere, &dir.path().join("run2"));
    let o = nrseg_train(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_ne!(o.status.code(), Some(0));
    assert!(stderr.contains("/none/") && stderr.contains("--save-trainids"), "{stderr}");
    // --pv-labels masks without --pv-masks is a usage error.
    let mut args = base(&template, &dir.path().join("run3"));
    let at = args.iter().position(|a| a == "--pv-masks").unwrap();
    args.drain(at..at + 2);
    let o = nrseg_train(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(o.status.code(), Some(2), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn realign_trains_on_moved_labels_scored_by_r_aligned_cv_and_refuses_a_manifest_without_drift() {
    let dir = tempfile::tempdir().unwrap();
    let plain = dir.path().join("plain.parquet");
    write_manifest("perldiff", &["scene-9004"], &plain);
    // Every other row gets a drift estimate whose r_aligned_cv is 0.97 (its biased r_aligned
    // 0.99 is not the weight).
    let m = nrseg_schemas::manifest::read(&plain).unwrap();
    let mut rows = m.rows.clone();
    for row in rows.iter_mut().step_by(2) {
        row.drift = Some(nrseg_schemas::manifest::Drift {
            x_m: 0.75,
            y_m: -0.5,
            yaw_deg: 1.5,
            r_aligned: Some(0.99),
            confidence: 0.4,
            r_aligned_cv: Some(0.97),
            ..nrseg_schemas::manifest::Drift::default()
        });
    }
    let drifted = dir.path().join("drifted.parquet");
    nrseg_schemas::manifest::write(&drifted, &rows, &m.metadata).unwrap();
    let root = dataroot();
    let run = |manifest: &std::path::Path, out: &str| {
        let out = dir.path().join(out);
        let mut args = vec!["train", "--version", nrseg_fixtures::VERSION, "--dataroot", &root];
        args.extend(["--encoder", "tiny", "--image-size", "64x192", "--workers", "1", "--quiet", "--json"]);
        args.extend(["--iterations", "6", "--batch", "2", "--target-batch", "1", "--seed", "5"]);
        args.extend(["--task", "uda", "--source", "boston", "--target", "singapore", "--pv", "--realign"]);
        args.extend(["--manifest", manifest.to_str().unwrap(), "--out", out.to_str().unwrap()]);
        (nrseg_train(&args), out)
    };
    let (o, out) = run(&drifted, "run");
    assert_eq!(o.status.code(), Some(0), "{}", String::from_utf8_lossy(&o.stderr));
    let summary: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(summary["synthetic_realigned"], rows.len().div_ceil(2));
    let moved: std::collections::HashSet<&str> =
        rows.iter().filter(|r| r.drift.is_some()).map(|r| r.sample_token.as_str()).collect();
    let mut synthetic_seen = 0;
    for line in read_jsonl(&out.join("train.jsonl")) {
        for f in line["source"].as_array().unwrap().iter().filter(|f| !f["world"].is_null()) {
            let sample = f["sample"].as_str().unwrap();
            let expected = if moved.contains(sample) {
                0.97
            } else {
                rows.iter().find(|r| r.sample_token == sample).unwrap().r.unwrap()
            };
            assert!((f["r"].as_f64().unwrap() - expected).abs() < 1e-9, "{f}: expected R {expected}");
            synthetic_seen += 1;
        }
    }
    assert!(synthetic_seen > 0, "no synthetic frame in 6 batches of 2");
    let (o, _) = run(&plain, "refused");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_ne!(o.status.code(), Some(0));
    assert!(stderr.contains("plain.parquet") && stderr.contains("pgcm-score --drift"), "{stderr}");
}
