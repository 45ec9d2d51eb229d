//! A local launcher: starts N processes of one command line with torchrun's variables, the way
//! `torchrun --standalone --nproc-per-node N` does on one machine.
//!
//! Each process gets `RANK` = `LOCAL_RANK` = its index, `WORLD_SIZE` = `LOCAL_WORLD_SIZE` = N,
//! `MASTER_ADDR=127.0.0.1` and one `MASTER_PORT` (a free port unless one is given: the port is
//! found by binding port 0 and closing it, so another program could take it before rank 0
//! does, and rank 0 then fails with "address in use"). Each rank runs in a process group of its
//! own, so a signal reaches everything the rank started and a Ctrl-C reaches the ranks once,
//! through the launcher: it forwards SIGINT, SIGTERM and SIGHUP to every rank's group; the ranks
//! get SIGTERM if the launcher itself dies. When a rank exits unsuccessfully, the others get
//! SIGTERM, then SIGKILL after the grace period, and the launcher fails naming the first rank
//! that failed.

use std::ffi::OsString;
use std::net::{Ipv4Addr, TcpListener};
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::thread;
use std::time::{Duration, Instant};

use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use thiserror::Error;

use crate::env::MAX_WORLD_SIZE;
use crate::ffi;

/// How long stopped processes get between SIGTERM and SIGKILL, unless told otherwise.
pub const DEFAULT_GRACE: Duration = Duration::from_secs(10);

/// How often the launcher looks at its processes.
const POLL: Duration = Duration::from_millis(20);

/// The signals forwarded to the processes.
const FORWARDED: [Signal; 3] = [Signal::SIGINT, Signal::SIGTERM, Signal::SIGHUP];

/// What to start.
#[derive(Debug, Clone)]
pub struct LaunchOptions {
    /// The number of processes.
    pub nproc: usize,
    /// The program each process runs.
    pub program: PathBuf,
    /// Its arguments.
    pub args: Vec<OsString>,
    /// `MASTER_PORT` (default: a free port).
    pub master_port: Option<u16>,
    /// Variables set in every process besides torchrun's.
    pub env: Vec<(OsString, OsString)>,
    /// SIGTERM to SIGKILL.
    pub grace: Duration,
}

/// Why a launch failed.
#[derive(Debug, Error)]
pub enum LaunchError {
    /// `--nproc` out of range.
    #[error("--nproc {0}: start between 1 and {MAX_WORLD_SIZE} processes")]
    Nproc(usize),
    /// No free port was found.
    #[error("no free port for MASTER_PORT on 127.0.0.1: {0}")]
    Port(#[source] std::io::Error),
    /// A process could not be started.
    #[error("starting rank {rank} ({program}): {source}")]
    Spawn {
        /// The rank.
        rank: usize,
        /// The program.
        program: String,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// Waiting for a process failed.
    #[error("waiting for rank {rank}: {source}")]
    Wait {
        /// The rank.
        rank: usize,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// A process exited unsuccessfully; the others were stopped.
    #[error("rank {rank} {status}; the other ranks were stopped")]
    Failed {
        /// The first rank that failed.
        rank: usize,
        /// How it ended (exit code or signal).
        status: String,
        /// The launcher's exit code: the process's, or 128 + the signal that killed it.
        code: u8,
    },
    /// The launcher was told to stop and passed the signal on.
    #[error("stopped by {0:?}, which was forwarded to every rank")]
    Interrupted(Signal),
}

impl LaunchError {
    /// The exit code the launcher should end with.
    pub fn exit_code(&self) -> u8 {
        match self {
            LaunchError::Failed { code, .. } => *code,
            LaunchError::Interrupted(signal) => 128 + *signal as u8,
            _ => 1,
        }
    }
}

/// How a process ended, in words, and the exit code that passes it on.
fn describe(status: ExitStatus) -> (String, u8) {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(code), _) => {
            (format!("exited with code {code}"), u8::try_from(code).ok().filter(|&c| c != 0).unwrap_or(1))
        }
        (None, Some(signal)) => {
            let name = Signal::try_from(signal).map_or_else(|_| format!("signal {signal}"), |s| format!("{s:?}"));
            (format!("was killed by {name}"), 128u8.saturating_add(signal as u8))
        }
        (None, None) => ("ended".to_owned(), 1),
    }
}

/// A free TCP port on the loopback interface.
pub fn free_port() -> std::io::Result<u16> {
    Ok(TcpListener::bind((Ipv4Addr::LOCALHOST, 0))?.local_addr()?.port())
}

/// Starts the processes and waits for all of them; `Ok` when every one exited with 0.
///
/// ```no_run
/// use nrseg_dist::launch::{launch, LaunchOptions, DEFAULT_GRACE};
/// let options = LaunchOptions {
///     nproc: 2,
///     program: "nrseg-train".into(),
///     args: vec!["train".into(), "--dataroot".into(), "data/nuscenes".into()],
///     master_port: None,
///     env: Vec::new(),
///     grace: DEFAULT_GRACE,
/// };
/// if let Err(e) = launch(&options) {
///     eprintln!("error: {e}");
///     std::process::exit(e.exit_code().into());
/// }
/// ```
pub fn launch(options: &LaunchOptions) -> Result<(), LaunchError> {
    if options.nproc == 0 || options.nproc > MAX_WORLD_SIZE {
        return Err(LaunchError::Nproc(options.nproc));
    }
    let port = match options.master_port {
        Some(p) => p,
        None => free_port().map_err(LaunchError::Port)?,
    };
    let received = Arc::new(AtomicUsize::new(0));
    let mut registered = Vec::new();
    for signal in FORWARDED {
        match signal_hook::flag::register_usize(signal as i32, Arc::clone(&received), signal as usize) {
            Ok(id) => registered.push(id),
            Err(e) => tracing::warn!("cannot catch {signal:?}, it will not be forwarded: {e}"),
        }
    }
    let result = run(options, port, &received);
    for id in registered {
        signal_hook::low_level::unregister(id);
    }
    result
}

fn run(options: &LaunchOptions, port: u16, received: &AtomicUsize) -> Result<(), LaunchError> {
    let nproc = options.nproc.to_string();
    let mut children: Vec<Option<Child>> = Vec::with_capacity(options.nproc);
    for rank in 0..options.nproc {
        let mut command = Command::new(&options.program);
        command
            .args(&options.args)
            .envs(options.env.iter().map(|(k, v)| (k, v)))
            .env("RANK", rank.to_string())
            .env("LOCAL_RANK", rank.to_string())
            .env("WORLD_SIZE", &nproc)
            .env("LOCAL_WORLD_SIZE", &nproc)
            .env("MASTER_ADDR", "127.0.0.1")
            .env("MASTER_PORT", port.to_string());
        command.process_group(0);
        ffi::terminate_with_parent(&mut command);
        match command.spawn() {
            Ok(child) => children.push(Some(child)),
            Err(source) => {
                stop(&mut children, Signal::SIGTERM, options.grace);
                return Err(LaunchError::Spawn { rank, program: options.program.display().to_string(), source });
            }
        }
    }
    tracing::info!(nproc = options.nproc, master_port = port, "started {} ranks", options.nproc);
    loop {
        if let Ok(signal) = Signal::try_from(received.swap(0, Ordering::SeqCst) as i32) {
            tracing::warn!("{signal:?}: passing it to every rank");
            stop(&mut children, signal, options.grace);
            return Err(LaunchError::Interrupted(signal));
        }
        for rank in 0..children.len() {
            let Some(child) = children[rank].as_mut() else { continue };
            match child.try_wait() {
                Ok(None) => {}
                Ok(Some(status)) if status.success() => children[rank] = None,
                Ok(Some(status)) => {
                    children[rank] = None;
                    let (status, code) = describe(status);
                    tracing::error!("rank {rank} {status}: stopping the other ranks");
                    stop(&mut children, Signal::SIGTERM, options.grace);
                    return Err(LaunchError::Failed { rank, status, code });
                }
                Err(source) => {
                    stop(&mut children, Signal::SIGTERM, options.grace);
                    return Err(LaunchError::Wait { rank, source });
                }
            }
        }
        if children.iter().all(Option::is_none) {
            return Ok(());
        }
        thread::sleep(POLL);
    }
}

/// Sends `signal` to a rank's process group (the rank and whatever it started).
fn signal_group(child: &Child, signal: Signal) {
    if let Ok(pid) = i32::try_from(child.id()) {
        let _ = kill(Pid::from_raw(-pid), signal);
    }
}

/// Sends `signal` to every running rank's process group, then SIGKILL to the groups of those
/// still running after `grace`, and reaps the ranks.
fn stop(children: &mut [Option<Child>], signal: Signal, grace: Duration) {
    for child in children.iter().flatten() {
        signal_group(child, signal);
    }
    let deadline = Instant::now() + grace;
    loop {
        for (rank, slot) in children.iter_mut().enumerate() {
            if let Some(child) = slot
                && let Ok(Some(status)) = child.try_wait()
            {
                tracing::info!("rank {rank} {}", describe(status).0);
                *slot = None;
            }
        }
        if children.iter().all(Option::is_none) {
            return;
        }
        if Instant::now() >= deadline {
            break;
        }
        thread::sleep(POLL);
    }
    for (rank, slot) in children.iter_mut().enumerate() {
        if let Some(mut child) = slot.take() {
            tracing::warn!("rank {rank} still running after {}s: killing it", grace.as_secs_f64());
            signal_group(&child, Signal::SIGKILL);
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::process::ExitStatusExt;

    #[test]
    fn exit_statuses_become_words_and_exit_codes() {
        assert_eq!(describe(ExitStatus::from_raw(3 << 8)), ("exited with code 3".into(), 3));
        assert_eq!(describe(ExitStatus::from_raw(9)), ("was killed by SIGKILL".into(), 137));
        assert_eq!(LaunchError::Interrupted(Signal::SIGTERM).exit_code(), 143);
        assert_eq!(LaunchError::Nproc(0).exit_code(), 1);
    }

    #[test]
    fn zero_processes_are_refused() {
        let options = LaunchOptions {
            nproc: 0,
            program: "true".into(),
            args: vec![],
            master_port: None,
            env: vec![],
            grace: DEFAULT_GRACE,
        };
        assert!(matches!(launch(&options), Err(LaunchError::Nproc(0))));
    }
}
