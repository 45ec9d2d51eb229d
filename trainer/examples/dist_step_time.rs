//! Seconds per training step of the tiny model on the fixture world (64 x 192, stride 16,
//! supervised), run alone or as the ranks of a launch: what data-parallel training costs and
//! gains per step on this machine.
//!
//! ```sh
//! cargo build --release -p nrseg --example dist_step_time
//! # one process, batch 2; then two ranks of batch 1 (the same global batch)
//! NRSEG_THREADS=2 target/release/examples/dist_step_time 2 12
//! nrseg-train --threads 1 launch --nproc 2 --program target/release/examples/dist_step_time -- 1 12
//! ```
//!
//! Arguments: the per-rank batch (default 2) and the iterations (default 12). libtorch gets
//! `NRSEG_THREADS` threads (default 1). Rank 0 prints one JSON line: the world size, the
//! batches, and the median seconds per step of the iterations after the first two (compute:
//! forward, backward, the gradient average, AdamW; of it the gradient average, waiting for the
//! slower rank included; data: waiting for the loader).

use nrseg::data::splits::Task;
use nrseg::model::{EncoderPreset, ModelConfig};
use nrseg::parallel::DistOptions;
use nrseg::run_dir::Reuse;
use nrseg::settings::TrainSettings;
use nrseg::train::{RunOptions, train};

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs.get(xs.len() / 2).copied().unwrap_or(f64::NAN)
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let batch: usize = args.first().map_or(Ok(2), |a| a.parse())?;
    let iterations: u64 = args.get(1).map_or(Ok(12), |a| a.parse())?;
    let threads: i32 = std::env::var("NRSEG_THREADS").ok().map_or(Ok(1), |t| t.parse())?;
    tch::set_num_threads(threads);
    let task = Task::Supervised { train_split: "train".into(), eval_split: "val".into() };
    let dataroot = nrseg_fixtures::shared_world().to_path_buf();
    let mut settings = TrainSettings::paper(dataroot, nrseg_fixtures::VERSION.into(), task);
    settings.model = ModelConfig { downsample: 16, ..ModelConfig::preset(EncoderPreset::Tiny, (64, 192)) };
    settings.iterations = Some(iterations);
    settings.batch = batch;
    settings.target_batch = batch;
    settings.world_size = nrseg::parallel::world_size()?;
    let scratch = tempfile::tempdir()?;
    let options = RunOptions {
        device: tch::Device::Cpu,
        out: scratch.path().join("run"),
        workers: 1,
        prefetch: 2,
        stop_at: None,
        quiet: true,
        reuse: Reuse::Refuse,
        dist: DistOptions::default(),
    };
    let summary = train(&settings, &options, None)?;
    if nrseg::parallel::rank()? != 0 {
        return Ok(());
    }
    let log = std::fs::read_to_string(options.out.join("train.jsonl"))?;
    let rows: Vec<serde_json::Value> = log.lines().map(serde_json::from_str).collect::<Result<_, _>>()?;
    let after_warmup = |key: &str| median(rows.iter().skip(2).filter_map(|r| r[key].as_f64()).collect());
    println!(
        "{}",
        serde_json::json!({
            "world_size": summary.world_size,
            "batch_per_rank": summary.batch_per_rank,
            "global_batch": summary.global_batch,
            "threads_per_rank": threads,
            "iterations": iterations,
            "compute_seconds_per_step": after_warmup("compute_seconds"),
            "data_seconds_per_step": after_warmup("data_seconds"),
            "gradient_average_seconds_per_step": after_warmup("sync_seconds"),
        })
    );
    Ok(())
}
