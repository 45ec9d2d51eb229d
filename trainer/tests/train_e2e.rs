//! `nrseg-train` end to end on the fixture world, on CPU with the tiny model: supervised learning
//! (the loss falls, mIoU on the training scenes rises above the untrained model's), UDA with a
//! PGCM manifest (synthetic frames with their `R` in the logs, the teacher moves away from the
//! student), exact resume, and the leakage guard.

mod common;

use std::collections::HashMap;
use std::path::Path;

use common::{dataroot, nrseg_train, nrseg_train_ok, read_jsonl, write_manifest};
use serde_json::Value;
use tch::Tensor;

/// The tiny network at a small input; everything a test run has in common.
fn base_args<'a>(out: &'a str, task: &[&'a str]) -> Vec<String> {
    let mut args: Vec<String> =
        ["train", "--version", nrseg_fixtures::VERSION, "--dataroot"].iter().map(|s| (*s).to_owned()).collect();
    args.push(dataroot());
    args.extend(
        ["--encoder", "tiny", "--image-size", "64x192", "--workers", "2", "--quiet", "--json", "--out"]
            .iter()
            .map(|s| (*s).to_owned()),
    );
    args.push(out.to_owned());
    args.extend(task.iter().map(|s| (*s).to_owned()));
    args
}

fn train(args: &[String]) -> Value {
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    serde_json::from_slice(&nrseg_train_ok(&refs).stdout).expect("--json prints the summary")
}

fn eval(checkpoint: &Path, split: &str, out: &Path) -> Value {
    nrseg_train_ok(&[
        "eval",
        "--checkpoint",
        &checkpoint.display().to_string(),
        "--split",
        split,
        "--workers",
        "2",
        "--json",
        &out.display().to_string(),
    ]);
    serde_json::from_str(&std::fs::read_to_string(out).unwrap()).unwrap()
}

fn dice_losses(run: &Path) -> Vec<f64> {
    read_jsonl(&run.join("train.jsonl")).iter().map(|l| l["dice"].as_f64().unwrap()).collect()
}

fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len() as f64
}

/// The checkpoint's tensors by name.
fn tensors(safetensors: &Path) -> HashMap<String, Tensor> {
    Tensor::read_safetensors(safetensors).unwrap().into_iter().collect()
}

#[test]
fn supervised_training_lowers_the_loss_and_raises_miou_above_an_untrained_model() {
    let dir = tempfile::tempdir().unwrap();
    let trained = dir.path().join("trained");
    let untrained = dir.path().join("untrained");
    let task = [
        "--task",
        "supervised",
        "--iterations",
        "100",
        "--batch",
        "4",
        "--lr",
        "3e-2",
        "--augment",
        "none",
        "--seed",
        "3",
        // The learning check is calibrated on LSS's stride 16 and the pooled Dice ratio: stride 8
        // (the release's default) lifts four times the points and made this test alone take about
        // 40 minutes on 2 cores, and the class-mean Dice of absent classes falls more slowly.
        "--downsample",
        "16",
        "--dice-reduction",
        "pooled",
    ];
    let s = train(&base_args(trained.to_str().unwrap(), &task));
    assert_eq!(s["end_iteration"], 100);
    let mut args = base_args(untrained.to_str().unwrap(), &task);
    args.extend(["--stop-at".to_owned(), "0".to_owned()]);
    train(&args);

    // The Dice term: the total also holds the KL term, whose annealing weight grows from 0.
    let l = dice_losses(&trained);
    assert_eq!(l.len(), 100);
    let (first, last) = (mean(&l[..20]), mean(&l[80..]));
    assert!(last < 0.7 * first, "training Dice loss {first:.3} -> {last:.3}");

    let after = eval(&trained.join("ckpt-100.json"), "train", &dir.path().join("after.json"));
    let before = eval(&untrained.join("ckpt-0.json"), "train", &dir.path().join("before.json"));
    assert_eq!(after["split"], "train");
    assert_eq!(after["samples"], 40, "the 4 training scenes of 10 samples");
    let miou = |r: &Value| r["sigmoid"]["miou"].as_f64().unwrap();
    eprintln!("mIoU on the training scenes: untrained {:.3}, trained {:.3}", miou(&before), miou(&after));
    // Measured on 2 cores: the untrained model's 0.037 rose to 0.129 after 100 iterations (0.122
    // after 120: the rise levels off here, and libtorch's threads make runs differ a little).
    assert!(miou(&after) > miou(&before) + 0.05, "mIoU {:.3} -> {:.3}", miou(&before), miou(&after));
}

#[test]
fn uda_with_a_manifest_trains_on_synthetic_frames_with_their_r_and_the_teacher_moves() {
    let dir = tempfile::tempdir().unwrap();
    // scene-9004 is a Boston val scene: synthetic frames from it are source data for
    // boston -> singapore, whose evaluation split (singapore_val) it is not part of.
    let manifest = dir.path().join("perldiff.parquet");
    let r_of = write_manifest("perldiff", &["scene-9004"], &manifest);
    let run = dir.path().join("uda");
    let task = [
        "--task",
        "uda",
        "--source",
        "boston",
        "--target",
        "singapore",
        "--manifest",
        manifest.to_str().unwrap(),
        "--iterations",
        "6",
        "--batch",
        "2",
        "--target-batch",
        "1",
        "--seed",
        "5",
    ];
    let s = train(&base_args(run.to_str().unwrap(), &task));
    assert_eq!(s["synthetic_frames"], 10);
    assert_eq!(s["worlds"], serde_json::json!(["perldiff"]));
    assert_eq!(s["eval_split"], "singapore_val");
    assert!(s["target_frames"].as_u64().unwrap() > 0);

    let log = read_jsonl(&run.join("train.jsonl"));
    assert_eq!(log.len(), 6);
    let mut synthetic_seen = 0;
    for line in &log {
        assert!(line["pl"].as_f64().is_some() && line["e_t"].as_f64().is_some(), "target losses logged: {line}");
        assert_eq!(line["target_frames"], 1);
        for f in line["source"].as_array().unwrap() {
            if f["world"].is_null() {
                assert_eq!(f["r"], 1.0, "a real frame has R = 1");
            } else {
                assert_eq!(f["world"], "perldiff");
                let expected = r_of[f["sample"].as_str().unwrap()];
                assert!((f["r"].as_f64().unwrap() - expected).abs() < 1e-9, "{f} vs manifest R {expected}");
                synthetic_seen += 1;
            }
        }
    }
    assert!(synthetic_seen > 0, "no synthetic frame in 6 batches of 2");

    let t = tensors(&run.join("ckpt-6.safetensors"));
    let mut moved = 0;
    for (name, student) in t.iter().filter(|(n, _)| n.starts_with("student.")) {
        let teacher = &t[&name.replacen("student.", "teacher.", 1)];
        if (student - teacher).abs().max().double_value(&[]) > 0.0 {
            moved += 1;
        }
    }
    assert!(moved > 0, "the EMA teacher equals the student after 6 steps");
}

#[test]
fn a_resumed_run_continues_the_same_iterations_schedules_and_losses() {
    let dir = tempfile::tempdir().unwrap();
    let (full, split) = (dir.path().join("full"), dir.path().join("split"));
    let task = [
        "--task",
        "ssl",
        "--labelled",
        "1/2",
        "--iterations",
        "6",
        "--batch",
        "2",
        "--target-batch",
        "1",
        "--seed",
        "9",
    ];
    train(&base_args(full.to_str().unwrap(), &task));
    let mut first = base_args(split.to_str().unwrap(), &task);
    first.extend(["--stop-at".to_owned(), "3".to_owned()]);
    let s = train(&first);
    assert_eq!(s["end_iteration"], 3);
    let resumed = train(&[
        "train".to_owned(),
        "--resume".to_owned(),
        split.display().to_string(),
        "--workers".to_owned(),
        "2".to_owned(),
        "--quiet".to_owned(),
        "--json".to_owned(),
    ]);
    assert_eq!(resumed["start_iteration"], 3);
    assert_eq!(resumed["end_iteration"], 6);
    assert_eq!(resumed["total_iterations"], 6);

    let (a, b) = (read_jsonl(&full.join("train.jsonl")), read_jsonl(&split.join("train.jsonl")));
    assert_eq!(a.len(), 6);
    assert_eq!(b.len(), 6);
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x["iteration"], y["iteration"]);
        for key in ["lr", "beta", "kl_weight", "ema_momentum"] {
            assert_eq!(x[key], y[key], "{key} at iteration {}", x["iteration"]);
        }
        assert_eq!(x["source"], y["source"], "same frames at iteration {}", x["iteration"]);
        let (lx, ly) = (x["loss"].as_f64().unwrap(), y["loss"].as_f64().unwrap());
        assert!((lx - ly).abs() <= 1e-5 * lx.abs().max(1.0), "loss at {}: {lx} vs {ly}", x["iteration"]);
    }
    let (ta, tb) = (tensors(&full.join("ckpt-6.safetensors")), tensors(&split.join("ckpt-6.safetensors")));
    assert_eq!(ta.len(), tb.len());
    for (name, x) in &ta {
        let d = (x - &tb[name]).abs().max().double_value(&[]);
        assert!(d <= 1e-4, "{name} differs by {d} between the full and the resumed run");
    }
}

#[test]
fn the_leakage_guard_refuses_synthetic_frames_of_evaluation_scenes_and_names_them() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = dir.path().join("perldiff.parquet");
    write_manifest("perldiff", &["scene-9002", "scene-9004"], &manifest);
    let run = dir.path().join("run");
    let m = manifest.to_str().unwrap();
    let task = ["--task", "supervised", "--manifest", m, "--iterations", "2", "--batch", "2", "--stop-at", "0"];
    let args = base_args(run.to_str().unwrap(), &task);
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    let out = nrseg_train(&refs);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("scene-9002") && stderr.contains("scene-9004") && stderr.contains("val"), "{stderr}");
    assert!(stderr.contains("--allow-leakage"), "the error says how to override: {stderr}");
    assert!(stderr.contains("--exclude-scene scene-9002,scene-9004"), "and how to filter: {stderr}");
    assert!(!run.join("ckpt-0.json").exists(), "nothing trained");

    // The filter the message names makes the manifest acceptable (and empty, here).
    let kept = dir.path().join("kept.parquet");
    let exclude = ["scene-9002".to_owned(), "scene-9004".to_owned()];
    let criteria = pgcm::filter::Criteria { exclude_scenes: exclude.to_vec(), ..pgcm::filter::Criteria::min_r(0.0) };
    let record = pgcm::filter::filter(std::slice::from_ref(&manifest), &criteria, &kept).unwrap();
    assert_eq!((record.kept, record.dropped_excluded), (0, 20));
    let k = kept.to_str().unwrap();
    let filtered = dir.path().join("filtered");
    let task = ["--task", "supervised", "--manifest", k, "--iterations", "2", "--batch", "2", "--stop-at", "0"];
    let s = train(&base_args(filtered.to_str().unwrap(), &task));
    assert_eq!(s["leaked_scenes"], serde_json::json!([]));
    assert_eq!(s["synthetic_frames"], 0);

    let mut allowed = args.clone();
    allowed.push("--allow-leakage".to_owned());
    let s = train(&allowed);
    assert_eq!(s["leaked_scenes"], serde_json::json!(["scene-9002", "scene-9004"]));
}

/// The named terms of every line of a run's log: `true` where the term has a value.
fn terms_present(run: &Path, names: &[&str]) -> Vec<Vec<bool>> {
    read_jsonl(&run.join("train.jsonl")).iter().map(|l| names.iter().map(|n| !l[*n].is_null()).collect()).collect()
}

#[test]
fn a_streaming_run_with_the_perspective_head_trains_and_evaluates_and_each_term_switches_off() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = dir.path().join("perldiff.parquet");
    write_manifest("perldiff", &["scene-9004"], &manifest);
    let m = manifest.to_str().unwrap();
    let uda = ["--task", "uda", "--source", "boston", "--target", "singapore", "--manifest", m];
    let short = ["--iterations", "3", "--batch", "2", "--target-batch", "1", "--seed", "2", "--random-epochs", "0"];
    let names = ["pv", "pv_target", "temporal", "temporal_target", "evidential_ml", "pl", "e_t"];

    // Every term of Loss_s and Loss_t; the fixture's label images stand in for Mask2Former
    // masks of the real images, the target's perspective labels.
    let full = dir.path().join("full");
    let masks = format!("{{dataroot}}/{}/{{camera}}/{{basename}}.png", nrseg_fixtures::LABELS_DIR);
    let mut args = base_args(full.to_str().unwrap(), &uda);
    args.extend(short.iter().chain(&["--stream", "--pv", "--pv-masks", &masks]).map(|s| (*s).to_owned()));
    train(&args);
    assert!(terms_present(&full, &names).iter().all(|l| l.iter().all(|&p| p)), "{:?}", terms_present(&full, &names));
    let log = read_jsonl(&full.join("train.jsonl"));
    assert_eq!(log[0]["stream_resets"], 4, "2 source + 1 target slot of the student, 1 of the teacher start fresh");
    assert_eq!(log[0]["temporal"], 0.0, "no overlap without history");
    assert!(log[1..].iter().all(|l| l["stream_resets"] == 0), "the streams continue through their scenes");
    let report = eval(&full.join("ckpt-3.json"), "singapore_val", &dir.path().join("eval.json"));
    assert_eq!(report["samples"], 10);
    assert!(report["sigmoid"]["miou"].as_f64().is_some());

    // Switched off: λ2 = 0, λ1 = 0 and no BiDPP; only the multinomial losses remain.
    let off = dir.path().join("off");
    let mut args = base_args(off.to_str().unwrap(), &uda);
    args.extend(
        short
            .iter()
            .chain(&["--stream", "--pv", "--lambda-temporal", "0", "--lambda-pv", "0", "--no-bidpp"])
            .map(|s| (*s).to_owned()),
    );
    train(&args);
    for line in terms_present(&off, &names) {
        assert_eq!(line, [false, false, false, false, false, true, false], "{names:?}");
    }

    // Neither streaming nor the perspective head: those terms are absent.
    let plain = dir.path().join("plain");
    let mut args = base_args(plain.to_str().unwrap(), &["--task", "supervised"]);
    args.extend(short.iter().map(|s| (*s).to_owned()));
    train(&args);
    for line in terms_present(&plain, &names) {
        assert_eq!(line, [false, false, false, false, true, false, false], "{names:?}");
    }
    assert!(read_jsonl(&plain.join("train.jsonl")).iter().all(|l| l["stream_resets"] == 0));
}
