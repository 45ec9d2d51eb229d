//! The report of 6,000 frames (`cargo bench -p pgcm --bench report`): two worlds of 3,000 rows
//! each, built from the fixture world's PerLDiff and BEVControl manifests. The copies get scenes
//! of their own (so the per-scene statistics and plots have 300 scenes per world) and keep their
//! real sample tokens, so every gallery frame resolves in the dataset and is drawn as in a real
//! report: 12 worst and 6 random frames per world, 36 in all. The budget is one minute.
//!
//! A plain timing loop (harness = false) rather than criterion: one report takes seconds, and
//! what matters is the wall time of the whole command. Under `cargo test` it does nothing.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use nrseg_fixtures::{VERSION, segmenter_model, shared_world};
use nrseg_schemas::manifest::{self, ManifestRow};
use pgcm::report::{ReportOptions, generate};

const FRAMES_PER_WORLD: usize = 3000;
const RUNS: usize = 3;

fn score(world: &str, dir: &Path) -> PathBuf {
    let out = dir.join(format!("{world}.parquet"));
    let o = Command::new(env!("CARGO_BIN_EXE_pgcm-score"))
        .args(["--dataroot", shared_world().to_str().unwrap(), "--version", VERSION, "--quiet", "--world", world])
        .args(["--model", segmenter_model().to_str().unwrap(), "--out", out.to_str().unwrap()])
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
    let opts = ReportOptions {
        manifests,
        dataroot: shared_world().to_path_buf(),
        version: VERSION.to_owned(),
        out: dir.path().join("report"),
        model: None,
        ort_lib: None,
        threshold: 0.6,
        worst: 12,
        random: 6,
        seed: 0,
    };
    let mut times = Vec::new();
    for run in 1..=RUNS {
        let t = Instant::now();
        let s = generate(&opts).unwrap();
        let secs = t.elapsed().as_secs_f64();
        assert_eq!((s.frames, s.drawn, s.not_drawn), (2 * FRAMES_PER_WORLD, 36, 0));
        println!("report of {} frames, {} drawn: run {run}: {secs:.2} s", s.frames, s.drawn);
        times.push(secs);
    }
    times.sort_by(f64::total_cmp);
    println!(
        "report/6000 frames: best {:.2} s, median {:.2} s over {RUNS} runs (budget 60 s)",
        times[0],
        times[RUNS / 2]
    );
}
