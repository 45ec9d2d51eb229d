//! End-to-end scoring throughput on the fixture world, with the time split by stage.
//!
//! Runs the real pipeline (`pgcm::pipeline::run`) over the fixture world's PerLDiff and
//! MagicDrive outputs with the fixture segmenter, and, when `PGCM_BENCH_MODEL` names another
//! Mask2Former export (e.g. `scripts/export_mask2former.py --swin-tiny-random`, the smallest
//! published Cityscapes architecture with random weights: a real model's inference cost), with
//! that model too. Both run as NRSeg's M_s did (`--preprocess nrseg`, `--postprocess
//! detectron2`: the network at 1536x1024). Prints frames/s, seconds per stage, and seconds per
//! image of inference and of post-processing; stage times are summed over threads, so with
//! several workers their sum exceeds the wall time. `PGCM_BENCH_LIMIT=N` scores only the first N
//! val frames (a real-size model on a CPU takes seconds per image).

use std::collections::BTreeMap;
use std::path::PathBuf;

use nrseg_fixtures::{VERSION, segmenter_model, shared_world};
use pgcm::pipeline::resume::ResumePolicy;
use pgcm::pipeline::stages::{ReferenceMode, ScoreSettings, SegmentationSource};
use pgcm::pipeline::{RunOptions, jobs};
use pgcm::reference::{Reference, ReferenceSettings};
use pgcm::score::EmptyRule;
use pgcm::segment::{Postprocess, Preprocess, Segmenter, SegmenterOptions};
use pgcm::world::World;

fn main() {
    let root = shared_world();
    let rt = pgcm::runtime::load(None).expect("ONNX Runtime (just setup)");
    let reference = Reference::open(root, VERSION, ReferenceSettings::default()).unwrap();
    let splits = nrseg_schemas::splits::SplitsFile::for_dataset(root, None).unwrap();
    let limit = std::env::var("PGCM_BENCH_LIMIT").ok().map(|v| v.parse().expect("PGCM_BENCH_LIMIT: a frame count"));
    let jobs = jobs::frames(1, &jobs::select(&reference.index, Some(&splits.splits.val), None, limit));
    let mut models = vec![("fixture segmenter".to_owned(), segmenter_model())];
    if let Some(m) = std::env::var_os("PGCM_BENCH_MODEL") {
        models.push(("PGCM_BENCH_MODEL".to_owned(), PathBuf::from(m)));
    }
    let workers = std::thread::available_parallelism().map_or(1, usize::from);
    let dir = tempfile::tempdir().unwrap();
    println!("{} frames x 6 cameras per run, {workers} workers, single ONNX Runtime session", jobs.len());
    for (label, model) in &models {
        for world in ["perldiff", "magicdrive"] {
            let w = World::new(world, "", World::default_root(root, world, ""), None, None).unwrap();
            let seg = Segmenter::open(&rt, model, &SegmenterOptions::default()).unwrap();
            let settings = ScoreSettings {
                score_size: (384, 256),
                road_train_ids: vec![0],
                empty_rule: EmptyRule::Skip,
                reference: ReferenceMode::Projected,
                segmentation: SegmentationSource::Model {
                    preprocess: Preprocess::default(),
                    postprocess: Postprocess::default(),
                },
                save_trainids: None,
                drift: None,
                geometry_check: pgcm::bars::GeometryCheck::default(),
                min_mask_area: pgcm::score::DEFAULT_MIN_MASK_AREA,
                objects: pgcm::pipeline::stages::ObjectSettings::default(),
                segmentation_record: None,
                real: None,
            };
            let options = RunOptions {
                output: dir.path().join(format!("{world}.parquet")),
                resume: false,
                resume_policy: ResumePolicy::default(),
                workers,
                quiet: true,
                metadata: BTreeMap::new(),
            };
            let s = pgcm::pipeline::run(&reference, std::slice::from_ref(&w), Some(seg), &settings, &jobs, &options)
                .unwrap();
            let total: f64 = s.stage_seconds.values().sum();
            let non_inference = total - s.stage_seconds["inference"];
            let split: Vec<String> = s.stage_seconds.iter().map(|(k, v)| format!("{k} {v:.3}s")).collect();
            let images = (6 * s.frames) as f64;
            let (inference, post) = (s.stage_seconds["inference"] / images, s.stage_seconds["postprocess"] / images);
            println!(
                "{label:<18} {world:<10} {:>6.2} frames/s  wall {:.2}s  stages: {}  non-inference share {:.1}%  \
                 per image: inference {inference:.4}s, postprocess {post:.4}s ({:.1}% of inference)",
                s.frames_per_second,
                s.seconds,
                split.join(", "),
                100.0 * non_inference / total,
                100.0 * post / inference
            );
        }
    }
}
