//! `nrseg-train launch`: N ranks of a command line with torchrun's variables, signals passed
//! on, a failing rank named in the exit code and the message.

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn launcher(args: &[&str], out: &Path) -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_nrseg-train"));
    command
        .args(args)
        .env("OUT", out)
        .env("RUST_LOG", "warn")
        .env_remove("NRSEG_THREADS")
        .env_remove("OMP_NUM_THREADS")
        .env_remove("LD_LIBRARY_PATH");
    command
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

fn wait_for(path: &Path) {
    let started = Instant::now();
    while !path.exists() {
        assert!(started.elapsed() < Duration::from_secs(30), "{} never appeared", path.display());
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn launch_starts_this_nrseg_train_once_per_rank() {
    let dir = tempfile::tempdir().unwrap();
    let out: Output = launcher(&["launch", "--nproc", "2", "--", "device"], dir.path()).output().unwrap();
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert_eq!(text(&out.stdout).matches("libtorch ready on Cpu").count(), 2, "{}", text(&out.stdout));
}

#[test]
fn a_failing_rank_gives_its_exit_code_and_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let script = r#"if [ "$RANK" = 1 ]; then exit 4; fi; sleep 30"#;
    let started = Instant::now();
    let out =
        launcher(&["launch", "--nproc", "2", "--program", "sh", "--", "-c", script], dir.path()).output().unwrap();
    assert_eq!(out.status.code(), Some(4), "{}", text(&out.stderr));
    assert!(
        text(&out.stderr).contains("error: rank 1 exited with code 4; the other ranks were stopped"),
        "{}",
        text(&out.stderr)
    );
    assert!(started.elapsed() < Duration::from_secs(20), "rank 0's sleep was cut short");
}

#[test]
fn sigterm_to_the_launcher_reaches_every_rank() {
    let dir = tempfile::tempdir().unwrap();
    let script = r#"
        trap 'echo term > "$OUT/term$RANK"; exit 0' TERM
        touch "$OUT/up$RANK"
        i=0; while [ $i -lt 600 ]; do sleep 0.1; i=$((i+1)); done"#;
    let child = launcher(&["launch", "--nproc", "2", "--program", "sh", "--", "-c", script], dir.path())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    for r in 0..2 {
        wait_for(&dir.path().join(format!("up{r}")));
    }
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(child.id() as i32), nix::sys::signal::Signal::SIGTERM).unwrap();
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(128 + 15), "{}", text(&out.stderr));
    assert!(
        text(&out.stderr).contains("stopped by SIGTERM, which was forwarded to every rank"),
        "{}",
        text(&out.stderr)
    );
    for r in 0..2 {
        assert_eq!(std::fs::read_to_string(dir.path().join(format!("term{r}"))).unwrap().trim(), "term");
    }
}

#[test]
fn ranks_share_the_cores_unless_told_their_threads() {
    let dir = tempfile::tempdir().unwrap();
    let script = r#"echo "$NRSEG_THREADS" > "$OUT/threads$RANK""#;
    let read = |r: usize| std::fs::read_to_string(dir.path().join(format!("threads{r}"))).unwrap().trim().to_owned();
    let out =
        launcher(&["launch", "--nproc", "2", "--program", "sh", "--", "-c", script], dir.path()).output().unwrap();
    assert!(out.status.success(), "{}", text(&out.stderr));
    let cores = std::thread::available_parallelism().unwrap().get();
    assert_eq!(read(0), (cores / 2).max(1).to_string());
    let out =
        launcher(&["--threads", "3", "launch", "--nproc", "2", "--program", "sh", "--", "-c", script], dir.path())
            .output()
            .unwrap();
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert_eq!((read(0), read(1)), ("3".to_owned(), "3".to_owned()));
}
