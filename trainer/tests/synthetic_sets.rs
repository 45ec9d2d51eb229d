//! Synthetic sets are additive (one per world, plus Mix), `--synthetic-frames` draws a seeded
//! subset, and a stream through a synthetic set never shows a real frame.

mod common;

use std::collections::HashSet;

use common::write_manifest;
use nrseg::data::manifest::{LoadOptions, SetKind, SyntheticSet};
use nrseg::data::sampler::Planner;
use nrseg::data::stream::StreamSampler;
use nrseg::data::{BatchPlan, ImageChoice};
use nrseg_schemas::Token;
use nrseg_schemas::nuscenes::index::NuScenesIndex;

/// The fixture's two val scenes, which the worlds render (10 samples each).
const SCENES: [&str; 2] = ["scene-9002", "scene-9004"];

fn index() -> NuScenesIndex {
    NuScenesIndex::load(nrseg_fixtures::shared_world(), nrseg_fixtures::VERSION).unwrap()
}

/// PerLDiff and MagicDrive manifests over the same samples, loaded.
fn two_worlds(dir: &std::path::Path, index: &NuScenesIndex) -> SyntheticSet {
    let paths: Vec<_> = ["perldiff", "magicdrive"]
        .iter()
        .map(|w| {
            let path = dir.join(format!("{w}.parquet"));
            write_manifest(w, &SCENES, &path);
            path
        })
        .collect();
    SyntheticSet::load(&paths, &LoadOptions::min_r(0.0), index).unwrap()
}

#[test]
fn two_manifests_over_the_same_samples_give_twice_the_frames_and_mix_adds_a_third_set() {
    let dir = tempfile::tempdir().unwrap();
    let index = index();
    let one = {
        let path = dir.path().join("only.parquet");
        write_manifest("perldiff", &SCENES, &path);
        SyntheticSet::load(&[path], &LoadOptions::min_r(0.0), &index).unwrap()
    };
    assert_eq!(one.frames.len(), 20);
    let two = two_worlds(dir.path(), &index);
    assert_eq!(two.frames.len(), 40, "one frame per (world, sample)");
    assert_eq!(two.sets, vec![SetKind::World(0), SetKind::World(1)]);
    assert!(two.frames.iter().all(|f| f.choices.len() == 1 && f.choices[0].world == f.set));
    let labels: Vec<String> = (0..2).map(|s| two.set_label(s)).collect();
    assert_eq!(labels, ["perldiff", "magicdrive"]);

    let mixed = two.with_mix();
    assert_eq!(mixed.frames.len(), 60, "Mix adds every rendered sample once more");
    assert_eq!(mixed.set_label(2), "mix");
    let mix: Vec<_> = mixed.set_frames(2).map(|(_, f)| f).collect();
    assert_eq!(mix.len(), 20);
    for f in mix {
        let worlds: Vec<usize> = f.choices.iter().map(|c| c.world).collect();
        assert_eq!(worlds, [0, 1], "a Mix frame draws among both worlds' renderings of {}", f.sample);
    }
}

#[test]
fn a_manifest_of_every_variant_is_one_set_per_variant_each_reading_its_own_root() {
    use pgcm::world::{World, worlds_metadata};
    let dir = tempfile::tempdir().unwrap();
    let index = index();
    let single = dir.path().join("perldiff.parquet");
    write_manifest("perldiff", &SCENES, &single);
    let day = nrseg_schemas::manifest::read(&single).unwrap();
    // What `pgcm-score --world perldiff --variant all` writes: the night rows after the day rows.
    let root = |v: &str| World::default_root(nrseg_fixtures::shared_world(), "perldiff", v);
    let worlds = [
        World::new("perldiff", "", root(""), None, None).unwrap(),
        World::new("perldiff", "night", root("night"), None, None).unwrap(),
    ];
    let night: Vec<_> = day
        .rows
        .iter()
        .map(|r| {
            let mut r = r.clone();
            r.variant = "night".into();
            for c in &mut r.cameras {
                c.image = c.image.replace(&root("").display().to_string(), &root("night").display().to_string());
            }
            r
        })
        .collect();
    let both = dir.path().join("all.parquet");
    let metadata = [("pgcm.world".to_owned(), worlds_metadata(&worlds))].into_iter().collect();
    nrseg_schemas::manifest::write(&both, &[day.rows.clone(), night].concat(), &metadata).unwrap();

    let set = SyntheticSet::load(std::slice::from_ref(&both), &LoadOptions::min_r(0.0), &index).unwrap();
    assert_eq!(set.sets, vec![SetKind::World(0), SetKind::World(1)]);
    assert_eq!((0..2).map(|s| set.set_label(s)).collect::<Vec<_>>(), ["perldiff", "perldiff-night"]);
    assert_eq!(set.frames.len(), 40);
    for f in &set.frames {
        let image = f.choices[0].images[0].display().to_string();
        let night = image.contains("perldiff-night");
        assert_eq!(night, f.set == 1, "{image} in set {}", f.set);
        assert!(std::path::Path::new(&image).is_file(), "{image}");
    }

    // A row of a variant the metadata does not list is refused, naming both.
    let mut rows = nrseg_schemas::manifest::read(&both).unwrap().rows;
    rows[0].variant = "rain".into();
    nrseg_schemas::manifest::write(&both, &rows, &metadata).unwrap();
    let e = SyntheticSet::load(&[both], &LoadOptions::min_r(0.0), &index).unwrap_err().to_string();
    assert!(e.contains("variant `rain`") && e.contains("`perldiff` `night`"), "{e}");
}

#[test]
fn synthetic_frames_n_draws_n_frames_the_same_for_the_same_seed() {
    let dir = tempfile::tempdir().unwrap();
    let index = index();
    let pool = two_worlds(dir.path(), &index).with_mix();
    let key = |s: &SyntheticSet| -> Vec<(Token, usize)> { s.frames.iter().map(|f| (f.sample, f.set)).collect() };
    let a = pool.clone().subsample(7, 3).unwrap();
    let b = pool.clone().subsample(7, 3).unwrap();
    assert_eq!(a.frames.len(), 7);
    assert_eq!(key(&a), key(&b));
    let all: HashSet<(Token, usize)> = key(&pool).into_iter().collect();
    assert!(key(&a).iter().all(|k| all.contains(k)));
    assert_eq!(key(&a).into_iter().collect::<HashSet<_>>().len(), 7, "drawn without replacement");
    let others: Vec<Vec<(Token, usize)>> = (4..8).map(|seed| key(&pool.clone().subsample(7, seed).unwrap())).collect();
    assert!(others.iter().any(|o| *o != key(&a)), "another seed draws other frames");
    let err = pool.subsample(61, 3).unwrap_err().to_string();
    assert!(err.contains("61") && err.contains("60"), "{err}");
}

/// Where a slot's images come from: `None` for real images, else the synthetic set.
fn source(pool: &SyntheticSet, images: ImageChoice) -> Option<usize> {
    match images {
        ImageChoice::Real => None,
        ImageChoice::Synthetic { frame, .. } => Some(pool.frames[frame].set),
    }
}

#[test]
fn a_stream_of_a_synthetic_set_never_contains_a_real_frame() {
    let dir = tempfile::tempdir().unwrap();
    let index = index();
    let pool = two_worlds(dir.path(), &index).with_mix();
    // The real frames are the very samples the worlds rendered: a merged stream would splice.
    let real: Vec<Token> =
        SCENES.iter().flat_map(|n| index.scene_samples(index.scene_by_name(n).unwrap()).map(|s| s.token)).collect();
    let batch = 4;
    let sampler = StreamSampler::new(11, (batch, 0), &index, &real, &pool, &[]).unwrap();
    assert_eq!(sampler.steps_per_epoch(), (20 + 60) / 4);
    // Slot 0 walks its whole first epoch (80 frames); the others start staggered into it.
    let plans: Vec<BatchPlan> = (0..80).map(|it| sampler.plan(it)).collect();
    let mut kinds = HashSet::new();
    for k in 0..batch {
        for w in plans.windows(2) {
            let (before, now) = (&w[0].source[k], &w[1].source[k]);
            kinds.insert(source(&pool, now.images));
            if now.previous.is_some() {
                assert_eq!(now.previous, Some(before.sample), "slot {k} continues its run");
                assert_eq!(
                    source(&pool, now.images),
                    source(&pool, before.images),
                    "slot {k} at iteration {}: a stream keeps its source",
                    w[1].index
                );
            }
        }
    }
    assert_eq!(kinds.len(), 4, "real, both worlds and Mix are streamed: {kinds:?}");
}

#[test]
fn realign_scores_frames_by_r_aligned_cv_and_moves_them_along_their_determined_axes_only() {
    use nrseg_schemas::manifest::Drift;
    let dir = tempfile::tempdir().unwrap();
    let index = index();
    let path = dir.path().join("perldiff.parquet");
    write_manifest("perldiff", &SCENES, &path);
    let realign = LoadOptions { min_r: 0.5, realign: true, ..LoadOptions::default() };

    // A manifest scored without --drift cannot be realigned.
    let e = SyntheticSet::load(std::slice::from_ref(&path), &realign, &index).unwrap_err().to_string();
    assert!(e.contains("--realign") && e.contains("pgcm-score --drift") && e.contains("perldiff.parquet"), "{e}");

    // Row 0: r_aligned_cv 0.9 although r is 0.1 (kept under --realign, dropped without), its
    // road along x: 0.5 m along it undetermined (sigma 3 m), 0.25 m across it and 1 degree
    // determined; row 1: r_aligned_cv 0.2 (dropped under --realign) although r_aligned is 0.99
    // (the biased maximum is not the weight); row 2: no estimate; row 3: nothing determined,
    // so its labels stay as annotated, weighted by r; row 4: a manifest of pgcm-score 0.1 (no
    // intervals, no r_aligned_cv): moved by the whole estimate, weighted by r.
    let manifest = nrseg_schemas::manifest::read(&path).unwrap();
    let mut rows = manifest.rows.clone();
    let drift = |cv: f64, sigma_along: f64, sigma_across: f64| {
        Some(Drift {
            x_m: 0.5,
            y_m: -0.25,
            yaw_deg: 1.0,
            r_aligned: Some(0.99),
            confidence: 0.3,
            axis_deg: Some(0.0),
            along_m: Some(0.5),
            across_m: Some(-0.25),
            sigma_along_m: Some(sigma_along),
            sigma_across_m: Some(sigma_across),
            sigma_yaw_deg: Some(if sigma_across > 1.0 { 3.0 } else { 0.2 }),
            r_aligned_cv: Some(cv),
        })
    };
    (rows[0].r, rows[0].drift) = (Some(0.1), drift(0.9, 3.0, 0.05));
    (rows[1].r, rows[1].drift) = (Some(0.95), drift(0.2, 0.1, 0.1));
    rows[2].r = Some(0.8);
    (rows[3].r, rows[3].drift) = (Some(0.7), drift(0.95, 3.0, 3.0));
    rows[4].r = Some(0.6);
    rows[4].drift = Some(Drift { x_m: 0.5, y_m: -0.25, yaw_deg: 1.0, r_aligned: Some(0.99), ..Drift::default() });
    nrseg_schemas::manifest::write(&path, &rows, &manifest.metadata).unwrap();
    let sample = |i: usize| rows[i].sample_token.parse::<Token>().unwrap();
    let choice = |set: &SyntheticSet, i: usize| {
        set.frames.iter().find(|f| f.sample == sample(i)).map(|f| (f.choices[0].r, f.choices[0].realign))
    };

    let moved = SyntheticSet::load(std::slice::from_ref(&path), &realign, &index).unwrap();
    let (r0, offset0) = choice(&moved, 0).expect("r_aligned_cv 0.9 passes --min-r 0.5");
    assert_eq!(r0, 0.9);
    let offset0 = offset0.expect("moved by its determined axes");
    assert_eq!((offset0.x_m, offset0.y_m, offset0.yaw_deg), (0.0, -0.25, 1.0), "not along the road");
    assert_eq!(choice(&moved, 1), None, "r_aligned_cv 0.2 is under --min-r 0.5");
    assert_eq!(choice(&moved, 2), Some((0.8, None)), "no estimate: labels as annotated, scored by r");
    assert_eq!(choice(&moved, 3), Some((0.7, None)), "nothing determined: labels as annotated, scored by r");
    let (r4, offset4) = choice(&moved, 4).unwrap();
    assert_eq!(r4, 0.6);
    let offset4 = offset4.unwrap();
    assert_eq!((offset4.x_m, offset4.y_m, offset4.yaw_deg), (0.5, -0.25, 1.0));
    assert_eq!(moved.realigned_renderings(), 2);
    // A looser --realign-max-sigma moves row 0 along the road too.
    let loose = LoadOptions { max_sigma: (5.0, 5.0), ..realign };
    let (_, along) = choice(&SyntheticSet::load(std::slice::from_ref(&path), &loose, &index).unwrap(), 0).unwrap();
    assert_eq!(along.unwrap().x_m, 0.5);

    let plain = SyntheticSet::load(&[path], &LoadOptions::min_r(0.5), &index).unwrap();
    assert_eq!(choice(&plain, 0), None, "r 0.1 is under --min-r 0.5");
    assert_eq!(choice(&plain, 1), Some((0.95, None)));
    assert_eq!(plain.realigned_renderings(), 0);
}
