//! `pgcm-score` against a hostile user: concurrent runs, hostile maps and tables, special
//! output paths, degenerate inputs, duplicate tokens, manifests from other writers. Each test
//! checks the exit code, the message, and that no row already done is lost.

use std::collections::BTreeMap;
use std::os::unix::ffi::OsStrExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use nrseg_fixtures::{VERSION, segmenter_model, shared_world};
use nrseg_schemas::manifest::{self, CameraScore, ManifestRow};
use nrseg_schemas::nuscenes::index::NuScenesIndex;
use serde_json::Value;

/// A copy of the fixture's tables, maps and splits (no images: the world root stays shared) that
/// a test may break.
fn copy_dataset() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    nrseg_fixtures::copy_tables_into(dir.path()).unwrap();
    dir
}

fn edit_json(path: &Path, f: impl FnOnce(&mut Value)) {
    let mut v: Value = serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(path, serde_json::to_vec(&v).unwrap()).unwrap();
}

fn table(root: &Path, name: &str) -> PathBuf {
    root.join(VERSION).join(format!("{name}.json"))
}

/// `pgcm-score` on `dataroot` scoring the shared PerLDiff world with the fixture segmenter.
fn score(dataroot: &Path, out: &Path, extra: &[&str]) -> Output {
    score_world(dataroot, &shared_world().join("worlds/perldiff"), out, extra)
}

/// [`score`] with the PerLDiff images under `root`.
fn score_world(dataroot: &Path, root: &Path, out: &Path, extra: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pgcm-score"))
        .args(["--dataroot", dataroot.to_str().unwrap(), "--version", VERSION, "--quiet"])
        .args(["--world", "perldiff", "--world-root", root.to_str().unwrap()])
        .args(["--model", segmenter_model().to_str().unwrap(), "--workers", "2", "--threads", "1"])
        // The fixture segmenter at the scoring size: these tests are about inputs, not M_s.
        .args(["--preprocess", "direct", "--input-size", "384x256"])
        .args(["--out", out.to_str().unwrap()])
        .args(extra)
        .output()
        .unwrap()
}

fn pgcm(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pgcm-score")).args(args).output().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The frames of the default (`val`) split of the fixture world.
fn val_frames() -> usize {
    let index = NuScenesIndex::load(shared_world(), VERSION).unwrap();
    let splits = nrseg_schemas::splits::SplitsFile::for_dataset(shared_world(), None).unwrap();
    let val = &splits.splits.val;
    index.scenes().iter().filter(|s| val.contains(&s.name)).map(|s| index.scene_samples(s).len()).sum()
}

fn manifest_row(i: usize) -> ManifestRow {
    ManifestRow {
        world: "perldiff".into(),
        sample_token: format!("{i:032x}"),
        cameras: vec![CameraScore::default(); 6],
        r: Some(0.5),
        status: "ok".into(),
        ..ManifestRow::default()
    }
}

// 1. Concurrent runs.
#[test]
fn a_second_run_on_a_locked_output_exits_2_naming_the_holder_and_touches_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("s.parquet");
    manifest::write(&out, &[manifest_row(1)], &BTreeMap::new()).unwrap();
    let journal = pgcm::pipeline::journal::journal_path(&out);
    std::fs::write(&journal, serde_json::to_string(&manifest_row(2)).unwrap() + "\n").unwrap();
    let (before, journal_before) = (std::fs::read(&out).unwrap(), std::fs::read(&journal).unwrap());
    // This test process plays the first run: it holds the output's lock.
    let held = pgcm::pipeline::lock::RunLock::acquire(&out).unwrap();
    for extra in [&["--resume"][..], &[]] {
        let o = score(shared_world(), &out, extra);
        assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
        let e = stderr(&o);
        assert!(e.contains(&format!("pid {}", std::process::id())) && e.contains("s.parquet"), "{e}");
        assert_eq!(std::fs::read(&out).unwrap(), before, "the holder's manifest is untouched");
        assert_eq!(std::fs::read(&journal).unwrap(), journal_before, "the holder's journal is not truncated");
    }
    drop(held);
    // Third probe, D: once the lock is free, a run without --resume still keeps the journal's
    // rows of the interrupted run: it is refused, naming the journal.
    let o = score(shared_world(), &out, &["--limit", "1"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains(".s.parquet.journal.jsonl") && e.contains("1 row(s)") && e.contains("--resume"), "{e}");
    assert_eq!(std::fs::read(&journal).unwrap(), journal_before, "the journal is kept");
    assert_eq!(std::fs::read(&out).unwrap(), before);
    std::fs::remove_file(&journal).unwrap();
    let o = score(shared_world(), &out, &["--limit", "1"]);
    assert_eq!(o.status.code(), Some(0), "with the journal removed the run goes ahead: {}", stderr(&o));
    assert!(!pgcm::pipeline::lock::lock_path(&out).exists() && !journal.exists());
}

// 1. Concurrent runs, both real processes: the second refuses while the first is scoring.
#[test]
fn a_second_scorer_process_is_refused_while_the_first_is_scoring() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("s.parquet");
    let journal = pgcm::pipeline::journal::journal_path(&out);
    // NRSeg's 1536x1024 on one thread: slow enough to still be running when the second starts.
    let mut first = Command::new(env!("CARGO_BIN_EXE_pgcm-score"))
        .args(["--dataroot", shared_world().to_str().unwrap(), "--version", VERSION, "--quiet"])
        .args(["--world", "perldiff", "--model", segmenter_model().to_str().unwrap(), "--workers", "1"])
        .args(["--threads", "1", "--out", out.to_str().unwrap()])
        .spawn()
        .unwrap();
    let start = std::time::Instant::now();
    while std::fs::read_to_string(&journal).map_or(0, |s| s.lines().count()) < 2 {
        assert!(first.try_wait().unwrap().is_none(), "the first run ended before it journalled a frame");
        assert!(start.elapsed() < std::time::Duration::from_mins(2), "no progress");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let o = score(shared_world(), &out, &["--resume"]);
    let still_running = first.try_wait().unwrap().is_none();
    first.kill().unwrap();
    first.wait().unwrap();
    assert!(still_running, "the first run finished too early for this test to mean anything");
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains(&format!("pid {}", first.id())), "the holder is named: {e}");
    assert!(!out.exists(), "the refused run wrote no manifest");
    assert!(journal.exists(), "the refused run left the holder's journal alone");
}

// 2. Hostile map coordinates; 8. identity of frame-level error rows.
#[test]
fn a_map_node_at_1e30_fails_the_frames_of_its_city_only_and_they_keep_their_identity() {
    let d = copy_dataset();
    let mut victim = String::new();
    edit_json(&d.path().join("maps/expansion/boston-seaport.json"), |m| {
        let node = &mut m["node"][0];
        victim = node["token"].as_str().unwrap().to_owned();
        node["x"] = 1e30.into();
    });
    let out = d.path().join("s.parquet");
    let o = score(d.path(), &out, &[]);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(!e.contains("panicked") && !e.contains('\x1b'), "no panic, no colour codes in a redirected log: {e}");
    let rows = manifest::read(&out).unwrap().rows;
    assert_eq!(rows.len(), val_frames(), "every frame has its row");
    let (failed, ok): (Vec<&ManifestRow>, Vec<&ManifestRow>) = rows.iter().partition(|r| r.status == "error");
    assert!(!failed.is_empty() && !ok.is_empty());
    for r in &failed {
        assert_eq!(r.location, "boston-seaport");
        let msg = r.error.as_deref().unwrap();
        assert!(msg.contains(&victim) && msg.contains("boston-seaport.json") && msg.contains("outside"), "{msg}");
        assert!(!r.scene_name.is_empty() && !r.scene_token.is_empty() && r.timestamp > 0, "{r:?}");
        for c in &r.cameras {
            assert!(
                c.sample_data_token.len() == 32
                    && std::path::Path::new(&c.image).extension().is_some_and(|e| e == "png"),
                "{c:?}"
            );
        }
    }
    assert!(ok.iter().all(|r| r.location != "boston-seaport" && r.r.is_some()));
}

// 3. Special output paths.
#[test]
fn an_output_that_is_a_device_a_symlink_or_a_directory_is_refused_at_start_up() {
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("kept.parquet");
    manifest::write(&target, &[manifest_row(1)], &BTreeMap::new()).unwrap();
    let link = dir.path().join("link.parquet");
    std::os::unix::fs::symlink(&target, &link).unwrap();
    for (out, what) in
        [(Path::new("/dev/null"), "not a regular file"), (link.as_path(), "symbolic link"), (dir.path(), "directory")]
    {
        let o = score(shared_world(), out, &[]);
        assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
        assert!(stderr(&o).contains(what) && stderr(&o).contains(&out.display().to_string()), "{}", stderr(&o));
    }
    assert!(std::fs::symlink_metadata(&link).unwrap().file_type().is_symlink());
    assert_eq!(manifest::read(&target).unwrap().rows, [manifest_row(1)], "the link's target is untouched");
    let o = score(shared_world(), &target, &["--shard", "0/2"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("not a directory"), "{}", stderr(&o));
}

// 4. Degenerate inputs.
#[test]
fn a_zero_quaternion_or_an_ego_pose_at_1e30_is_refused_at_load_naming_the_record() {
    let d = copy_dataset();
    let mut cal = String::new();
    edit_json(&table(d.path(), "calibrated_sensor"), |v| {
        cal = v[0]["token"].as_str().unwrap().to_owned();
        v[0]["rotation"] = serde_json::json!([0.0, 0.0, 0.0, 0.0]);
    });
    let o = score(d.path(), &d.path().join("s.parquet"), &[]);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("calibrated_sensor") && e.contains(&cal) && e.contains("rotation"), "{e}");
    assert!(!d.path().join("s.parquet").exists());

    let d = copy_dataset();
    let mut pose = String::new();
    edit_json(&table(d.path(), "ego_pose"), |v| {
        pose = v[0]["token"].as_str().unwrap().to_owned();
        v[0]["translation"] = serde_json::json!([1e30, 0.0, 0.0]);
    });
    let e = NuScenesIndex::load(d.path(), VERSION).unwrap_err().to_string();
    assert!(e.contains("ego_pose") && e.contains(&pose) && e.contains("translation"), "{e}");
}

// 5. Duplicate tokens.
#[test]
fn a_duplicated_token_with_a_different_record_is_refused_and_an_identical_copy_is_not() {
    let d = copy_dataset();
    let mut token = String::new();
    edit_json(&table(d.path(), "calibrated_sensor"), |v| {
        let mut copy = v[0].clone();
        token = copy["token"].as_str().unwrap().to_owned();
        copy["translation"][0] = (copy["translation"][0].as_f64().unwrap() + 0.5).into();
        v.as_array_mut().unwrap().push(copy);
    });
    let o = score(d.path(), &d.path().join("s.parquet"), &[]);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("calibrated_sensor") && e.contains(&token) && e.contains("twice"), "{e}");

    let d = copy_dataset();
    edit_json(&table(d.path(), "sensor"), |v| {
        let copy = v[0].clone();
        v.as_array_mut().unwrap().push(copy);
    });
    let original = NuScenesIndex::load(shared_world(), VERSION).unwrap();
    let index = NuScenesIndex::load(d.path(), VERSION).unwrap();
    assert_eq!(index.key_frame_count(), original.key_frame_count());
}

// 7. Combining manifests: duplicates and incomplete shard sets.
#[test]
fn summary_and_filter_refuse_repeated_frames_and_warn_about_missing_shards() {
    let dir = tempfile::tempdir().unwrap();
    let shards = dir.path().join("run");
    manifest::write(&shards.join("shard-0000-of-0003.parquet"), &[manifest_row(0)], &BTreeMap::new()).unwrap();
    manifest::write(&shards.join("shard-0002-of-0003.parquet"), &[manifest_row(2)], &BTreeMap::new()).unwrap();
    let run = shards.to_str().unwrap();
    let o = pgcm(&["summary", "--json", run]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stderr(&o).contains("2 of 3 shards") && stderr(&o).contains("missing: 1"), "{}", stderr(&o));

    let kept = dir.path().join("kept.parquet");
    let o = pgcm(&["filter", run, run, "--min-r", "0", "--out", kept.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("given twice") && stderr(&o).contains("--dedupe"), "{}", stderr(&o));
    assert!(!kept.exists(), "no training manifest with repeated frames");
    let o = pgcm(&["filter", run, run, "--min-r", "0", "--out", kept.to_str().unwrap(), "--dedupe"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(manifest::read(&kept).unwrap().rows, [manifest_row(0), manifest_row(2)]);
    // Third probe, G: an --out that is an input, or lies in an input directory, is refused and
    // the input left as it was (the filtered rows replaced it, or joined the shards).
    let shard = shards.join("shard-0000-of-0003.parquet");
    let before = std::fs::read(&shard).unwrap();
    let inside = shards.join("kept.parquet");
    for (inputs, out, named) in [
        (vec![shard.to_str().unwrap()], &shard, "is the input"),
        (vec![kept.to_str().unwrap()], &kept, "is the input"),
        (vec![run], &inside, "input directory"),
    ] {
        let kept_before = std::fs::read(&kept).unwrap();
        let o = pgcm(&[&["filter"], &inputs[..], &["--min-r", "0.9", "--out", out.to_str().unwrap()]].concat());
        assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
        assert!(stderr(&o).contains(named), "{}", stderr(&o));
        assert_eq!(std::fs::read(&kept).unwrap(), kept_before);
    }
    assert_eq!(std::fs::read(&shard).unwrap(), before);
    assert!(!inside.exists());

    let summary = |extra: &[&str]| pgcm(&[&["summary", "--json", run, kept.to_str().unwrap()], extra].concat());
    let o = summary(&[]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains(&format!("{:032x}", 0)) && stderr(&o).contains("kept.parquet"), "{}", stderr(&o));
    let o = summary(&["--dedupe"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let stats: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(stats[0]["frames"], 2, "each frame counted once");

    // Third probe, G: a manifest without rows is said to be one, not summarised silently.
    let empty = dir.path().join("empty.parquet");
    manifest::write(&empty, &[], &BTreeMap::new()).unwrap();
    let o = pgcm(&["summary", "--json", empty.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stderr(&o).contains("empty.parquet hold(s) no rows"), "{}", stderr(&o));
}

// 9. The smaller items.
#[test]
fn smaller_hardening_items_hold() {
    let dir = tempfile::tempdir().unwrap();
    let m = dir.path().join("m.parquet");
    manifest::write(&m, &[manifest_row(1)], &BTreeMap::new()).unwrap();

    // `summary --json | head`: a closed stdout ends quietly.
    let mut child = Command::new(env!("CARGO_BIN_EXE_pgcm-score"))
        .args(["summary", "--json", m.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));

    // A cause is printed once.
    let missing = dir.path().join("nowhere.parquet");
    let o = pgcm(&["summary", missing.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert_eq!(stderr(&o).matches("No such file").count(), 1, "{}", stderr(&o));

    // --score-size is bounded; --model naming a directory says so.
    let o = score(shared_world(), &dir.path().join("s.parquet"), &["--score-size", "100000x100000"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("at most 1440000"), "{}", stderr(&o));
    let root = shared_world().join("worlds/perldiff");
    let o = pgcm(&[
        "--dataroot",
        shared_world().to_str().unwrap(),
        "--version",
        VERSION,
        "--world",
        "perldiff",
        "--world-root",
        root.to_str().unwrap(),
        "--model",
        dir.path().to_str().unwrap(),
        "--out",
        dir.path().join("s.parquet").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(3), "{}", stderr(&o));
    assert!(stderr(&o).contains("is a directory"), "{}", stderr(&o));

    // A directory where an image should be is called that, not "missing"; the first frame of the
    // run is scored from a root holding only its images.
    let index = NuScenesIndex::load(shared_world(), VERSION).unwrap();
    let scene = first_val_scene(&index);
    let jobs = pgcm::pipeline::jobs::select(&index, Some(std::slice::from_ref(&scene)), None, Some(1));
    let world = dir.path().join("world");
    for (i, channel) in nrseg_schemas::nuscenes::CAMERAS.iter().enumerate() {
        let stem = nrseg_schemas::nuscenes::index::file_stem(&index.key_frame(jobs[0], channel).unwrap().filename);
        let rel = format!("samples/{channel}/{stem}.png");
        std::fs::create_dir_all(world.join(&rel).parent().unwrap()).unwrap();
        if i == 0 {
            std::fs::create_dir(world.join(&rel)).unwrap();
        } else {
            std::fs::copy(root.join(&rel), world.join(&rel)).unwrap();
        }
    }
    let o = score_world(shared_world(), &world, &dir.path().join("s.parquet"), &["--limit", "1"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let rows = manifest::read(&dir.path().join("s.parquet")).unwrap().rows;
    let e = rows[0].error.as_deref().unwrap();
    assert!(e.contains("CAM_FRONT") && e.contains("is a directory, not an image file"), "{e}");
    assert!(!e.contains("CAM_BACK"), "only the broken camera fails: {e}");
}

/// The name-first scene of the fixture's `val` split (the run's first frames come from it).
fn first_val_scene(index: &NuScenesIndex) -> String {
    let splits = nrseg_schemas::splits::SplitsFile::for_dataset(shared_world(), None).unwrap();
    let mut val: Vec<String> =
        index.scenes().iter().map(|s| s.name.clone()).filter(|n| splits.splits.val.contains(n)).collect();
    val.sort();
    val.remove(0)
}

// ---------------------------------------------------------------------------------------------
// Second round (issue 23): nothing deleted or replaced that the user did not name, paths that
// cannot escape, values that are range-checked, runs that cannot mix.

/// `pgcm-score` with `args`, run in `cwd`.
fn pgcm_in(cwd: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pgcm-score")).args(args).current_dir(cwd).output().unwrap()
}

/// `pgcm-score report MANIFEST --dataroot <fixture> --out OUT` (more flags in `extra`) in `cwd`.
fn report_in(cwd: &Path, manifest: &Path, out: &str, extra: &[&str]) -> Output {
    let dataroot = shared_world().display().to_string();
    let m = manifest.display().to_string();
    pgcm_in(cwd, &[&["report", &m, "--dataroot", &dataroot, "--version", VERSION, "--out", out], extra].concat())
}

/// A world root holding only the six PerLDiff images of the run's first frame, under `dir`.
fn one_frame_root(dir: &Path) -> PathBuf {
    let index = NuScenesIndex::load(shared_world(), VERSION).unwrap();
    let scene = first_val_scene(&index);
    let jobs = pgcm::pipeline::jobs::select(&index, Some(std::slice::from_ref(&scene)), None, Some(1));
    let shared = shared_world().join("worlds/perldiff");
    for channel in nrseg_schemas::nuscenes::CAMERAS {
        let stem = nrseg_schemas::nuscenes::index::file_stem(&index.key_frame(jobs[0], channel).unwrap().filename);
        let rel = format!("samples/{channel}/{stem}.png");
        std::fs::create_dir_all(dir.join(&rel).parent().unwrap()).unwrap();
        std::fs::copy(shared.join(&rel), dir.join(&rel)).unwrap();
    }
    dir.to_path_buf()
}

/// Every regular file under `dir`, recursively.
fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let e = e.unwrap();
            if e.file_type().unwrap().is_dir() {
                stack.push(e.path());
            } else {
                out.push(e.path());
            }
        }
    }
    out.sort();
    out
}

fn write_rows(path: &Path, rows: &[ManifestRow]) {
    let meta = BTreeMap::from([("pgcm.schema_version".to_owned(), "1".to_owned())]);
    manifest::write(path, rows, &meta).unwrap();
}

// Case 1 (and 14: `--out .` in an empty folder).
#[test]
fn report_out_never_empties_a_folder_it_did_not_write_and_replaces_only_its_own_files() {
    let dir = tempfile::tempdir().unwrap();
    let m = dir.path().join("m.parquet");
    write_rows(&m, &[manifest_row(1), manifest_row(2)]);
    let no_gallery = ["--worst", "0", "--random", "0"];

    // A folder that merely holds a file called report.json, among others, is not emptied.
    let results = dir.path().join("results");
    std::fs::create_dir_all(results.join("sub")).unwrap();
    for f in ["report.json", "notes.txt", "sub/data.csv"] {
        std::fs::write(results.join(f), f).unwrap();
    }
    let o = report_in(dir.path(), &m, results.to_str().unwrap(), &no_gallery);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains(".pgcm-report.json") && stderr(&o).contains("results"), "{}", stderr(&o));
    for f in ["report.json", "notes.txt", "sub/data.csv"] {
        assert_eq!(std::fs::read_to_string(results.join(f)).unwrap(), f, "{f} is untouched");
    }

    // `--out .` in the folder holding the input manifest and a report.json: refused, nothing lost.
    let work = dir.path().join("work");
    std::fs::create_dir(&work).unwrap();
    std::fs::copy(&m, work.join("m.parquet")).unwrap();
    std::fs::write(work.join("report.json"), "{}").unwrap();
    let o = report_in(&work, Path::new("m.parquet"), ".", &no_gallery);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(work.join("m.parquet").is_file() && work.join("report.json").is_file());
    assert_eq!(std::fs::read_dir(&work).unwrap().count(), 2, "nothing added either");

    // `--out .` in an empty folder is a new report; a second report there replaces only the
    // files the first one wrote (its marker lists them), and the user's file stays.
    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let o = report_in(&empty, &m, ".", &no_gallery);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(empty.join("index.html").is_file() && empty.join(".pgcm-report.json").is_file());
    let marker: Value = serde_json::from_slice(&std::fs::read(empty.join(".pgcm-report.json")).unwrap()).unwrap();
    assert!(marker["files"].as_array().unwrap().iter().any(|f| f == "report.json"), "{marker}");
    assert!(marker["run_id"].is_string());
    std::fs::write(empty.join("my-notes.txt"), "mine").unwrap();
    let o = report_in(&empty, &m, ".", &no_gallery);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(empty.join("my-notes.txt")).unwrap(), "mine");
    let marker2: Value = serde_json::from_slice(&std::fs::read(empty.join(".pgcm-report.json")).unwrap()).unwrap();
    assert_ne!(marker["run_id"], marker2["run_id"]);
    assert!(!files_under(&empty).iter().any(|p| p.to_string_lossy().contains(".staging-")), "no staging left");
}

// Case 3.
#[test]
fn save_trainids_names_from_flags_never_write_outside_the_directory() {
    let dir = tempfile::tempdir().unwrap();
    let root = one_frame_root(&dir.path().join("root"));
    let ids = dir.path().join("a/b/c/ids");
    let ids_s = ids.to_str().unwrap();
    let out = dir.path().join("s.parquet");
    let o = score_world(shared_world(), &root, &out, &["--limit", "1", "--variant", "..e", "--save-trainids", ids_s]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    // A world whose name is no safe file name, with a custom layout. (A name with a `/` is
    // refused outright: `sizes_and_grid_flags_out_of_range_are_refused_and_recorded_sizes_checked`.)
    let o = Command::new(env!("CARGO_BIN_EXE_pgcm-score"))
        .args(["--dataroot", shared_world().to_str().unwrap(), "--version", VERSION, "--quiet"])
        .args(["--world", ".evil *name", "--layout", "samples/{camera}/{basename}.png"])
        .args(["--world-root", root.to_str().unwrap(), "--geometry", "full"])
        .args(["--model", segmenter_model().to_str().unwrap(), "--workers", "1", "--threads", "1"])
        .args(["--preprocess", "direct", "--input-size", "384x256", "--limit", "1"])
        .args(["--save-trainids", ids_s, "--out", dir.path().join("t.parquet").to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let pngs: Vec<PathBuf> =
        files_under(dir.path()).into_iter().filter(|p| p.extension().is_some_and(|e| e == "png")).collect();
    let written: Vec<&PathBuf> = pngs.iter().filter(|p| !p.starts_with(&root)).collect();
    assert_eq!(written.len(), 12, "six trainId maps per run: {written:?}");
    for p in written {
        assert!(p.starts_with(&ids), "{} is outside {}", p.display(), ids.display());
        assert_eq!(p.strip_prefix(&ids).unwrap().components().count(), 3, "{}", p.display());
    }
    assert!(!ids.join(".evil *name").exists(), "the hidden, spaced name was made a safe one");
    // --save-trainids naming a file is refused before any work.
    let o = score_world(shared_world(), &root, &out, &["--limit", "1", "--save-trainids", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
}

proptest::proptest! {
    /// Whatever `--world` and `--variant` hold, a trainId map lands three levels under the
    /// directory, and nowhere else.
    #[test]
    fn a_trainid_path_stays_three_levels_under_its_directory(world in ".{0,40}", variant in ".{0,40}") {
        let dir = Path::new("/data/ids");
        let p = pgcm::pipeline::stages::trainid_path(dir, Some((&world, &variant)), "CAM_FRONT", "n008__CAM_FRONT__1");
        let rest = p.strip_prefix(dir).unwrap();
        proptest::prop_assert_eq!(rest.components().count(), 3, "{:?}", p);
        proptest::prop_assert!(rest.components().all(|c| matches!(c, std::path::Component::Normal(_))), "{:?}", p);
    }
}

/// A PNG of `w`x`h` black pixels at `path`.
fn black_png(path: &Path, w: u32, h: u32) {
    image::RgbImage::new(w, h).save(path).unwrap();
}

// Case 4: the report resolves world roots by their recorded canonical form, never against its
// own working directory.
#[test]
fn a_report_elsewhere_draws_the_recorded_world_and_refuses_a_decoy_under_the_same_relative_name() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let real = one_frame_root(&a.join("w/perldiff"));
    let out = a.join("s.parquet");
    let o = Command::new(env!("CARGO_BIN_EXE_pgcm-score"))
        .current_dir(&a)
        .args(["--dataroot", shared_world().to_str().unwrap(), "--version", VERSION, "--quiet"])
        .args(["--world", "perldiff", "--world-root", "w/perldiff", "--limit", "1"])
        .args(["--model", segmenter_model().to_str().unwrap(), "--workers", "1", "--threads", "1"])
        .args(["--preprocess", "direct", "--input-size", "384x256", "--out", "s.parquet"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let m = manifest::read(&out).unwrap();
    let paths: Value = serde_json::from_str(&m.metadata["pgcm.paths"]).unwrap();
    let canonical = real.canonicalize().unwrap();
    assert_eq!(paths["worlds"][0]["root"]["given"], "w/perldiff");
    assert_eq!(paths["worlds"][0]["root"]["canonical"], canonical.display().to_string());
    // A decoy under the same relative name in the report's working directory: black images.
    for f in files_under(&real) {
        let decoy = b.join("w/perldiff").join(f.strip_prefix(&real).unwrap());
        std::fs::create_dir_all(decoy.parent().unwrap()).unwrap();
        black_png(&decoy, 384, 256);
    }
    let recorded: Vec<Option<f64>> = m.rows[0].cameras.iter().map(|c| c.iou).collect();
    let drawn = |report: &Path| -> Vec<Option<f64>> {
        let json: Value = serde_json::from_slice(&std::fs::read(report.join("report.json")).unwrap()).unwrap();
        let cams = &json["worlds"][0]["worst"][0]["drawn"]["cameras"];
        cams.as_array().unwrap_or_else(|| panic!("{json}")).iter().map(|c| c["iou"].as_f64()).collect()
    };
    let o = report_in(&b, &out, "rep", &["--worst", "1", "--random", "0"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(drawn(&b.join("rep")), recorded, "the recorded world's images, not the decoy's");

    // The recorded root moved away: only the decoy matches here, and it is refused naming both.
    let moved = a.join("moved");
    std::fs::rename(a.join("w/perldiff"), &moved).unwrap();
    let o = report_in(&b, &out, "rep2", &["--worst", "1", "--random", "0"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains(&canonical.display().to_string()) && e.contains(&b.join("w/perldiff").display().to_string()),
        "{e}"
    );
    assert!(e.contains("--rebase"), "{e}");
    assert!(!b.join("rep2").exists(), "a refused report leaves no folder");
    // --rebase says where it went.
    let rebase = format!("{}={}", canonical.display(), moved.display());
    let o = report_in(&b, &out, "rep3", &["--worst", "1", "--random", "0", "--rebase", &rebase]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(drawn(&b.join("rep3")), recorded);
}

// Case 6.
#[test]
fn a_shard_count_beyond_the_bound_is_refused_and_readers_of_such_a_file_stay_bounded() {
    let dir = tempfile::tempdir().unwrap();
    let o = score(shared_world(), dir.path(), &["--shard", "1/99999999999"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("at most 10000"), "{}", stderr(&o));
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0, "nothing written");
    // A file named as such a shard (copied in by hand) is read as a plain manifest, quickly.
    let shards = dir.path().join("run");
    write_rows(&shards.join("shard-0001-of-99999999999.parquet"), &[manifest_row(1)]);
    write_rows(&shards.join("shard-0000-of-9000.parquet"), &[manifest_row(2)]);
    let start = std::time::Instant::now();
    let o = pgcm(&["summary", "--json", shards.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(start.elapsed() < std::time::Duration::from_secs(30));
    assert!(stderr(&o).contains("1 of 9000 shards") && stderr(&o).contains("and 8989 more"), "{}", stderr(&o));
    assert!(o.stderr.len() < 4000, "the warning is short: {} bytes", o.stderr.len());
}

// Case 8.
#[test]
fn thread_counts_and_a_drift_search_beyond_their_bounds_are_refused_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("s.parquet");
    let root = shared_world().join("worlds/perldiff");
    for (flags, says) in [
        (&["--workers", "100000"][..], "at most 256"),
        (&["--threads", "100000"], "at most 256"),
        (&["--workers", "0"], "at least 1"),
        (&["--drift", "--drift-range", "50,180"], "offsets on the coarse grid, at most 20000"),
    ] {
        let o = Command::new(env!("CARGO_BIN_EXE_pgcm-score"))
            .args(["--dataroot", shared_world().to_str().unwrap(), "--version", VERSION, "--quiet"])
            .args(["--world", "perldiff", "--world-root", root.to_str().unwrap()])
            .args(["--model", segmenter_model().to_str().unwrap(), "--out", out.to_str().unwrap()])
            .args(flags)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2), "{flags:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(says), "{flags:?}: {}", stderr(&o));
        assert!(!out.exists() && !pgcm::pipeline::lock::lock_path(&out).exists(), "no output, no lock");
    }
}

/// Rows 0..5 of `manifest_row`, with `bad` edits applied to rows 1 and 3.
fn rows_with(edit: impl Fn(&mut ManifestRow)) -> Vec<ManifestRow> {
    (0..5)
        .map(|i| {
            let mut r = manifest_row(i);
            if i % 2 == 1 {
                edit(&mut r);
            }
            r
        })
        .collect()
}

// Case 9 (and 13: NaN R in summary and filter).
#[test]
fn summary_filter_and_report_refuse_values_out_of_range_and_allow_invalid_drops_them() {
    let dir = tempfile::tempdir().unwrap();
    for (name, edit, column) in [
        ("r15", Box::new(|r: &mut ManifestRow| r.r = Some(1.5)) as Box<dyn Fn(&mut ManifestRow)>, "`r`"),
        ("rinf", Box::new(|r: &mut ManifestRow| r.r = Some(f64::INFINITY)), "`r`"),
        ("rnan", Box::new(|r: &mut ManifestRow| r.r = Some(f64::NAN)), "`r`"),
        ("rneg", Box::new(|r: &mut ManifestRow| r.r = Some(-0.3)), "`r`"),
        ("iou7", Box::new(|r: &mut ManifestRow| r.cameras[0].iou = Some(7.0)), "`cam_front_iou`"),
    ] {
        let m = dir.path().join(format!("{name}.parquet"));
        write_rows(&m, &rows_with(edit));
        let ms = m.to_str().unwrap();
        let kept = dir.path().join(format!("{name}-kept.parquet"));
        for o in [
            pgcm(&["summary", ms]),
            pgcm(&["filter", ms, "--min-r", "0.5", "--out", kept.to_str().unwrap()]),
            report_in(dir.path(), &m, dir.path().join(format!("{name}-rep")).to_str().unwrap(), &[]),
        ] {
            assert_eq!(o.status.code(), Some(2), "{name}: {}", stderr(&o));
            let e = stderr(&o);
            assert!(e.contains(column) && e.contains("row 1") && e.contains("--allow-invalid"), "{name}: {e}");
        }
        assert!(!kept.exists());
        // --allow-invalid: the bad rows are dropped and counted; what is left is in range.
        let o = pgcm(&["summary", "--json", "--allow-invalid", ms]);
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        assert!(stderr(&o).contains("dropped 2 invalid row(s)"), "{}", stderr(&o));
        let stats: Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!((stats[0]["frames"].as_u64(), stats[0]["mean_r"].as_f64()), (Some(3), Some(0.5)), "{stats}");
        let o = pgcm(&["filter", ms, "--min-r", "0.5", "--allow-invalid", "--out", kept.to_str().unwrap()]);
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        let rows = manifest::read(&kept).unwrap().rows;
        assert_eq!(rows.len(), 3, "R 1.5, inf and NaN are not kept");
        assert!(rows.iter().all(|r| r.r == Some(0.5)));
    }
    // Without the reader's check, filtering counts a NaN R as without R, not as drifted.
    let nan = ManifestRow { r: Some(f64::NAN), ..manifest_row(1) };
    let criteria = pgcm::filter::Criteria { max_drift_m: Some(1.0), ..pgcm::filter::Criteria::min_r(0.5) };
    let (kept, record) = pgcm::filter::filter_rows(vec![nan], &criteria);
    assert!(kept.is_empty());
    assert_eq!((record.dropped_without_r, record.dropped_drift), (1, 0));
}

/// `.venv/bin/python` of the checkout.
fn python() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python")
}

// Case 12.
#[test]
fn a_manifest_re_saved_by_pandas_reads_and_the_report_draws_what_it_can() {
    let dir = tempfile::tempdir().unwrap();
    let scored = dir.path().join("s.parquet");
    let o = score(shared_world(), &scored, &["--limit", "2"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let resaved = dir.path().join("resaved.parquet");
    let script = "import sys, pandas as pd; pd.read_parquet(sys.argv[1]).to_parquet(sys.argv[2])";
    let py = Command::new(python()).args(["-c", script]).arg(&scored).arg(&resaved).output().unwrap();
    assert!(py.status.success(), "{}", String::from_utf8_lossy(&py.stderr));
    let m = manifest::read(&resaved).unwrap();
    assert!(!m.metadata.keys().any(|k| k.starts_with("pgcm.")), "pandas dropped the pgcm.* keys: {:?}", m.metadata);
    assert_eq!(m.rows.len(), 2);

    let o = pgcm(&["summary", resaved.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(stderr(&o).matches("no pgcm.* metadata").count(), 1, "one line says so: {}", stderr(&o));
    let o = report_in(dir.path(), &resaved, dir.path().join("rep").to_str().unwrap(), &["--worst", "1"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let json: Value = serde_json::from_slice(&std::fs::read(dir.path().join("rep/report.json")).unwrap()).unwrap();
    let entry = &json["worlds"][0]["worst"][0];
    assert!(entry["drawn"].is_null(), "{entry}");
    assert!(entry["draw_error"].as_str().unwrap().contains("no pgcm.* metadata"), "{entry}");
    assert_eq!(json["worlds"][0]["stats"]["frames"], 2, "the statistics are drawn from the rows");
}

// Case 13.
#[test]
fn degenerate_flags_and_foreign_columns_are_refused_and_variant_all_says_what_it_skips() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("s.parquet");
    for (flags, says) in [
        (&["--score-size", "2x2"][..], "at least 64"),
        (&["--score-size", "1x1"], "at least 64"),
        (&["--limit", "0"], "--limit"),
    ] {
        let o = score(shared_world(), &out, flags);
        assert_eq!(o.status.code(), Some(2), "{flags:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(says) && !stderr(&o).contains("split"), "{flags:?}: {}", stderr(&o));
    }
    let o = pgcm(&[
        "--dataroot",
        shared_world().to_str().unwrap(),
        "--version",
        VERSION,
        "--world",
        "mine",
        "--layout",
        "{root}/{camera}.png",
        "--world-root",
        dir.path().to_str().unwrap(),
        "--model",
        segmenter_model().to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("no {basename}"), "{}", stderr(&o));

    // --variant all: an empty variant, a variant called `all` and a name that is not UTF-8 are
    // skipped, each with a warning.
    let worlds = dir.path().join("worlds");
    one_frame_root(&worlds.join("perldiff"));
    let copy = |name: &std::ffi::OsStr| {
        let to = worlds.join(name);
        for f in files_under(&worlds.join("perldiff")) {
            let t = to.join(f.strip_prefix(worlds.join("perldiff")).unwrap());
            std::fs::create_dir_all(t.parent().unwrap()).unwrap();
            std::fs::copy(&f, &t).unwrap();
        }
    };
    for name in [&b"perldiff-night"[..], b"perldiff-", b"perldiff-all", b"perldiff-\xff"] {
        copy(std::ffi::OsStr::from_bytes(name));
    }
    let o = score_world(shared_world(), &worlds.join("perldiff"), &out, &["--limit", "1", "--variant", "all"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains("perldiff-:") && e.contains("names no variant"), "{e}");
    assert!(e.contains("perldiff-all:") && e.contains("--variant all itself"), "{e}");
    assert!(e.contains("not UTF-8"), "{e}");
    let variants: Vec<String> = manifest::read(&out).unwrap().rows.iter().map(|r| r.variant.clone()).collect();
    assert_eq!(variants, ["", "night"]);

    // An int32 status, a null world and a schema version from the future are refused by summary.
    let rows = [manifest_row(0), manifest_row(1)];
    let batch = manifest::to_batch(&rows);
    let replace = |name: &str, column: arrow_array::ArrayRef| {
        let mut fields = Vec::new();
        let mut columns = Vec::new();
        for (f, c) in batch.schema().fields().iter().zip(batch.columns()) {
            let (f, c) = if f.name() == name {
                (arrow_schema::Field::new(name, column.data_type().clone(), true), std::sync::Arc::clone(&column))
            } else {
                (f.as_ref().clone().with_nullable(true), std::sync::Arc::clone(c))
            };
            fields.push(f);
            columns.push(c);
        }
        arrow_array::RecordBatch::try_new(std::sync::Arc::new(arrow_schema::Schema::new(fields)), columns).unwrap()
    };
    let write_batch = |path: &Path, b: &arrow_array::RecordBatch| {
        let mut w =
            parquet::arrow::ArrowWriter::try_new(std::fs::File::create(path).unwrap(), b.schema(), None).unwrap();
        w.write(b).unwrap();
        w.close().unwrap();
    };
    let int_status = dir.path().join("int_status.parquet");
    write_batch(&int_status, &replace("status", std::sync::Arc::new(arrow_array::Int32Array::from(vec![0, 0]))));
    let null_world = dir.path().join("null_world.parquet");
    write_batch(
        &null_world,
        &replace("world", std::sync::Arc::new(arrow_array::StringArray::from(vec![Some("perldiff"), None]))),
    );
    let future = dir.path().join("v99.parquet");
    manifest::write(&future, &rows, &BTreeMap::from([("pgcm.schema_version".to_owned(), "99".to_owned())])).unwrap();
    for (path, says) in [(&int_status, "`status` is Int32"), (&null_world, "`world` is null"), (&future, "`99`")] {
        let o = pgcm(&["summary", path.to_str().unwrap()]);
        assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
        assert!(stderr(&o).contains(says), "{says}: {}", stderr(&o));
    }
}

// Case 14.
#[test]
fn a_300_character_world_name_makes_a_report_with_bounded_file_names() {
    let dir = tempfile::tempdir().unwrap();
    let m = dir.path().join("m.parquet");
    let long = "w".repeat(300);
    write_rows(&m, &[ManifestRow { world: long.clone(), ..manifest_row(1) }, manifest_row(2)]);
    let o = report_in(dir.path(), &m, dir.path().join("rep").to_str().unwrap(), &["--worst", "0", "--random", "0"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    for f in files_under(&dir.path().join("rep")) {
        let name = f.file_name().unwrap().len();
        assert!(name <= 130, "{} has a {name}-byte name", f.display());
    }
    let json: Value = serde_json::from_slice(&std::fs::read(dir.path().join("rep/report.json")).unwrap()).unwrap();
    assert!(json["worlds"].as_array().unwrap().iter().any(|w| w["stats"]["world"] == long.as_str()));
}

// Second probe, F1: the lock and the journal beside the manifest are opened without following a
// link and refused unless they are regular files.
#[test]
fn links_and_fifos_at_the_lock_or_journal_path_are_refused_and_their_targets_untouched() {
    let dir = tempfile::tempdir().unwrap();
    let victim = dir.path().join("victim.txt");
    let out = dir.path().join("out.parquet");
    let lock = dir.path().join(".out.parquet.lock");
    let journal = dir.path().join(".out.parquet.journal.jsonl");
    // Third probe, C: a hard link was written through (the lock took the pid, the journal rows).
    let cases = [(&lock, "link"), (&journal, "link"), (&lock, "fifo"), (&journal, "fifo")];
    for (at, kind) in cases.into_iter().chain([(&lock, "hard link"), (&journal, "hard link")]) {
        std::fs::write(&victim, "precious\n").unwrap();
        match kind {
            "link" => std::os::unix::fs::symlink(&victim, at).unwrap(),
            "hard link" => std::fs::hard_link(&victim, at).unwrap(),
            _ => assert!(Command::new("mkfifo").arg(at).status().unwrap().success()),
        }
        let o = score(shared_world(), &out, &["--limit", "1"]);
        let e = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{kind} at {}: {e}", at.display());
        assert!(e.contains(at.file_name().unwrap().to_str().unwrap()), "names the path: {e}");
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious\n", "{kind} at {}", at.display());
        assert!(std::fs::symlink_metadata(at).is_ok(), "what the user put there stays");
        assert!(!out.exists(), "nothing written");
        if at != &lock {
            assert!(!lock.exists(), "no lock left");
        }
        std::fs::remove_file(at).unwrap();
    }
}

// Second probe, F8: an input manifest the earlier report's marker lists is never replaced.
#[test]
fn report_out_never_replaces_an_input_the_earlier_marker_lists() {
    let dir = tempfile::tempdir().unwrap();
    let m = dir.path().join("m.parquet");
    write_rows(&m, &[manifest_row(1), manifest_row(2)]);
    let no_gallery = ["--worst", "0", "--random", "0"];
    let work = dir.path().join("e1");
    std::fs::create_dir(&work).unwrap();
    let o = report_in(&work, &m, ".", &no_gallery);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    // The user copies a manifest over a file the report wrote, then reports on it into the
    // same folder.
    std::fs::copy(&m, work.join("report.json")).unwrap();
    let before = std::fs::read(work.join("report.json")).unwrap();
    let o = report_in(&work, Path::new("report.json"), ".", &no_gallery);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("report.json") && stderr(&o).contains("input"), "{}", stderr(&o));
    assert_eq!(std::fs::read(work.join("report.json")).unwrap(), before, "the input is untouched");
    // The same input named through another path (from the parent folder) is the same file.
    let o = report_in(dir.path(), &work.join("report.json"), "e1", &no_gallery);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert_eq!(std::fs::read(work.join("report.json")).unwrap(), before);
    assert!(!files_under(&work).iter().any(|p| p.to_string_lossy().contains(".staging-")), "no staging left");
}

// Second probe, F9 (and the FIFO camera folder): a link inside --save-trainids DIR leads no
// write out of it; the frame fails naming what is there.
#[test]
fn save_trainids_never_follows_a_link_inside_its_directory() {
    let dir = tempfile::tempdir().unwrap();
    let root = one_frame_root(&dir.path().join("root"));
    let victim = dir.path().join("victim");
    std::fs::create_dir(&victim).unwrap();
    let ids = dir.path().join("ids");
    std::fs::create_dir(&ids).unwrap();
    std::os::unix::fs::symlink(&victim, ids.join("perldiff")).unwrap();
    let fifo_ids = dir.path().join("fifo-ids");
    std::fs::create_dir_all(fifo_ids.join("perldiff")).unwrap();
    assert!(Command::new("mkfifo").arg(fifo_ids.join("perldiff/CAM_FRONT")).status().unwrap().success());
    for (base, what) in [(&ids, "a symbolic link"), (&fifo_ids, "a FIFO")] {
        let out = dir.path().join(format!("{}.parquet", base.file_name().unwrap().to_str().unwrap()));
        let o = score_world(shared_world(), &root, &out, &["--limit", "1", "--save-trainids", base.to_str().unwrap()]);
        assert!(out.is_file(), "the run goes on and records the frame: {}", stderr(&o));
        let rows = manifest::read(&out).unwrap().rows;
        let e = rows[0].error.as_deref().unwrap_or_default();
        assert!(rows[0].status == "error" && e.contains("--save-trainids") && e.contains(what), "{e}");
    }
    assert_eq!(std::fs::read_dir(&victim).unwrap().count(), 0, "nothing written through the link");
}

// Second probe, F4: a splits file or an image that is a kernel pseudo-file (it records 0 bytes
// and never ends) is refused by the bytes read, after one byte.
#[test]
fn pseudo_files_as_splits_or_images_are_refused_by_the_bytes_read() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("s.parquet");
    let o = score(shared_world(), &out, &["--limit", "1", "--splits-file", "/proc/self/pagemap"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    // Files under /proc are refused before a read (limits::check_input_file); a reader that
    // opened one anyway stops at the first byte past the recorded size, or at the kernel's
    // EINVAL for a read of fewer than 8 bytes of pagemap.
    let refused = |e: &str| e.contains("pseudo-file") || e.contains("yields more") || e.contains("Invalid argument");
    assert!(stderr(&o).contains("pagemap") && refused(&stderr(&o)), "{}", stderr(&o));

    let root = one_frame_root(&dir.path().join("root"));
    let front = std::fs::read_dir(root.join("samples/CAM_FRONT")).unwrap().next().unwrap().unwrap().path();
    std::fs::remove_file(&front).unwrap();
    std::os::unix::fs::symlink("/proc/self/pagemap", &front).unwrap();
    let o = score_world(shared_world(), &root, &out, &["--limit", "1"]);
    assert!(out.is_file(), "{}", stderr(&o));
    let rows = manifest::read(&out).unwrap().rows;
    let e = rows[0].error.as_deref().unwrap_or_default();
    assert!(rows[0].status == "error" && e.contains("CAM_FRONT") && refused(e), "{e}");
}

// Second probe, F5 and F7: sizes and BEV grid flags out of range are refused naming the flag,
// and the report checks the sizes a manifest records as the flags are checked.
#[test]
fn sizes_and_grid_flags_out_of_range_are_refused_and_recorded_sizes_checked() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("s.parquet");
    let cases: &[(&str, &str)] = &[
        ("--bev-resolution", "0"),
        ("--bev-resolution", "nan"),
        ("--bev-resolution", "0.0001"),
        ("--bev-range", "0"),
        ("--bev-range", "1e9"),
        ("--input-size", "60000x60000"),
        ("--score-size", "64x22500"),
        // Minor: a newline in a variant name split the log lines.
        ("--variant", "night\nrain"),
        // Third probe, F: a variant that climbs out of worlds/.
        ("--variant", "x/../../../e"),
        ("--world", ".."),
        ("--world", "/abs/perldiff"),
    ];
    for (flag, value) in cases {
        // --input-size, --world: the value replaces the default one (clap refuses a flag given
        // twice, which would pass this test for the wrong reason).
        let input = if *flag == "--input-size" { *value } else { "384x256" };
        let world = if *flag == "--world" { *value } else { "perldiff" };
        let replaced = ["--input-size", "--world"].contains(flag);
        let o = Command::new(env!("CARGO_BIN_EXE_pgcm-score"))
            .args(["--dataroot", shared_world().to_str().unwrap(), "--version", VERSION, "--quiet"])
            .args(["--world", world, "--model", segmenter_model().to_str().unwrap(), "--limit", "1"])
            .args(["--preprocess", "direct", "--input-size", input, "--out", out.to_str().unwrap()])
            .args(if replaced { vec![] } else { vec![*flag, *value] })
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2), "{flag} {value}: {}", stderr(&o));
        assert!(stderr(&o).contains(flag), "{flag} {value}: {}", stderr(&o));
        assert!(!out.exists(), "{flag} {value}: nothing scored");
    }

    let o = score(shared_world(), &out, &["--limit", "1"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let scored = manifest::read(&out).unwrap();
    for size in [[60000, 60000], [0, 0]] {
        let mut meta = scored.metadata.clone();
        let mut settings: Value = serde_json::from_str(&meta["pgcm.score_settings"]).unwrap();
        settings["score_size"] = serde_json::json!(size);
        meta.insert("pgcm.score_settings".into(), settings.to_string());
        let edited = dir.path().join(format!("edited-{}.parquet", size[0]));
        manifest::write(&edited, &scored.rows, &meta).unwrap();
        let rep = format!("rep-{}", size[0]);
        let o = report_in(dir.path(), &edited, &rep, &["--worst", "1", "--random", "0"]);
        assert_eq!(o.status.code(), Some(2), "{size:?}: {}", stderr(&o));
        assert!(stderr(&o).contains("edited-") && stderr(&o).contains("--score-size"), "{}", stderr(&o));
        assert!(!dir.path().join(&rep).exists(), "{size:?}: no report folder left behind");
    }

    // Third probe, A: every other recorded setting is checked as its flag is, before anything
    // is allocated (a grid of 1e9 cells aborted with 134 and left a staging folder).
    let drift =
        serde_json::json!({"range_m": 1e300, "range_deg": 3.0, "step_m": 0.25, "step_deg": 0.5, "boxes": "stay"});
    let cases: &[(&str, &str, Value, &str)] = &[
        ("pgcm.reference_settings", "/bev/grid/size", serde_json::json!(1_000_000_000u64), "cells a side"),
        ("pgcm.reference_settings", "/bev/grid/resolution", serde_json::json!(0.0), "resolution"),
        ("pgcm.reference_settings", "/bev/grid/lo", serde_json::json!(-1e300), "within 200 m"),
        ("pgcm.reference_settings", "/masks/near_m", serde_json::json!(-1.0), "near plane"),
        ("pgcm.score_settings", "/drift", drift, "--drift-range"),
        ("pgcm.score_settings", "/min_mask_area", serde_json::json!(7.0), "--min-mask-area"),
        ("pgcm.world", "/geometry/pad_top", serde_json::json!(4_000_000_000u64), "recorded pad-top 4000000000"),
        ("pgcm.world", "/geometry/crop", serde_json::json!([0, 0, 16000, 16000]), "real frame"),
        ("pgcm.world", "/template", serde_json::json!("{root}/../../{camera}/{basename}.jpg"), "leads out"),
    ];
    for (k, (key, pointer, value, named)) in cases.iter().enumerate() {
        let mut meta = scored.metadata.clone();
        let mut recorded: Value = serde_json::from_str(&meta[*key]).unwrap();
        // Set (or, like the absent `drift`, add) the field.
        let (parent, field) = pointer.rsplit_once('/').unwrap();
        let at = recorded.pointer_mut(parent).and_then(Value::as_object_mut);
        at.unwrap_or_else(|| panic!("{key} has {parent}")).insert(field.to_owned(), value.clone());
        meta.insert((*key).into(), recorded.to_string());
        let edited = dir.path().join(format!("recorded-{k}.parquet"));
        manifest::write(&edited, &scored.rows, &meta).unwrap();
        let rep = format!("rep-recorded-{k}");
        let o = report_in(dir.path(), &edited, &rep, &["--worst", "1", "--random", "0"]);
        assert_eq!(o.status.code(), Some(2), "{key} {pointer}: {}", stderr(&o));
        let e = stderr(&o);
        assert!(e.contains(&format!("recorded-{k}.parquet")) && e.contains(key) && e.contains(named), "{e}");
        assert!(!dir.path().join(&rep).exists(), "{key} {pointer}: no report folder left behind");
    }
}
