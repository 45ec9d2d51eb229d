//! `pgcm-score` against a hostile user: concurrent runs, hostile maps and tables, special
//! output paths, degenerate inputs, duplicate tokens, manifests from other writers. Each test
//! checks the exit code, the message, and that no row already done is lost.

use std::collections::BTreeMap;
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
    let o = score(shared_world(), &out, &["--limit", "1"]);
    assert_eq!(o.status.code(), Some(0), "once the lock is free the run goes ahead: {}", stderr(&o));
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

    let summary = |extra: &[&str]| pgcm(&[&["summary", "--json", run, kept.to_str().unwrap()], extra].concat());
    let o = summary(&[]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains(&format!("{:032x}", 0)) && stderr(&o).contains("kept.parquet"), "{}", stderr(&o));
    let o = summary(&["--dedupe"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let stats: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(stats[0]["frames"], 2, "each frame counted once");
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
