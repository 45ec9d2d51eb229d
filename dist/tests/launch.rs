//! The local launcher with `sh` as the ranks' program: the variables each rank gets, and what
//! happens when one fails or ignores SIGTERM. (Forwarded signals: trainer/tests/launch.rs,
//! through the `nrseg-train launch` binary.)

use std::path::Path;
use std::time::{Duration, Instant};

use nrseg_dist::launch::{LaunchError, LaunchOptions, launch};

fn sh(script: &str, nproc: usize, dir: &Path, grace: Duration) -> LaunchOptions {
    LaunchOptions {
        nproc,
        program: "sh".into(),
        args: vec!["-c".into(), script.into()],
        master_port: None,
        env: vec![("OUT".into(), dir.as_os_str().to_owned())],
        grace,
    }
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn every_rank_gets_torchruns_variables_and_one_port() {
    let dir = tempfile::tempdir().unwrap();
    let script =
        r#"echo "$RANK $LOCAL_RANK $WORLD_SIZE $LOCAL_WORLD_SIZE $MASTER_ADDR $MASTER_PORT" > "$OUT/rank$RANK""#;
    launch(&sh(script, 3, dir.path(), Duration::from_secs(5))).unwrap();
    let lines: Vec<Vec<String>> = (0..3)
        .map(|r| read(&dir.path().join(format!("rank{r}"))).split_whitespace().map(str::to_owned).collect())
        .collect();
    let port = &lines[0][5];
    assert!(port.parse::<u16>().unwrap() > 0);
    for (r, fields) in lines.iter().enumerate() {
        let expected = [r.to_string(), r.to_string(), "3".into(), "3".into(), "127.0.0.1".into(), port.clone()];
        assert_eq!(fields, &expected, "rank {r}");
    }
}

#[test]
fn a_given_master_port_is_used() {
    let dir = tempfile::tempdir().unwrap();
    let mut options = sh(r#"echo "$MASTER_PORT" > "$OUT/port""#, 1, dir.path(), Duration::from_secs(5));
    options.master_port = Some(41234);
    launch(&options).unwrap();
    assert_eq!(read(&dir.path().join("port")).trim(), "41234");
}

#[test]
fn a_failing_rank_stops_the_others_and_is_named_with_its_exit_code() {
    let dir = tempfile::tempdir().unwrap();
    // Rank 1 fails once the others are up; ranks 0 and 2 would sleep for a minute, and note
    // the SIGTERM.
    let script = r#"
        if [ "$RANK" = 1 ]; then
            while [ ! -e "$OUT/up0" ] || [ ! -e "$OUT/up2" ]; do sleep 0.05; done
            exit 3
        fi
        trap 'echo stopped > "$OUT/term$RANK"; exit 0' TERM
        touch "$OUT/up$RANK"
        i=0; while [ $i -lt 600 ]; do sleep 0.1; i=$((i+1)); done
        echo finished > "$OUT/term$RANK""#;
    let started = Instant::now();
    let err = launch(&sh(script, 3, dir.path(), Duration::from_secs(10))).unwrap_err();
    assert!(started.elapsed() < Duration::from_secs(8), "{:?}", started.elapsed());
    match &err {
        LaunchError::Failed { rank: 1, code: 3, .. } => {}
        other => panic!("{other:?}"),
    }
    assert_eq!(err.to_string(), "rank 1 exited with code 3; the other ranks were stopped");
    assert_eq!(err.exit_code(), 3);
    for r in [0, 2] {
        assert_eq!(read(&dir.path().join(format!("term{r}"))).trim(), "stopped", "rank {r}");
    }
}

#[test]
fn a_rank_that_ignores_sigterm_is_killed_after_the_grace_period() {
    let dir = tempfile::tempdir().unwrap();
    let script = r#"
        if [ "$RANK" = 1 ]; then
            while [ ! -e "$OUT/up0" ]; do sleep 0.05; done
            kill -9 $$
        fi
        trap '' TERM
        touch "$OUT/up0"
        i=0; while [ $i -lt 600 ]; do sleep 0.1; i=$((i+1)); done"#;
    let started = Instant::now();
    let err = launch(&sh(script, 2, dir.path(), Duration::from_secs(1))).unwrap_err();
    let elapsed = started.elapsed();
    assert_eq!(err.to_string(), "rank 1 was killed by SIGKILL; the other ranks were stopped");
    assert_eq!(err.exit_code(), 128 + 9);
    // The 1 s grace, then the kill: far from rank 0's minute.
    assert!(elapsed >= Duration::from_secs(1) && elapsed < Duration::from_secs(8), "{elapsed:?}");
}

#[test]
fn a_program_that_does_not_exist_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let mut options = sh("true", 2, dir.path(), Duration::from_secs(1));
    options.program = dir.path().join("no-such-program");
    let err = launch(&options).unwrap_err().to_string();
    assert!(err.starts_with("starting rank 0 (") && err.contains("no-such-program"), "{err}");
}

#[test]
fn what_a_rank_started_is_stopped_with_it() {
    let dir = tempfile::tempdir().unwrap();
    // Rank 0 starts a child of its own and waits; rank 1 fails once the child runs.
    let script = r#"
        if [ "$RANK" = 1 ]; then
            while [ ! -e "$OUT/up" ]; do sleep 0.05; done
            exit 5
        fi
        sleep 60 &
        echo $! > "$OUT/child"
        touch "$OUT/up"
        wait"#;
    let started = Instant::now();
    let err = launch(&sh(script, 2, dir.path(), Duration::from_secs(5))).unwrap_err();
    assert_eq!(err.exit_code(), 5);
    let child = read(&dir.path().join("child")).trim().to_owned();
    // The rank's process group got the SIGTERM too: its `sleep 60` is gone (or a zombie
    // nobody has reaped yet, where PID 1 does not reap).
    let alive = || {
        std::fs::read_to_string(Path::new("/proc").join(&child).join("stat"))
            .is_ok_and(|stat| stat.rsplit_once(')').is_some_and(|(_, rest)| !rest.trim_start().starts_with('Z')))
    };
    while alive() && started.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(!alive(), "rank 0's child {child} outlived it");
}
