//! Progress of a long run: a bar with frames/s and ETA on a terminal, a log line every
//! `interval` otherwise (batch jobs, CI logs).

use std::io::IsTerminal;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};

/// Reports frames done out of a total.
#[derive(Debug)]
pub struct Progress {
    bar: Option<ProgressBar>,
    total: u64,
    done: u64,
    failed: u64,
    start: Instant,
    last_log: Instant,
    interval: Duration,
}

impl Progress {
    /// Starts reporting; `quiet` disables the bar and the lines.
    pub fn new(total: u64, quiet: bool) -> Self {
        let bar = (!quiet && std::io::stderr().is_terminal()).then(|| {
            let b = ProgressBar::new(total);
            b.set_style(
                ProgressStyle::with_template("{spinner} {bar:40} {pos}/{len} frames  {per_sec}  ETA {eta}  {msg}")
                    .expect("valid template"),
            );
            b
        });
        let interval = if quiet { Duration::MAX } else { Duration::from_secs(10) };
        let now = Instant::now();
        Progress { bar, total, done: 0, failed: 0, start: now, last_log: now, interval }
    }

    /// One more frame, failed or not.
    pub fn tick(&mut self, failed: bool) {
        self.done += 1;
        self.failed += u64::from(failed);
        if let Some(b) = &self.bar {
            b.inc(1);
            if failed {
                b.set_message(format!("{} failed", self.failed));
            }
        } else if self.last_log.elapsed() >= self.interval {
            self.last_log = Instant::now();
            let secs = self.start.elapsed().as_secs_f64();
            let rate = self.done as f64 / secs.max(1e-9);
            let eta = (self.total - self.done) as f64 / rate.max(1e-9);
            tracing::info!(
                done = self.done,
                total = self.total,
                failed = self.failed,
                "{rate:.2} frames/s, ETA {eta:.0} s"
            );
        }
    }

    /// Stops the bar.
    pub fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}
