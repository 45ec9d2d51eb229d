//! The report of 6,000 frames (`cargo bench -p pgcm --bench report`): two worlds of 3,000 rows
//! each, built from the fixture world's PerLDiff and BEVControl manifests. The copies get scenes
//! of their own (so the per-scene statistics and plots have 300 scenes per world) and keep their
//! real sample tokens, so every gallery frame resolves in the dataset and is drawn as in a real
//! report: 12 worst and 6 random frames per world, 36 in all. The budget is one minute.
//!
//! A plain timing loop (harness = false) rather than criterion: one report takes seconds, and
//! what matters is the wall time of the whole command, so each run is the `pgcm-score report`
//! process itself (start-up and ONNX Runtime included). Under `cargo test` it does nothing.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use nrseg_fixtures::{VERSION, segmenter_model, shared_world};
use nrseg_schemas::manifest::{self, ManifestRow};

const FRAMES_PER_WORLD: usize = 3000;
const RUNS: usize = 3;

/// `pgcm-score` on the fixture dataroot.
fn pgcm(args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_pgcm-score"));
    c.args(args).args(["--dataroot", shared_world().to_str().unwrap(), "--version", VERSION]);
    c
}

fn score(world: &str, dir: &Path) -> PathBuf {
    let out = dir.join(format!("{world}.parquet"));
    let model = segmenter_model();
    let o = pgcm(&["--quiet", "--world", world, "--model", model.to_str().unwrap(), "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    out
}

/// `rows` repeated to `n` rows; copy `k` lives in scene `<scene>-c<k>`.
fn replicate(rows: &[ManifestRow], n: usize) -> Vec<ManifestRow> {
    (0..n)
        .map(|i| {
            let (k, row) = (i / rows.len(), &rows[i % rows.len()]);
            let mut r = row.clone();
            if k > 0 {
                r.scene_name = format!("{}-c{k:03}", row.scene_name);
                r.scene_token = format!("{}{k:04}", &row.scene_token[..28]);
            }
            r
        })
        .collect()
}

fn main() {
    if !std::env::args().any(|a| a == "--bench") {
        eprintln!("report bench: run it with `cargo bench -p pgcm --bench report`");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let mut manifests = Vec::new();
    for world in ["perldiff", "bevcontrol"] {
        let scored = manifest::read(&score(world, dir.path())).unwrap();
        let path = dir.path().join(format!("{world}-6k.parquet"));
        manifest::write(&path, &replicate(&scored.rows, FRAMES_PER_WORLD), &scored.metadata).unwrap();
        manifests.push(path);
    }
    let out = dir.path().join("report");
    let mut times = Vec::new();
    for run in 1..=RUNS {
        let t = Instant::now();
        let o = pgcm(&["report"])
            .args(&manifests)
            .args(["--out", out.to_str().unwrap(), "--worst", "12", "--random", "6"])
            .output()
            .unwrap();
        let secs = t.elapsed().as_secs_f64();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let report: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
        let worlds = report["worlds"].as_array().unwrap();
        let frames: u64 = worlds.iter().map(|w| w["stats"]["frames"].as_u64().unwrap()).sum();
        let drawn = worlds
            .iter()
            .flat_map(|w| w["worst"].as_array().unwrap().iter().chain(w["random"].as_array().unwrap()))
            .filter(|e| e["draw_error"].is_null())
            .count();
        assert_eq!((frames, drawn), (2 * FRAMES_PER_WORLD as u64, 36));
        println!("report of {frames} frames, {drawn} drawn: run {run}: {secs:.2} s");
        times.push(secs);
    }
    times.sort_by(f64::total_cmp);
    println!(
        "report/6000 frames: best {:.2} s, median {:.2} s over {RUNS} runs (budget 60 s)",
        times[0],
        times[RUNS / 2]
    );
}
