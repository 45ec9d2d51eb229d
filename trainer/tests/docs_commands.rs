//! Every `nrseg-train` command of `docs/training.md` (its `sh` blocks) and `docs/ablations.md`
//! (its tables, `...` and `M` expanded as the file defines them) runs as written, shortened:
//! the fixture world as the dataroot, `--iterations 2 --batch 2`, the tiny encoder at 64 x 192,
//! no `--device`, in a scratch directory holding fixture manifests named as the docs name them
//! (the ablation rows, which name no run directory, each get `--out runs/row<i>`). Each must
//! exit 0. The several-GPU examples sit in a `shell` block, which this test leaves alone: they
//! need launchers and devices CI does not have (`dist/tests` and `tests/launch.rs` run ranks).

mod common;

use std::path::Path;

use common::{nrseg_train_in, write_manifest};

fn doc(name: &str) -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs").join(name)).unwrap()
}

/// The commands of the ```sh blocks: lines from `nrseg-train`, `\` continuations joined.
fn sh_commands(text: &str) -> Vec<String> {
    let (mut out, mut in_sh, mut current) = (Vec::new(), false, None::<String>);
    for line in text.lines() {
        if line.starts_with("```") {
            in_sh = line == "```sh";
            continue;
        }
        if !in_sh {
            continue;
        }
        let line = line.trim();
        match current.as_mut() {
            Some(c) => {
                c.push(' ');
                c.push_str(line.trim_end_matches('\\'));
            }
            None if line.starts_with("nrseg-train ") => current = Some(line.trim_end_matches('\\').to_owned()),
            None => continue,
        }
        if !line.ends_with('\\') {
            out.extend(current.take());
        }
    }
    out
}

/// The command in backticks after `prefix` on a line, e.g. "`M` = `...`".
fn defined(line: &str, name: &str) -> Option<String> {
    line.strip_prefix(&format!("`{name}` = `"))?.strip_suffix('`').map(str::to_owned)
}

/// The commands of the ablation tables, each `...` replaced by its section's definition and
/// `M` by the synthetic sets' flags.
fn table_commands(text: &str) -> Vec<String> {
    let m = text.lines().find_map(|l| defined(l, "M")).expect("ablations.md defines M");
    let (mut out, mut base) = (Vec::new(), None::<String>);
    for line in text.lines() {
        if let Some(b) = defined(line, "...") {
            base = Some(b);
        }
        if !line.starts_with('|') {
            continue;
        }
        let Some(cell) = line.split('`').nth_back(1).filter(|c| c.starts_with("... ") || c.starts_with("nrseg-train "))
        else {
            continue;
        };
        let expanded = match cell.strip_prefix("... ") {
            Some(rest) => format!("{} {rest}", base.as_deref().expect("a `...` definition precedes the table")),
            None => cell.to_owned(),
        };
        let words: Vec<&str> = expanded.split_whitespace().map(|w| if w == "M" { m.as_str() } else { w }).collect();
        out.push(words.join(" "));
    }
    out
}

/// The shortened arguments of a documented command (without the program name).
fn shorten(command: &str) -> Vec<String> {
    let words: Vec<&str> = command.split_whitespace().collect();
    assert_eq!(words[0], "nrseg-train", "{command}");
    let root = common::dataroot();
    let short: &[&str] = match (words[1], words.contains(&"--resume")) {
        ("train", false) => &[
            "--iterations",
            "2",
            "--batch",
            "2",
            "--encoder",
            "tiny",
            "--image-size",
            "64x192",
            "--workers",
            "1",
            "--quiet",
        ],
        ("train", true) => &["--workers", "1", "--quiet"],
        _ => &["--workers", "1"],
    };
    // A documented flag the test sets itself is replaced, not repeated (clap refuses repeats).
    let replaced = |w: &str| w != "--quiet" && short.contains(&w);
    let mut args: Vec<String> = Vec::new();
    let mut i = 1;
    while i < words.len() {
        match words[i] {
            "--device" => i += 1,
            w if replaced(w) => i += 1,
            "--dataroot" => {
                args.extend([
                    "--dataroot".to_owned(),
                    root.clone(),
                    "--version".to_owned(),
                    nrseg_fixtures::VERSION.into(),
                ]);
                i += 1;
            }
            "--quiet" if short.contains(&"--quiet") => {}
            w => args.push(w.to_owned()),
        }
        i += 1;
    }
    args.extend(short.iter().map(|s| (*s).to_owned()));
    args
}

/// A scratch directory holding the docs' manifests (`perldiff.parquet`, `magicdrive.parquet`).
fn scratch() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for world in ["perldiff", "magicdrive"] {
        write_manifest(world, &["scene-9002", "scene-9004"], &dir.path().join(format!("{world}.parquet")));
    }
    dir
}

/// Runs one documented command in `dir`, with `extra` arguments, and expects exit 0.
fn run(dir: &Path, command: &str, extra: &[String]) {
    let mut args = shorten(command);
    args.extend_from_slice(extra);
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    let out = nrseg_train_in(dir, &refs);
    assert_eq!(
        out.status.code(),
        Some(0),
        "documented command `{command}`, run as {refs:?}:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn every_command_of_training_md_runs() {
    let commands = sh_commands(&doc("training.md"));
    assert!(commands.iter().any(|c| c.contains("--resume")) && commands.iter().any(|c| c.contains(" eval ")));
    // In order: the evaluation and the resumed run read the runs before them.
    let dir = scratch();
    for command in &commands {
        run(dir.path(), command, &[]);
    }
}

#[test]
fn every_command_of_the_ablation_tables_runs() {
    let commands = table_commands(&doc("ablations.md"));
    assert_eq!(commands.len(), 15, "{commands:#?}");
    assert!(commands.iter().all(|c| c.starts_with("nrseg-train train --dataroot D --task ")), "{commands:#?}");
    // The rows are independent: they run side by side, each into its own run directory.
    let dir = scratch();
    let workers = std::thread::available_parallelism().map_or(1, |n| n.get().div_ceil(2)).max(1);
    let next = std::sync::atomic::AtomicUsize::new(0);
    std::thread::scope(|s| {
        for _ in 0..workers {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(command) = commands.get(i) else { break };
                    run(dir.path(), command, &["--out".to_owned(), format!("runs/row{i}")]);
                }
            });
        }
    });
}
