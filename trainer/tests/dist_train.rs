//! Data-parallel `train` and `eval` on the CPU, two ranks over Gloo on loopback (through
//! `nrseg-train launch`, or started here with torchrun's variables): two ranks of batch 1 take
//! the step one process of batch 2 takes on the same frames (BatchNorm frozen and drop-connect
//! off, the two things that differ by design: each rank normalises its own share, and each
//! rank draws its own masks), supervised and with the mean teacher; a two-rank evaluation
//! reports one process's counts; a killed rank ends the other, naming it; the run resumes.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use common::{dataroot, nrseg_train, nrseg_train_ok, read_jsonl, write_manifest};
use serde_json::Value;
use tch::Tensor;

/// The tiny network at 64 x 192 (stride 16), one loader worker; BatchNorm frozen and
/// drop-connect off unless a test says otherwise.
fn train_args(out: &Path, extra: &[&str]) -> Vec<String> {
    let mut args: Vec<String> =
        ["train", "--version", nrseg_fixtures::VERSION, "--dataroot"].iter().map(|s| (*s).to_owned()).collect();
    args.push(dataroot());
    args.extend(
        [
            "--encoder",
            "tiny",
            "--image-size",
            "64x192",
            "--downsample",
            "16",
            "--workers",
            "1",
            "--quiet",
            "--json",
            "--seed",
            "3",
            "--freeze-bn",
            "--drop-connect",
            "0",
            "--dist-timeout",
            "60",
            "--out",
        ]
        .iter()
        .map(|s| (*s).to_owned()),
    );
    args.push(out.display().to_string());
    args.extend(extra.iter().map(|s| (*s).to_owned()));
    args
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// `nrseg-train launch --nproc N -- ARGS`, which must succeed.
fn launch_ok(nproc: usize, args: &[String]) -> Output {
    let mut all = vec!["launch".to_owned(), "--nproc".to_owned(), nproc.to_string(), "--".to_owned()];
    all.extend(args.iter().cloned());
    let refs: Vec<&str> = all.iter().map(String::as_str).collect();
    nrseg_train_ok(&refs)
}

fn train_ok(args: &[String]) -> Value {
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    serde_json::from_slice(&nrseg_train_ok(&refs).stdout).expect("--json prints the summary")
}

/// The only summary rank 0 printed on stdout.
fn summary_of(out: &Output) -> Value {
    let stdout = text(&out.stdout);
    serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("one JSON summary on stdout ({e}):\n{stdout}"))
}

fn tensors(safetensors: &Path) -> HashMap<String, Tensor> {
    Tensor::read_safetensors(safetensors).unwrap().into_iter().collect()
}

/// The largest difference between the two checkpoints' tensors whose names start with
/// `prefix`.
fn max_difference(a: &Path, b: &Path, prefix: &str) -> f64 {
    let (a, b) = (tensors(a), tensors(b));
    let names: Vec<&String> = a.keys().filter(|n| n.starts_with(prefix)).collect();
    assert!(!names.is_empty(), "no {prefix} tensors");
    assert_eq!(names.len(), b.keys().filter(|n| n.starts_with(prefix)).count());
    names
        .iter()
        .map(|n| {
            let d = (&a[*n] - &b[*n]).abs().max().double_value(&[]);
            assert!(d.is_finite(), "{n}");
            d
        })
        .fold(0.0, f64::max)
}

/// Runs one step as two ranks of batch 1 and as one process of batch 2 and checks that the
/// two give the same parameters (`prefixes`), loss and gradient norm; returns the two run
/// directories.
fn one_step_both_ways(dir: &Path, task: &[&str], prefixes: &[&str]) -> (PathBuf, PathBuf) {
    let (two, one) = (dir.join("two-ranks"), dir.join("one-process"));
    let mut two_args: Vec<&str> = task.to_vec();
    two_args.extend(["--iterations", "1", "--batch", "1", "--target-batch", "1"]);
    let launched = launch_ok(2, &train_args(&two, &two_args));
    let mut one_args: Vec<&str> = task.to_vec();
    one_args.extend(["--iterations", "1", "--batch", "2", "--target-batch", "2"]);
    let single = train_ok(&train_args(&one, &one_args));

    let s = summary_of(&launched);
    assert_eq!((s["world_size"].as_u64(), s["backend"].as_str()), (Some(2), Some("gloo")), "{s}");
    assert_eq!((s["batch_per_rank"].as_u64(), s["global_batch"].as_u64()), (Some(1), Some(2)));
    assert_eq!((single["world_size"].as_u64(), single["global_batch"].as_u64()), (Some(1), Some(2)));
    assert_eq!(single["backend"], Value::Null);

    let ckpt = |run: &Path| run.join("ckpt-1.safetensors");
    for prefix in prefixes {
        let d = max_difference(&ckpt(&two), &ckpt(&one), prefix);
        assert!(d <= 1e-6, "{prefix}: two ranks x 1 and one process x 2 differ by {d}");
    }
    // Rank 0 logs the means over the ranks: the one-process loss and the same gradient norm.
    let (l2, l1) = (read_jsonl(&two.join("train.jsonl")), read_jsonl(&one.join("train.jsonl")));
    assert_eq!((l2.len(), l1.len()), (1, 1), "one line per iteration: rank 1 wrote nothing");
    for key in ["loss", "dice", "grad_norm", "evidential_ml", "evidential_kl"] {
        let (a, b) = (l2[0][key].as_f64().unwrap(), l1[0][key].as_f64().unwrap());
        assert!((a - b).abs() <= 1e-6 * (1.0 + b.abs()), "{key}: {a} over two ranks, {b} in one process");
    }
    assert!(l1[0]["grad_norm"].as_f64().unwrap() > 0.0);
    (two, one)
}

#[test]
fn two_ranks_of_batch_one_take_the_step_of_one_process_of_batch_two() {
    let dir = tempfile::tempdir().unwrap();
    let (two, one) = one_step_both_ways(dir.path(), &["--task", "supervised"], &["student.", "adamw."]);
    // The step moved the parameters far more than that (AdamW's first step moves each by about
    // the learning rate, 3e-3, along the sign of its mean gradient; rank 0's own gradient
    // alone would have sent many the other way).
    let init = dir.path().join("init");
    train_ok(&train_args(&init, &["--task", "supervised", "--iterations", "1", "--batch", "2", "--stop-at", "0"]));
    let moved = max_difference(&one.join("ckpt-1.safetensors"), &init.join("ckpt-0.safetensors"), "student.");
    assert!(moved > 1e-3, "the step moved the parameters by {moved} only");
    // Every file in the run directory is one rank 0 wrote (no second copy, no temporary).
    let mut names: Vec<String> =
        std::fs::read_dir(&two).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    assert_eq!(names, ["ckpt-1.json", "ckpt-1.safetensors", "run.json", "summary.json", "train.jsonl"]);
}

/// The share of the elements of the tensors named `prefix...` (BatchNorm's running
/// statistics left out) that differ between two checkpoints by more than `by`, and the largest
/// difference of the running statistics.
fn moved_apart(a: &Path, b: &Path, prefix: &str, by: f64) -> (f64, f64) {
    let (a, b) = (tensors(a), tensors(b));
    let (mut total, mut apart, mut running) = (0i64, 0i64, 0f64);
    for (name, t) in a.iter().filter(|(n, _)| n.starts_with(prefix)) {
        let d = (t - &b[name]).abs();
        if name.contains("running_") {
            running = running.max(d.max().double_value(&[]));
        } else {
            total += d.numel() as i64;
            apart += d.gt(by).sum(tch::Kind::Int64).int64_value(&[]);
        }
    }
    (apart as f64 / total as f64, running)
}

// Issue 28, `--sync-bn`: with BatchNorm in training mode, the ranks normalise with the global
// batch's statistics, so two ranks of batch 1 train as one process of batch 2: the same loss,
// the same running statistics, the same gradient norm. The parameters after AdamW's first step
// are compared by the share that moved apart: that step moves each by about the learning rate
// along the sign of its gradient, and under training-mode BatchNorm some gradients are within
// rounding of 0 (one process against itself at another thread count differs on about 0.04 %
// of the elements, by up to 2 lr). Per-process BatchNorm, the control, moves a third apart.
/// One step with BatchNorm in training mode as two ranks of batch 1 with `--sync-bn`, as two
/// ranks without it (the control) and as one process of batch 2, for `task`: the synchronised
/// run must match the one process (the comment above) on the tensors named `prefixes` and on
/// the logged `keys` (relative tolerance), the control must not. Returns the synchronised run.
fn sync_bn_against_one_process(dir: &Path, task: &[&str], prefixes: &[&str], keys: &[(&str, f64)]) -> PathBuf {
    let step = |out: &Path, batch: &str, extra: &[&str]| {
        let sizes = ["--iterations", "1", "--batch", batch, "--target-batch", batch];
        let mut args = train_args(out, &[task, &sizes, extra].concat());
        args.retain(|a| a != "--freeze-bn");
        args
    };
    let (synced, per_process, one) = (dir.join("synced"), dir.join("per-process"), dir.join("one"));
    launch_ok(2, &step(&synced, "1", &["--sync-bn"]));
    launch_ok(2, &step(&per_process, "1", &[]));
    train_ok(&step(&one, "2", &[]));

    let ckpt = |run: &Path| run.join("ckpt-1.safetensors");
    for prefix in prefixes {
        let (share, running) = moved_apart(&ckpt(&synced), &ckpt(&one), prefix, 1e-4);
        assert!(running <= 1e-6, "{prefix}: running statistics differ by {running}");
        assert!(share < 0.005, "{prefix}: {:.3} % of the parameters moved apart", 100.0 * share);
    }
    let (share, running) = moved_apart(&ckpt(&per_process), &ckpt(&one), "student.", 1e-4);
    assert!(share > 0.1 && running > 1e-3, "per-process BatchNorm: {share} apart, running statistics by {running}");

    let (s, o) = (read_jsonl(&synced.join("train.jsonl")), read_jsonl(&one.join("train.jsonl")));
    for (key, tolerance) in keys {
        let (a, b) = (s[0][key].as_f64().unwrap(), o[0][key].as_f64().unwrap());
        assert!((a - b).abs() <= tolerance * (1.0 + b.abs()), "{key}: {a} synchronised, {b} in one process");
    }
    let settings: Value = serde_json::from_slice(&std::fs::read(synced.join("run.json")).unwrap()).unwrap();
    assert_eq!(settings["settings"]["sync_bn"], true, "recorded: {settings}");
    synced
}

/// A PerLDiff manifest of scene-9004 in `dir`, its path: a Boston val scene, so synthetic
/// source frames for boston -> singapore.
fn boston_source_manifest(dir: &Path) -> String {
    let manifest = dir.join("perldiff.parquet");
    write_manifest("perldiff", &["scene-9004"], &manifest);
    manifest.display().to_string()
}

#[test]
fn with_sync_bn_two_ranks_of_batch_one_train_as_one_process_in_training_mode() {
    let dir = tempfile::tempdir().unwrap();
    let keys = [("loss", 1e-6), ("dice", 1e-6), ("evidential_ml", 1e-6), ("grad_norm", 1e-5)];
    sync_bn_against_one_process(dir.path(), &["--task", "supervised"], &["student."], &keys);
}

// The mean-teacher step under `--sync-bn`: the student's source and target passes and the
// teacher's target pass each normalise over both ranks' frames, so the pseudo-label and
// consistency terms, the student and the EMA teacher are one process's.
#[test]
fn with_sync_bn_a_mean_teacher_step_on_two_ranks_is_the_one_process_step() {
    let dir = tempfile::tempdir().unwrap();
    let m = boston_source_manifest(dir.path());
    let task = ["--task", "uda", "--source", "boston", "--target", "singapore", "--manifest", &m];
    let keys = [("loss", 1e-5), ("dice", 1e-5), ("pl", 1e-5), ("grad_norm", 1e-4)];
    let synced = sync_bn_against_one_process(dir.path(), &task, &["student.", "teacher."], &keys);
    let log = read_jsonl(&synced.join("train.jsonl"));
    assert!(log[0]["pl"].as_f64().is_some(), "the target terms ran: {}", log[0]);
}

#[test]
fn a_mean_teacher_step_on_two_ranks_is_the_one_process_step_and_teacher() {
    let dir = tempfile::tempdir().unwrap();
    let m = boston_source_manifest(dir.path());
    let task = ["--task", "uda", "--source", "boston", "--target", "singapore", "--manifest", &m];
    let (two, _) = one_step_both_ways(dir.path(), &task, &["student.", "teacher.", "adamw."]);
    let log = read_jsonl(&two.join("train.jsonl"));
    assert!(log[0]["pl"].as_f64().is_some(), "the target terms ran: {}", log[0]);
}

fn eval_args(checkpoint: &Path, json: &Path, png: &Path) -> Vec<String> {
    [
        "eval",
        "--checkpoint",
        &checkpoint.display().to_string(),
        "--split",
        "val",
        "--workers",
        "1",
        "--batch",
        "3",
        "--dist-timeout",
        "60",
        "--json",
        &json.display().to_string(),
        "--png",
        &png.display().to_string(),
    ]
    .iter()
    .map(|s| (*s).to_owned())
    .collect()
}

#[test]
fn an_evaluation_on_two_ranks_reports_the_counts_of_one_process() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    train_ok(&train_args(&run, &["--task", "supervised", "--iterations", "1", "--batch", "2", "--stop-at", "0"]));
    let checkpoint = run.join("ckpt-0.json");
    let (one_json, two_json) = (dir.path().join("one.json"), dir.path().join("two.json"));
    let (one_png, two_png) = (dir.path().join("one-png"), dir.path().join("two-png"));
    let args = eval_args(&checkpoint, &one_json, &one_png);
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    nrseg_train_ok(&refs);
    let launched = launch_ok(2, &eval_args(&checkpoint, &two_json, &two_png));
    let read = |p: &Path| -> Value { serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap() };
    let (one, two) = (read(&one_json), read(&two_json));
    assert_eq!(one["samples"], 20, "the two val scenes");
    for readout in ["sigmoid", "dirichlet", "fused", "reliable"] {
        assert_eq!(two[readout], one[readout], "{readout}");
    }
    assert!(one["sigmoid"]["counts"]["drivable"]["tp"].as_u64().unwrap() > 0);
    assert_eq!(serde_json::from_slice::<Value>(&launched.stdout).unwrap(), two, "rank 0 printed the report once");
    // Each rank drew the images of its own scene; together every frame's three.
    let count = |d: &Path| std::fs::read_dir(d).unwrap().count();
    assert_eq!((count(&one_png), count(&two_png)), (60, 60));
}

/// One rank of a world of two, started here with torchrun's variables.
fn start_rank(rank: usize, port: u16, args: &[String]) -> Child {
    Command::new(env!("CARGO_BIN_EXE_nrseg-train"))
        .args(args)
        .env("RANK", rank.to_string())
        .env("LOCAL_RANK", rank.to_string())
        .env("WORLD_SIZE", "2")
        .env("MASTER_ADDR", "127.0.0.1")
        .env("MASTER_PORT", port.to_string())
        .env("RUST_LOG", "warn")
        .env("NRSEG_THREADS", "1")
        .env_remove("LD_LIBRARY_PATH")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

#[test]
fn a_killed_rank_ends_the_other_naming_it_and_the_run_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    // Far more iterations than the test waits for, a checkpoint after each.
    let args =
        train_args(&run, &["--task", "supervised", "--iterations", "500", "--batch", "1", "--checkpoint-every", "1"]);
    let port = nrseg_dist::launch::free_port().unwrap();
    let mut survivor = start_rank(0, port, &args);
    let mut victim = start_rank(1, port, &args);
    let started = Instant::now();
    while !run.join("ckpt-2.json").exists() {
        assert!(started.elapsed() < Duration::from_mins(4), "no checkpoint 2 after 4 minutes");
        assert!(survivor.try_wait().unwrap().is_none(), "rank 0 ended early");
        std::thread::sleep(Duration::from_millis(50));
    }
    victim.kill().unwrap();
    let killed = Instant::now();
    victim.wait().unwrap();
    let out = loop {
        if let Some(status) = survivor.try_wait().unwrap() {
            break (status, killed.elapsed());
        }
        assert!(killed.elapsed() < Duration::from_mins(1), "rank 0 still running a minute after rank 1 was killed");
        std::thread::sleep(Duration::from_millis(50));
    };
    let stderr = {
        use std::io::Read;
        let mut s = String::new();
        survivor.stderr.take().unwrap().read_to_string(&mut s).unwrap();
        s
    };
    assert_eq!(out.0.code(), Some(1), "{stderr}");
    assert!(stderr.contains("rank 0 of 2: all_reduce failed: rank 1 is gone"), "{stderr}");
    // Well within the 60 s timeout: the roll call takes 3 s.
    assert!(out.1 < Duration::from_secs(30), "{:?}", out.1);

    // The run resumes from its last checkpoint, on two ranks again.
    let last = nrseg::checkpoint::resolve(&run).unwrap();
    let (meta, _) = nrseg::checkpoint::load(&last).unwrap();
    assert!(meta.iteration >= 2);
    assert_eq!(meta.world_size, 2);
    let stop = (meta.iteration + 1).to_string();
    let resume = |nproc: usize| {
        let mut all = vec!["launch".to_owned(), "--nproc".to_owned(), nproc.to_string(), "--".to_owned()];
        all.extend(
            [
                "train",
                "--resume",
                &run.display().to_string(),
                "--stop-at",
                &stop,
                "--workers",
                "1",
                "--quiet",
                "--json",
            ]
            .iter()
            .map(|s| (*s).to_owned()),
        );
        all
    };
    let args = resume(2);
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    let s = summary_of(&nrseg_train_ok(&refs));
    assert_eq!(s["start_iteration"].as_u64(), Some(meta.iteration));
    assert_eq!(s["end_iteration"].as_u64(), Some(meta.iteration + 1));
    assert_eq!((s["world_size"].as_u64(), s["global_batch"].as_u64()), (Some(2), Some(2)));
    let log = read_jsonl(&run.join("train.jsonl"));
    let iterations: Vec<u64> = log.iter().map(|l| l["iteration"].as_u64().unwrap()).collect();
    assert_eq!(iterations, (0..=meta.iteration).collect::<Vec<_>>(), "one line per iteration, none lost or repeated");

    // Three ranks cannot split its global batch of two: refused before any rank waits.
    let args = resume(3);
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    let refused = nrseg_train(&refs);
    let stderr = text(&refused.stderr);
    assert_eq!(refused.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("this run's global batch is 2 frames (2 ranks x --batch 1); 3 ranks cannot split it evenly: run it on 1 or 2 ranks"),
        "{stderr}"
    );
}
