//! Seconds per bucketed gradient average of `P` float parameters over the ranks of a launch:
//! the communication cost data-parallel training adds to each step.
//!
//! ```sh
//! cargo build --release -p nrseg-dist --example grad_average_time
//! nrseg-train launch --nproc 2 --program target/release/examples/grad_average_time -- 4000000
//! ```
//! Rank 0 prints one JSON line per size: `{"parameters": P, "world_size": N, "seconds": s}`
//! (the median of 20 averages after 3 warm-up ones).

use std::time::Instant;

use nrseg_dist::{Backend, DEFAULT_BUCKET_BYTES, DEFAULT_TIMEOUT, GradAverager, ProcessGroup};
use tch::nn::{Init, VarStore};
use tch::{Device, Kind};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let sizes: Vec<i64> = std::env::args().skip(1).map(|a| a.parse()).collect::<Result<_, _>>()?;
    let group = ProcessGroup::from_env(Backend::Gloo, DEFAULT_TIMEOUT)?.ok_or("start it with a launcher")?;
    for p in sizes {
        let vs = VarStore::new(Device::Cpu);
        // Parameters of the sizes a model has: a few large tensors and many small ones.
        let mut left = p;
        let mut i = 0;
        while left > 0 {
            let n = (left / 2).max(1).min(left);
            let w = vs.root().var(&format!("w{i}"), &[n], Init::Const(1.0));
            (w.sum(Kind::Float) * (group.rank() + 1) as f64).backward();
            left -= n;
            i += 1;
        }
        let mut averager = GradAverager::new(&vs, &group, DEFAULT_BUCKET_BYTES)?;
        let mut times = Vec::new();
        for round in 0..23 {
            group.barrier()?;
            let t = Instant::now();
            averager.average(&group)?;
            if round >= 3 {
                times.push(t.elapsed().as_secs_f64());
            }
        }
        times.sort_by(f64::total_cmp);
        if group.rank() == 0 {
            println!(
                "{{\"parameters\": {p}, \"world_size\": {}, \"buckets\": {}, \"seconds\": {:.5}}}",
                group.world_size(),
                averager.buckets(),
                times[times.len() / 2]
            );
        }
    }
    Ok(())
}
