//! Seconds per training iteration on the fixture world, split into waiting for data, preparing a
//! batch (decode, augment, labels: loader workers) and compute (forward, losses, backward, AdamW,
//! EMA), for the supervised task, for mean-teacher UDA with a PGCM manifest, and for streaming
//! UDA with the perspective head under each recipe (`--recipe released` adds the LiDAR depth
//! loss and its targets, the ERFNet decoder at the input resolution, the feature consistency).
//!
//! `cargo bench -p nrseg --bench train_step`. Environment: `NRSEG_BENCH_ITERATIONS` (default 6),
//! `NRSEG_BENCH_PRESET` (`tiny` default, or `b0`), `NRSEG_BENCH_DEVICE` (`cpu` or `cuda:N`),
//! `NRSEG_BENCH_ROWS` (a comma-separated subset of `supervised,uda+pgcm,stream+pv,released`).

#[path = "../tests/common/mod.rs"]
mod common;

use nrseg::data::perspective::PvLabelSource;
use nrseg::data::splits::Task;
use nrseg::model::{EncoderPreset, ModelConfig};
use nrseg::settings::Recipe;
use nrseg::train::{RunOptions, TrainSettings, train};

fn main() {
    let iterations: u64 = std::env::var("NRSEG_BENCH_ITERATIONS").ok().and_then(|s| s.parse().ok()).unwrap_or(6);
    let preset = match std::env::var("NRSEG_BENCH_PRESET").as_deref() {
        Ok("b0") => EncoderPreset::B0,
        _ => EncoderPreset::Tiny,
    };
    let device = nrseg::device::parse_device(&std::env::var("NRSEG_BENCH_DEVICE").unwrap_or_else(|_| "cpu".into()))
        .expect("NRSEG_BENCH_DEVICE");
    let dataroot = nrseg_fixtures::shared_world().to_path_buf();
    let scratch = tempfile::tempdir().unwrap();
    let manifest = scratch.path().join("perldiff.parquet");
    common::write_manifest("perldiff", &["scene-9002", "scene-9004"], &manifest);

    let uda = Task::Uda { source: "boston".into(), target: "singapore".into() };
    let supervised = Task::Supervised { train_split: "train".into(), eval_split: "val".into() };
    let rows = std::env::var("NRSEG_BENCH_ROWS").unwrap_or_else(|_| "supervised,uda+pgcm,stream+pv,released".into());
    println!("train step, batch 2 (+2 target frames for uda), {preset:?} at 128x352, BEV 200x200, device {device:?}");
    let masks = format!("{}/labels/{{camera}}/{{basename}}.png", dataroot.display());
    for (name, recipe, task, manifests, stream) in [
        ("supervised", Recipe::Paper, supervised, vec![], false),
        ("uda+pgcm", Recipe::Paper, uda.clone(), vec![manifest.clone()], false),
        ("stream+pv", Recipe::Paper, uda.clone(), vec![], true),
        ("released", Recipe::Released, uda, vec![], true),
    ] {
        if !rows.split(',').any(|r| r == name) {
            continue;
        }
        let mut settings = TrainSettings::for_recipe(recipe, dataroot.clone(), nrseg_fixtures::VERSION.into(), task);
        let mut model = ModelConfig::preset(preset, (128, 352));
        model.temporal = stream;
        model.pv_head = stream;
        model.pv_decoder = settings.model.pv_decoder;
        model.gru_init = settings.model.gru_init;
        settings.model = model;
        if stream {
            // The release's perspective classes from the fixture's trainIds of the real images
            // under the release; the projected labels under the paper's recipe.
            settings.random_epochs = 0;
            settings.pv_masks = (recipe == Recipe::Released).then(|| masks.clone());
            settings.pv_labels =
                if recipe == Recipe::Released { PvLabelSource::Masks } else { PvLabelSource::Projected };
        }
        settings.manifests = manifests;
        settings.allow_leakage = true;
        settings.iterations = Some(iterations);
        settings.batch = 2;
        settings.target_batch = 2;
        let options = RunOptions {
            device,
            out: scratch.path().join(name),
            workers: 2,
            prefetch: 2,
            stop_at: None,
            quiet: true,
            reuse: nrseg::run_dir::Reuse::Overwrite,
            dist: nrseg::parallel::DistOptions::default(),
        };
        let s = train(&settings, &options, None).unwrap();
        let total = s.data_seconds_per_iteration + s.compute_seconds_per_iteration;
        println!(
            "{name:<11} {:.3} s/iter: waiting for data {:.3} s, compute {:.3} s (workers prepared a batch in {:.3} s); \
             {} parameters",
            total,
            s.data_seconds_per_iteration,
            s.compute_seconds_per_iteration,
            s.prepare_seconds_per_iteration,
            s.parameters
        );
    }
}
