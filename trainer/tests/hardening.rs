//! `nrseg-train` against a hostile user (issue 23): output paths that are FIFOs or devices,
//! checkpoints naming files outside their run, unbounded `--pretrained` files and ones that
//! match nothing, run directories holding another run, manifests with out-of-range values or a
//! decoy world under the recorded relative name. Each test runs the real binary and checks the
//! exit code and the message.

mod common;

use std::os::unix::fs::{FileTypeExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::process::Output;

use common::{dataroot, nrseg_train, nrseg_train_in, write_manifest};
use nrseg_schemas::manifest;
use serde_json::Value;

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The arguments of a tiny supervised run into `out` that stops before its first iteration.
fn tiny(out: &Path, extra: &[&str]) -> Vec<String> {
    let mut args: Vec<String> =
        ["train", "--version", nrseg_fixtures::VERSION, "--dataroot"].map(String::from).to_vec();
    args.push(dataroot());
    args.extend(
        ["--encoder", "tiny", "--image-size", "64x192", "--workers", "1", "--quiet", "--task", "supervised"]
            .map(String::from),
    );
    args.extend(["--iterations", "2", "--batch", "2", "--stop-at", "0", "--out"].map(String::from));
    args.push(out.display().to_string());
    args.extend(extra.iter().map(|s| (*s).to_owned()));
    args
}

fn run(args: &[String]) -> Output {
    nrseg_train(&args.iter().map(String::as_str).collect::<Vec<_>>())
}

fn run_ok(args: &[String]) -> Output {
    let o = run(args);
    assert_eq!(o.status.code(), Some(0), "{args:?}:\n{}", stderr(&o));
    o
}

fn mkfifo(path: &Path) {
    assert!(std::process::Command::new("mkfifo").arg(path).status().unwrap().success());
}

fn is_root() -> bool {
    std::process::Command::new("id").arg("-u").output().is_ok_and(|o| o.stdout.starts_with(b"0\n"))
}

/// `nrseg-train` with a deadline: a FIFO that blocked the reader would otherwise hang the test.
fn run_within(args: &[String], seconds: u64) -> Output {
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_nrseg-train"))
        .args(args)
        .env("RUST_LOG", "warn")
        .env("NRSEG_THREADS", "1")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let start = std::time::Instant::now();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > std::time::Duration::from_secs(seconds) {
            child.kill().unwrap();
            panic!("nrseg-train {args:?} still ran after {seconds} s");
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

// Cases 2 and 14 (modes, colour codes, exit codes).
#[test]
fn eval_json_refuses_a_fifo_or_a_device_and_run_files_share_one_mode() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let o = run_ok(&tiny(&run_dir, &[]));
    assert!(!stderr(&o).contains('\x1b'), "no colour codes in a redirected log: {}", stderr(&o));
    let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
    let tensors = mode(&run_dir.join("ckpt-0.safetensors"));
    for f in ["ckpt-0.json", "run.json", "summary.json", "train.jsonl"] {
        assert_eq!(mode(&run_dir.join(f)), tensors, "{f} has the safetensors' mode");
    }

    let fifo = dir.path().join("eval.json");
    mkfifo(&fifo);
    let checkpoint = run_dir.display().to_string();
    let mut targets = vec![fifo.clone()];
    if is_root() {
        targets.push(PathBuf::from("/dev/full"));
    }
    for target in &targets {
        let t = target.display().to_string();
        let o = nrseg_train(&["eval", "--checkpoint", &checkpoint, "--split", "val", "--workers", "1", "--json", &t]);
        assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
        assert!(stderr(&o).contains(&t) && stderr(&o).contains("regular file"), "{}", stderr(&o));
    }
    assert!(std::fs::symlink_metadata(&fifo).unwrap().file_type().is_fifo(), "the FIFO is still a FIFO");
    assert!(std::fs::symlink_metadata("/dev/full").unwrap().file_type().is_char_device());

    let o = nrseg_train(&["--device", "gpu", "device"]);
    assert_eq!(o.status.code(), Some(2), "a setting error: {}", stderr(&o));
    assert!(stderr(&o).contains("unknown device `gpu`"), "{}", stderr(&o));
}

// Case 5.
#[test]
fn a_checkpoint_whose_tensors_lie_outside_its_run_directory_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    run_ok(&tiny(&run_dir, &[]));
    let outside = dir.path().join("x.safetensors");
    std::fs::copy(run_dir.join("ckpt-0.safetensors"), &outside).unwrap();
    std::os::unix::fs::symlink(&outside, run_dir.join("ckpt-7.safetensors")).unwrap();
    let meta: Value = serde_json::from_slice(&std::fs::read(run_dir.join("ckpt-0.json")).unwrap()).unwrap();
    for (k, tensors, says) in [
        (1, "../x.safetensors", "own directory"),
        (2, outside.to_str().unwrap(), "own directory"),
        (3, "ckpt-7.safetensors", "leads out of the run directory"),
    ] {
        let mut m = meta.clone();
        m["tensors"] = tensors.into();
        let json = run_dir.join(format!("evil-{k}.json"));
        std::fs::write(&json, serde_json::to_vec(&m).unwrap()).unwrap();
        let j = json.display().to_string();
        let o = nrseg_train(&["eval", "--checkpoint", &j, "--split", "val", "--workers", "1"]);
        assert_eq!(o.status.code(), Some(2), "{tensors}: {}", stderr(&o));
        assert!(stderr(&o).contains(says), "{tensors}: {}", stderr(&o));
        let o = nrseg_train(&["train", "--resume", &j, "--quiet"]);
        assert_eq!(o.status.code(), Some(2), "{tensors}: {}", stderr(&o));
    }
}

// Cases 7 and 10.
#[test]
fn pretrained_files_that_are_not_regular_too_large_or_match_nothing_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("weights.safetensors");
    mkfifo(&fifo);
    let big = dir.path().join("big.safetensors");
    std::fs::File::create(&big).unwrap().set_len(3 << 30).unwrap();
    for (file, says) in [
        (Path::new("/dev/zero"), "a device, not a regular file"),
        (fifo.as_path(), "a FIFO, not a regular file"),
        (big.as_path(), "more than the 2147483648"),
    ] {
        let o = run_within(&tiny(&dir.path().join("r"), &["--pretrained", file.to_str().unwrap()]), 60);
        assert_eq!(o.status.code(), Some(2), "{}: {}", file.display(), stderr(&o));
        assert!(stderr(&o).contains(says), "{}: {}", file.display(), stderr(&o));
    }
    assert!(!dir.path().join("r").exists(), "refused before the run directory is made");

    // Foreign names: nothing loads, so the run is refused unless --pretrained-partial.
    let foreign = dir.path().join("foreign.safetensors");
    tch::Tensor::write_safetensors(&[("fc.weight", tch::Tensor::zeros([4, 4], tch::kind::FLOAT_CPU))], &foreign)
        .unwrap();
    let f = foreign.to_str().unwrap();
    let o = run(&tiny(&dir.path().join("a"), &["--pretrained", f]));
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("provides 0 of the trunk's") && stderr(&o).contains("--pretrained-partial"),
        "{}",
        stderr(&o)
    );
    let o = run_ok(&tiny(&dir.path().join("b"), &["--pretrained", f, "--pretrained-partial"]));
    assert!(stderr(&o).contains("random weights"), "the warning is not suppressed: {}", stderr(&o));
    // An nrseg checkpoint given as --pretrained: its names are `student.*`.
    let ckpt = dir.path().join("b/ckpt-0.safetensors");
    let o = run(&tiny(&dir.path().join("c"), &["--pretrained", ckpt.to_str().unwrap()]));
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("nrseg checkpoint") && stderr(&o).contains("--resume"), "{}", stderr(&o));
}

// Case 8.
#[test]
fn worker_thread_and_prefetch_counts_beyond_their_bounds_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    for (flag, value) in
        [("--workers", "100000"), ("--threads", "100000"), ("--prefetch", "100000"), ("--workers", "0")]
    {
        let mut args = tiny(&dir.path().join("r"), &[]);
        if let Some(i) = args.iter().position(|a| a == flag) {
            args.drain(i..i + 2);
        }
        args.extend([flag.to_owned(), value.to_owned()]);
        let o = run(&args);
        assert_eq!(o.status.code(), Some(2), "{flag} {value}: {}", stderr(&o));
        assert!(stderr(&o).contains("at most") || stderr(&o).contains("at least 1"), "{}", stderr(&o));
    }
    assert!(!dir.path().join("r").exists());
}

// Case 11.
#[test]
fn an_out_holding_another_run_is_refused_unless_resumed_or_overwritten() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    run_ok(&tiny(&run_dir, &["--seed", "0"]));
    std::fs::write(run_dir.join("notes.txt"), "mine").unwrap();
    // A pid beyond Linux's pid_max (2^22): its writer runs nowhere.
    std::fs::write(run_dir.join(".ckpt-9.safetensors.tmp-2000000000"), "stale").unwrap();

    let o = run(&tiny(&run_dir, &["--seed", "1"]));
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("other settings") && stderr(&o).contains("seed 0 here, 1 now"), "{}", stderr(&o));
    let o = run(&tiny(&run_dir, &["--seed", "0"]));
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("same settings") && stderr(&o).contains("--overwrite"), "{}", stderr(&o));

    let o = run_ok(&tiny(&run_dir, &["--seed", "1", "--overwrite"]));
    assert!(stderr(&o).contains("--overwrite: removed"), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(run_dir.join("notes.txt")).unwrap(), "mine", "the user's file stays");
    assert!(!run_dir.join(".ckpt-9.safetensors.tmp-2000000000").exists(), "stale temporary files are cleaned");
    let meta: Value = serde_json::from_slice(&std::fs::read(run_dir.join("ckpt-0.json")).unwrap()).unwrap();
    assert_eq!(meta["seed"], 1);

    // A directory an earlier build let two runs write into: eval and resume refuse to pick.
    let other = dir.path().join("other");
    run_ok(&tiny(&other, &["--seed", "2"]));
    let mut later: Value = serde_json::from_slice(&std::fs::read(other.join("ckpt-0.json")).unwrap()).unwrap();
    later["iteration"] = 5.into();
    later["tensors"] = "ckpt-5.safetensors".into();
    std::fs::write(run_dir.join("ckpt-5.json"), serde_json::to_vec(&later).unwrap()).unwrap();
    std::fs::copy(other.join("ckpt-0.safetensors"), run_dir.join("ckpt-5.safetensors")).unwrap();
    let r = run_dir.display().to_string();
    let o = nrseg_train(&["eval", "--checkpoint", &r, "--split", "val", "--workers", "1"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("more than one run") && stderr(&o).contains("ckpt-5.json"), "{}", stderr(&o));
    let o = nrseg_train(&["train", "--resume", &r, "--quiet"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
}

/// `write_manifest`'s PerLDiff manifest of scene-9004 with row `i` changed by `edit(i, row)`.
fn edited_manifest(path: &Path, edit: impl Fn(usize, &mut manifest::ManifestRow)) {
    write_manifest("perldiff", &["scene-9004"], path);
    let m = manifest::read(path).unwrap();
    let mut rows = m.rows;
    for (i, r) in rows.iter_mut().enumerate() {
        edit(i, r);
    }
    manifest::write(path, &rows, &m.metadata).unwrap();
}

/// [`tiny`] with `--manifest m`; the fixture's manifests render val scenes, which the
/// supervised task evaluates on (the paper's overlap).
fn with_manifest(out: &Path, m: &Path, extra: &[&str]) -> Vec<String> {
    tiny(out, &[&["--manifest", m.to_str().unwrap(), "--protocol", "paper"][..], extra].concat())
}

// Cases 9 and 13 (0-row and all-failed manifests).
#[test]
fn manifests_with_values_out_of_range_are_refused_and_ones_giving_no_frame_are_warned_about() {
    let dir = tempfile::tempdir().unwrap();
    let nan = dir.path().join("nan.parquet");
    edited_manifest(&nan, |i, r| {
        if i % 3 == 1 {
            r.r = Some(f64::NAN);
        }
    });
    let over = dir.path().join("over.parquet");
    edited_manifest(&over, |_, r| r.r = Some(1.5));
    for m in [&nan, &over] {
        let o = run(&with_manifest(&dir.path().join("r"), m, &[]));
        assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
        assert!(stderr(&o).contains("column `r`") && stderr(&o).contains("--allow-invalid"), "{}", stderr(&o));
    }
    let o = run_ok(&with_manifest(&dir.path().join("lenient"), &nan, &["--allow-invalid", "--json"]));
    let summary: Value = serde_json::from_slice(&o.stdout).unwrap();
    let rows = manifest::read_with(&nan, manifest::InvalidRows::Drop).unwrap();
    assert_eq!(summary["synthetic_frames"].as_u64(), Some(rows.rows.len() as u64));
    assert!(rows.dropped_invalid > 0 && !rows.rows.is_empty());

    let failed = dir.path().join("failed.parquet");
    edited_manifest(&failed, |_, r| {
        r.status = "error".into();
        r.r = None;
    });
    let empty = dir.path().join("empty.parquet");
    write_manifest("perldiff", &[], &empty);
    for m in [&failed, &empty] {
        let o = run_ok(&with_manifest(&dir.path().join(m.file_stem().unwrap()), m, &[]));
        assert!(stderr(&o).contains("gives no synthetic frame"), "{}", stderr(&o));
    }
}

// Case 4: the trainer reads images under the recorded canonical root, and refuses a decoy that
// only matches the recorded relative root from its own working directory.
#[test]
fn images_are_read_under_the_recorded_root_never_a_decoy_in_the_working_directory() {
    let dir = tempfile::tempdir().unwrap();
    let shared = pgcm::world::World::default_root(nrseg_fixtures::shared_world(), "perldiff", "");
    let m = dir.path().join("rel.parquet");
    write_manifest("perldiff", &["scene-9004"], &m);
    let scored = manifest::read(&m).unwrap();
    // What a run scored from a working directory holding `w/perldiff` records.
    let relative = |canonical: &Path, out: &Path| {
        let mut rows = scored.rows.clone();
        for c in rows.iter_mut().flat_map(|r| &mut r.cameras) {
            c.image = c.image.replace(&shared.display().to_string(), "w/perldiff");
        }
        let world = pgcm::world::World::new("perldiff", "", "w/perldiff".into(), None, None).unwrap();
        let paths = nrseg_schemas::roots::RecordedPaths {
            cwd: Some("/elsewhere".into()),
            dataroot: nrseg_schemas::roots::RecordedDir::default(),
            worlds: vec![nrseg_schemas::roots::RecordedWorld {
                world: "perldiff".into(),
                variant: String::new(),
                root: nrseg_schemas::roots::RecordedDir {
                    given: "w/perldiff".into(),
                    canonical: Some(canonical.to_path_buf()),
                },
            }],
            model: None,
            labels: None,
        };
        let meta = [
            ("pgcm.world".to_owned(), serde_json::to_string(&world).unwrap()),
            ("pgcm.paths".to_owned(), serde_json::to_string(&paths).unwrap()),
        ];
        manifest::write(out, &rows, &meta.into_iter().collect()).unwrap();
    };
    let (good, gone) = (dir.path().join("good.parquet"), dir.path().join("gone.parquet"));
    relative(&shared, &good);
    relative(Path::new("/nonexistent/perldiff"), &gone);

    // Read from here (no `w/perldiff` in this working directory): every image under the
    // recorded canonical root.
    let index =
        nrseg_schemas::nuscenes::index::NuScenesIndex::load(nrseg_fixtures::shared_world(), nrseg_fixtures::VERSION)
            .unwrap();
    let set = nrseg::data::manifest::SyntheticSet::load(
        std::slice::from_ref(&good),
        &nrseg::data::manifest::LoadOptions::min_r(0.0),
        &index,
    )
    .unwrap();
    assert_eq!(set.frames.len(), 10);
    for image in set.frames.iter().flat_map(|f| &f.choices[0].images) {
        assert!(image.starts_with(&shared) && image.is_file(), "{}", image.display());
    }

    // A working directory with a decoy `w/perldiff`: used by no run.
    let here = dir.path().join("cwd");
    std::fs::create_dir_all(here.join("w")).unwrap();
    std::os::unix::fs::symlink(nrseg_fixtures::shared_world().join("worlds/magicdrive"), here.join("w/perldiff"))
        .unwrap();
    let args =
        |manifest: &Path, extra: &[&str]| with_manifest(&here.join(manifest.file_stem().unwrap()), manifest, extra);
    let in_here = |a: Vec<String>| nrseg_train_in(&here, &a.iter().map(String::as_str).collect::<Vec<_>>());
    let o = in_here(args(&good, &["--json"]));
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let o = in_here(args(&gone, &[]));
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains("/nonexistent/perldiff") && e.contains(&here.join("w/perldiff").display().to_string()), "{e}");
    let rebase = format!("/nonexistent/perldiff={}", shared.display());
    let o = in_here(args(&gone, &["--rebase", &rebase, "--json"]));
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let s: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(s["synthetic_frames"], 10);
}

// Second probe, F2, F3, F10: a directory in use is locked, temporary files of live writers or
// other tools are kept, and an earlier run's log alone still counts as another run.
#[test]
fn a_locked_directory_is_refused_live_temporaries_are_kept_and_a_lone_log_is_another_run() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    std::fs::create_dir(&run_dir).unwrap();
    // F3: this test process is alive; `.tmpAAAAAA` is the name other tools' atomic writes use.
    let live = run_dir.join(format!(".ckpt-1.safetensors.tmp-{}", std::process::id()));
    let foreign = run_dir.join(".tmpAAAAAA");
    std::fs::write(&live, "being written").unwrap();
    std::fs::write(&foreign, "another tool's").unwrap();
    // Third probe: this tool's atomic-write temporaries of a dead pid go once they are old; a
    // young one may be a writer's on another host, and stays.
    let young = run_dir.join(".nrseg-tmp-2000000000-young");
    let old = run_dir.join(".nrseg-tmp-2000000000-old0");
    std::fs::write(&young, "being written elsewhere").unwrap();
    std::fs::write(&old, "left by a killed run").unwrap();
    let hour_ago = std::time::SystemTime::now() - std::time::Duration::from_hours(1);
    std::fs::File::options().write(true).open(&old).unwrap().set_modified(hour_ago).unwrap();
    run_ok(&tiny(&run_dir, &[]));
    assert!(live.exists() && foreign.exists(), "temporary files of a live writer or another tool stay");
    assert!(young.exists() && !old.exists(), "only the old temporary of a dead writer is removed");

    // F2: while another run holds the directory, neither a run nor an --overwrite goes ahead.
    let held = nrseg_schemas::run_lock::RunLock::acquire_dir(&run_dir).unwrap();
    for extra in [&["--seed", "3"][..], &["--overwrite"][..]] {
        let o = run(&tiny(&run_dir, extra));
        assert_eq!(o.status.code(), Some(2), "{extra:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(&format!("pid {}", std::process::id())), "names the holder: {}", stderr(&o));
        // Third probe, G: the directory is named, not a `DIR/run` that does not exist.
        assert!(!stderr(&o).contains(&format!("{}/run ", run_dir.display())), "{}", stderr(&o));
        assert!(run_dir.join("ckpt-0.json").exists(), "the running run's files stay");
    }
    drop(held);

    // F10: an earlier run's train.jsonl (or summary.json) alone is another run's output.
    for name in ["train.jsonl", "summary.json"] {
        let lone = dir.path().join(format!("lone-{name}"));
        std::fs::create_dir(&lone).unwrap();
        std::fs::write(lone.join(name), "{}\n").unwrap();
        let o = run(&tiny(&lone, &[]));
        assert_eq!(o.status.code(), Some(2), "{name}: {}", stderr(&o));
        assert!(stderr(&o).contains(name) && stderr(&o).contains("--overwrite"), "{}", stderr(&o));
        assert_eq!(std::fs::read_to_string(lone.join(name)).unwrap(), "{}\n", "kept");
        run_ok(&tiny(&lone, &["--overwrite"]));
    }
}

// Second probe, F4: reads count the bytes read, not the size a file records, and a checkpoint's
// tensors have a stated bound.
#[test]
fn pseudo_files_and_oversized_checkpoint_tensors_are_refused_by_the_bytes_read() {
    let dir = tempfile::tempdir().unwrap();
    // /proc/self/pagemap records 0 bytes and never ends: refused after one byte, not read on.
    for flag in ["--pretrained", "--splits-file"] {
        let o = run_within(&tiny(&dir.path().join(flag.trim_start_matches('-')), &[flag, "/proc/self/pagemap"]), 120);
        // Third probe, E: both are refusals (2), as docs/training.md's exit codes say.
        assert_eq!(o.status.code(), Some(2), "{flag}: {}", stderr(&o));
        // Refused before a read: the kernel refuses reads of fewer than 8 bytes of pagemap
        // (EINVAL), which passed for an OS error (exit 1) where a checkpoint was read.
        let e = stderr(&o);
        assert!(e.contains("pagemap") && e.contains("pseudo-file"), "{flag}: {e}");
    }
    // Fourth probe: a checkpoint named through a link to pagemap exited 1.
    let link = dir.path().join("ckpt-link.json");
    std::os::unix::fs::symlink("/proc/self/pagemap", &link).unwrap();
    let l = link.display().to_string();
    let o = run_within(&["eval", "--checkpoint", &l, "--split", "val", "--workers", "1"].map(String::from), 120);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("pseudo-file"), "{}", stderr(&o));
    // A (sparse) tensor file past the 4 GiB bound is refused before it is read.
    let run_dir = dir.path().join("run");
    run_ok(&tiny(&run_dir, &[]));
    let tensors = std::fs::OpenOptions::new().write(true).open(run_dir.join("ckpt-0.safetensors")).unwrap();
    tensors.set_len(nrseg::checkpoint::MAX_TENSOR_BYTES + 1).unwrap();
    let r = run_dir.display().to_string();
    let eval = |checkpoint: &str| {
        run_within(&["eval", "--checkpoint", checkpoint, "--split", "val", "--workers", "1"].map(String::from), 120)
    };
    // A checkpoint file over its bound is refused, exit 2 (docs/training.md, "Exit codes").
    let o = eval(&r);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("ckpt-0.safetensors") && stderr(&o).contains("more than"), "{}", stderr(&o));
    // Third probe, E: so are a checkpoint JSON over its bound and a FIFO in place of one.
    let json = run_dir.join("ckpt-0.json");
    std::fs::OpenOptions::new()
        .write(true)
        .open(&json)
        .unwrap()
        .set_len(nrseg::run_dir::MAX_SETTINGS_BYTES + 1)
        .unwrap();
    let o = eval(json.to_str().unwrap());
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("ckpt-0.json") && stderr(&o).contains("more than"), "{}", stderr(&o));
    let fifo = dir.path().join("fifo.json");
    assert!(std::process::Command::new("mkfifo").arg(&fifo).status().unwrap().success());
    let o = eval(fifo.to_str().unwrap());
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("fifo.json") && stderr(&o).contains("not a regular file"), "{}", stderr(&o));
}

// Second probe, F5 and F7: sizes and rates out of their range are refused naming the flag.
#[test]
fn sizes_and_rates_out_of_range_are_refused_naming_the_flag() {
    let dir = tempfile::tempdir().unwrap();
    let cases: &[(&str, &str, &str)] = &[
        ("--min-r", "nan", "--min-r"),
        ("--min-r", "5", "--min-r"),
        ("--min-r", "-0.5", "--min-r"),
        ("--min-r", "inf", "--min-r"),
        ("--lr", "nan", "--lr"),
        ("--lr", "0", "--lr"),
        ("--ema-momentum", "7", "--ema-momentum"),
        ("--grad-clip", "nan", "--grad-clip"),
        ("--grad-clip", "0", "--grad-clip"),
        ("--batch", "100000", "--batch"),
        ("--image-size", "32000x32000", "image_size"),
        // Third probe, B: rates and weights without a bound (1e300 trained to non-finite
        // parameters that were saved, and the run exited 0), and counts that overflow.
        ("--lr", "1e300", "--lr"),
        ("--lr-power", "nan", "--lr-power"),
        ("--lr-power", "-1", "--lr-power"),
        ("--weight-decay", "nan", "--weight-decay"),
        ("--weight-decay", "1e300", "--weight-decay"),
        ("--beta-max", "1e300", "--beta-max"),
        ("--lambda-temporal", "1e300", "--lambda-temporal"),
        ("--lambda-pv", "inf", "--lambda-pv"),
        ("--lambda-evidential-target", "1e300", "--lambda-evidential-target"),
        ("--r-min", "5", "--r-min"),
        ("--r-min", "nan", "--r-min"),
        ("--r-min", "0", "--r-min"),
        ("--random-epochs", "18446744073709551615", "--random-epochs"),
        // Fourth probe: a run of no step wrote an untrained ckpt-0 and exited 0.
        ("--iterations", "0", "--stop-at 0"),
    ];
    for (k, (flag, value, named)) in cases.iter().enumerate() {
        let out = dir.path().join(k.to_string());
        // `tiny` gives --image-size and --batch already: their value is replaced, not repeated
        // (clap refuses a repeated flag, which would pass this test for the wrong reason).
        let mut args = tiny(&out, &[]);
        match args.iter().position(|a| a == flag) {
            Some(i) => args[i + 1] = (*value).to_owned(),
            // `=`: clap would read `-0.5` as a flag.
            None => args.push(format!("{flag}={value}")),
        }
        let o = run_within(&args, 120);
        assert_eq!(o.status.code(), Some(2), "{flag} {value}: {}", stderr(&o));
        assert!(stderr(&o).contains(named), "{flag} {value}: {}", stderr(&o));
        assert!(!out.join("ckpt-0.json").exists(), "{flag} {value}: nothing trained");
    }
}

// Third probe, A and B: the settings a checkpoint records are checked as the flags that set
// them, so a hand-edited grid or rate is refused (exit 2) before anything is allocated.
#[test]
fn a_checkpoints_recorded_settings_are_checked_as_its_flags() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    run_ok(&tiny(&run_dir, &[]));
    let json = run_dir.join("ckpt-0.json");
    let original: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let cases: &[(&str, serde_json::Value, &str)] = &[
        ("/settings/model/voxels/grid/size", serde_json::json!(1_000_000_000u64), "cells a side"),
        ("/settings/lr/lr", serde_json::json!(1e300), "--lr"),
        // Fourth probe: no flag sets the augmentation's parts, so only this check bounds them.
        ("/settings/augment/rotation_deg", serde_json::json!(1e300), "augment.rotation_deg"),
        ("/settings/augment/bottom_crop", serde_json::json!([0.5, 0.2]), "augment.bottom_crop"),
    ];
    for (pointer, value, named) in cases {
        let mut edited = original.clone();
        *edited.pointer_mut(pointer).unwrap_or_else(|| panic!("a checkpoint has {pointer}")) = value.clone();
        std::fs::write(&json, serde_json::to_vec(&edited).unwrap()).unwrap();
        let j = json.display().to_string();
        let o = run_within(&["eval", "--checkpoint", &j, "--split", "val", "--workers", "1"].map(String::from), 120);
        assert_eq!(o.status.code(), Some(2), "{pointer}: {}", stderr(&o));
        assert!(stderr(&o).contains("ckpt-0.json") && stderr(&o).contains(named), "{}", stderr(&o));
    }
}

// Fourth probe: error chains repeated their cause (`{path}: {source}` printed, then the source
// again by anyhow's `{:#}`).
#[test]
fn an_error_names_each_cause_once() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("ckpt-9.json").display().to_string();
    let o = run_within(&["eval", "--checkpoint", &missing, "--split", "val"].map(String::from), 60);
    assert_ne!(o.status.code(), Some(0));
    let e = stderr(&o);
    assert!(e.contains("ckpt-9.json"), "{e}");
    assert_eq!(e.matches("os error 2").count(), 1, "{e}");
}
