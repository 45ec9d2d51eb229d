//! The rank-sharding rule of `nrseg-dist` on the trainer's own samplers: every rank plans the
//! global batch of N x B slots and takes its contiguous block, so the ranks together see the
//! batches of one process with batch N x B (labelled real and synthetic frames, target frames,
//! streams), and each rank's streams run on from one iteration to the next.

mod common;

use std::collections::HashSet;

use common::write_manifest;
use nrseg::data::manifest::{LoadOptions, SyntheticSet};
use nrseg::data::sampler::{Planner, TrainSampler};
use nrseg::data::stream::StreamSampler;
use nrseg::data::{BatchPlan, FramePlan, ImageChoice};
use nrseg_dist::Shard;
use nrseg_schemas::Token;
use nrseg_schemas::nuscenes::index::NuScenesIndex;

/// The fixture's two val scenes, which the worlds render (10 samples each).
const SCENES: [&str; 2] = ["scene-9002", "scene-9004"];
const WORLD: usize = 2;
const BATCH: usize = 3;
const TARGET_BATCH: usize = 2;

struct Pools {
    index: NuScenesIndex,
    real: Vec<Token>,
    synthetic: SyntheticSet,
    target: Vec<Token>,
}

fn pools(dir: &std::path::Path) -> Pools {
    let index = NuScenesIndex::load(nrseg_fixtures::shared_world(), nrseg_fixtures::VERSION).unwrap();
    let paths: Vec<_> = ["perldiff", "magicdrive"]
        .iter()
        .map(|w| {
            let path = dir.join(format!("{w}.parquet"));
            write_manifest(w, &SCENES, &path);
            path
        })
        .collect();
    let synthetic = SyntheticSet::load(&paths, &LoadOptions::min_r(0.0), &index).unwrap().with_mix();
    let samples_of = |names: &mut dyn Iterator<Item = String>| -> Vec<Token> {
        names
            .flat_map(|n| index.scene_samples(index.scene_by_name(&n).unwrap()).map(|s| s.token).collect::<Vec<_>>())
            .collect()
    };
    let real = samples_of(&mut SCENES.iter().map(|s| (*s).to_owned()));
    let mut others = index.scenes().iter().map(|s| s.name.clone()).filter(|n| !SCENES.contains(&n.as_str()));
    let target = samples_of(&mut others);
    assert!(!target.is_empty());
    Pools { index, real, synthetic, target }
}

/// Rank `rank`'s batch: its block of the global plan.
fn share(global: &BatchPlan, rank: usize) -> (Vec<FramePlan>, Vec<FramePlan>) {
    let shard = Shard::new(rank, WORLD).unwrap();
    (shard.split(&global.source).unwrap().to_vec(), shard.split(&global.target).unwrap().to_vec())
}

/// The labelled pool's element a slot drew: the sample, and its synthetic frame if any.
fn item(f: &FramePlan) -> (Token, Option<usize>) {
    match f.images {
        ImageChoice::Real => (f.sample, None),
        ImageChoice::Synthetic { frame, .. } => (f.sample, Some(frame)),
    }
}

#[test]
fn the_ranks_batches_concatenate_to_one_process_batch_of_n_times_b() {
    let dir = tempfile::tempdir().unwrap();
    let p = pools(dir.path());
    let sampler = TrainSampler::new(5, WORLD * BATCH, WORLD * TARGET_BATCH, &p.real, &p.synthetic, &p.target).unwrap();
    let steps = sampler.steps_per_epoch();
    let mut seen = HashSet::new();
    let mut synthetic_slots = 0;
    for it in 0..steps {
        // The one-process plan with batch N x B, and what each rank takes of it.
        let global = sampler.plan(it);
        let shares: Vec<_> = (0..WORLD).map(|r| share(&global, r)).collect();
        let source: Vec<FramePlan> = shares.iter().flat_map(|(s, _)| s.clone()).collect();
        let target: Vec<FramePlan> = shares.iter().flat_map(|(_, t)| t.clone()).collect();
        assert_eq!((source, target), (global.source.clone(), global.target.clone()), "iteration {it}");
        for (s, t) in &shares {
            assert_eq!((s.len(), t.len()), (BATCH, TARGET_BATCH));
            assert!(t.iter().all(|f| !f.labelled && f.images == ImageChoice::Real));
        }
        // Across ranks and steps of one epoch, no labelled frame is drawn twice.
        for f in &global.source {
            assert!(seen.insert(item(f)), "{f:?} drawn twice in one epoch");
            synthetic_slots += usize::from(f.images != ImageChoice::Real);
        }
    }
    let pool = p.real.len() + p.synthetic.frames.len();
    assert_eq!(steps as usize, pool / (WORLD * BATCH));
    assert_eq!(pool - seen.len(), pool % (WORLD * BATCH), "the epoch's remainder is dropped");
    assert!(synthetic_slots > 0, "synthetic frames are sharded like real ones");
}

#[test]
fn each_ranks_streams_run_on_from_one_iteration_to_the_next() {
    let dir = tempfile::tempdir().unwrap();
    let p = pools(dir.path());
    let global =
        StreamSampler::new(7, (WORLD * BATCH, WORLD * TARGET_BATCH), &p.index, &p.real, &p.synthetic, &p.target)
            .unwrap();
    let plans: Vec<BatchPlan> = (0..30).map(|it| global.plan(it)).collect();
    let mut continued = 0;
    for rank in 0..WORLD {
        for w in plans.windows(2) {
            let (before, now) = (share(&w[0], rank), share(&w[1], rank));
            for (slots_before, slots_now) in [(&before.0, &now.0), (&before.1, &now.1)] {
                for (k, (b, n)) in slots_before.iter().zip(slots_now).enumerate() {
                    if n.previous.is_some() {
                        assert_eq!(n.previous, Some(b.sample), "rank {rank} slot {k} at iteration {}", w[1].index);
                        continued += 1;
                    }
                }
            }
        }
    }
    assert!(continued > 100, "{continued}");
    // A rank that built its own sampler with batch B would walk other streams: stream offsets
    // depend on the number of slots, which is why every rank plans the global batch.
    let alone = StreamSampler::new(7, (BATCH, TARGET_BATCH), &p.index, &p.real, &p.synthetic, &p.target).unwrap();
    let rank0: Vec<Vec<FramePlan>> = plans.iter().map(|g| share(g, 0).0).collect();
    let own: Vec<Vec<FramePlan>> = (0..30).map(|it| alone.plan(it).source).collect();
    assert_ne!(rank0, own);
}
