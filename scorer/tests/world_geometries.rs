//! Every released world-model resolution scored with its own geometry, on the fixture's variant
//! roots (`worlds/magicdrive-272x736`, `-424x800`, `magicdrive-v2`, `syntheocc`: MagicDrive's
//! first frames and drift rendered at each resolution and padded as each model's saving code
//! pads): each preset scores its root like the identity-geometry `magicdrive` world on the same
//! frames; the wrong preset is refused from the pixels (`geometry_mismatch` rows, exit 2 with
//! the preset that fits); `inspect-world` names each root's preset.

use std::os::unix::fs::symlink;
use std::path::Path;
use std::process::{Command, Output};

use nrseg_fixtures::{VARIANT_FRAMES, VARIANT_ROOTS, VERSION, segmenter_model, shared_world};
use nrseg_schemas::manifest::{self, ManifestRow};

fn pgcm(args: &[&str]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_pgcm-score"));
    c.env_remove("PGCM_MODEL").env_remove("NUSCENES_DATAROOT");
    c.args(["--dataroot", shared_world().to_str().unwrap(), "--version", VERSION, "--quiet", "--workers", "2"]);
    c.args(args).output().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The model at the scoring size: these tests compare geometries, not NRSeg's segmentation.
fn score_flags(model: &str) -> Vec<&str> {
    vec!["--model", model, "--preprocess", "direct", "--input-size", "384x256"]
}

/// Scores `world` (from `root`, default its own) over the variants' frames; exit code and rows.
fn score(world: &str, root: Option<&Path>, out: &Path, extra: &[&str]) -> (Output, Vec<ManifestRow>) {
    let model = segmenter_model().display().to_string();
    let limit = VARIANT_FRAMES.to_string();
    let mut args = vec!["--world", world, "--limit", &limit, "--out", out.to_str().unwrap()];
    let root_s = root.map(|r| r.display().to_string());
    if let Some(r) = &root_s {
        args.extend(["--world-root", r]);
    }
    args.extend(score_flags(&model));
    args.extend(extra);
    let o = pgcm(&args);
    let rows = if out.exists() { manifest::read(out).unwrap().rows } else { Vec::new() };
    (o, rows)
}

fn r_of(rows: &[ManifestRow], token: &str) -> f64 {
    rows.iter().find(|r| r.sample_token == token).and_then(|r| r.r).unwrap_or_else(|| panic!("no R for {token}"))
}

#[test]
fn each_preset_scores_its_resolution_like_the_identity_world_on_the_same_frames() {
    let out = tempfile::tempdir().unwrap();
    let (o, base) = score("magicdrive", None, &out.path().join("base.parquet"), &[]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(base.len(), VARIANT_FRAMES);
    let base_mean = base.iter().map(|r| r.r.unwrap()).sum::<f64>() / base.len() as f64;
    for (root, preset) in VARIANT_ROOTS {
        let (o, rows) = score(preset, None, &out.path().join(format!("{preset}.parquet")), &[]);
        assert_eq!(o.status.code(), Some(0), "{preset}: {}", stderr(&o));
        assert!(
            rows.iter().all(|r| r.status == "ok"),
            "{preset}: {:?}",
            rows.iter().map(|r| &r.error).collect::<Vec<_>>()
        );
        assert!(rows[0].cameras[0].image.contains(&format!("/{root}/")), "{}", rows[0].cameras[0].image);
        let diffs: Vec<f64> = base.iter().map(|b| r_of(&rows, &b.sample_token) - b.r.unwrap()).collect();
        let mean = rows.iter().map(|r| r.r.unwrap()).sum::<f64>() / rows.len() as f64;
        eprintln!(
            "{preset}: mean R {mean:.4} vs magicdrive {base_mean:.4} (difference {:+.4}); per frame {diffs:+.4?}",
            mean - base_mean
        );
        assert!((mean - base_mean).abs() <= 0.01, "{preset}: mean R {mean:.4} vs {base_mean:.4}");
        assert!(diffs.iter().all(|d| d.abs() <= 0.01), "{preset}: per frame {diffs:+.4?}");
    }
}

#[test]
fn the_224x400_preset_on_272x736_files_gives_mismatch_rows_and_exit_2_with_the_preset_that_fits() {
    let out = tempfile::tempdir().unwrap();
    let root = shared_world().join("worlds/magicdrive-272x736");
    let path = out.path().join("wrong.parquet");
    let (o, rows) = score("magicdrive", Some(&root), &path, &[]);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{e}");
    let advice = "geometry_mismatch: found bars left 64 top 356 right 64, geometry says top 4 (preset magicdrive); \
                  try --world magicdrive-272x736";
    assert!(e.contains(advice) && e.contains("inspect-world"), "{e}");
    assert!(!rows.is_empty(), "the rows finished are written");
    for r in &rows {
        assert_eq!(r.error.as_deref(), Some(advice), "{}", r.sample_token);
        assert!(r.r.is_none() && r.cameras[0].image.contains("magicdrive-272x736"));
    }
    // The other way round: content where the 272x736 preset expects bars.
    let (o, _) = score(
        "magicdrive-272x736",
        Some(&shared_world().join("worlds/magicdrive")),
        &out.path().join("b.parquet"),
        &[],
    );
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("found bars none, geometry says left 64 top 356 right 64 (preset magicdrive-272x736); try --world magicdrive"), "{}", stderr(&o));
    // 424x800 against MagicDrive-V2: the same bars in another colour and other file names.
    let (o, _) = score(
        "magicdrive-424x800",
        Some(&shared_world().join("worlds/magicdrive")),
        &out.path().join("c.parquet"),
        &[],
    );
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));

    // --geometry-check warn scores them anyway and counts them; off says nothing.
    let (o, rows) =
        score("magicdrive", Some(&root), &out.path().join("warn.parquet"), &["--geometry-check", "warn", "--json"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(rows.iter().all(|r| r.status == "ok"));
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(summary["geometry_mismatches"].as_u64(), Some(VARIANT_FRAMES as u64), "{summary}");
    assert!(stderr(&o).contains("geometry_mismatch"), "{}", stderr(&o));
    let (o, _) =
        score("magicdrive", Some(&root), &out.path().join("off.parquet"), &["--geometry-check", "off", "--json"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(!stderr(&o).contains("geometry_mismatch"), "{}", stderr(&o));
}

#[test]
fn one_mismatched_frame_among_good_ones_is_an_error_row_and_the_run_goes_on() {
    // A root of MagicDrive 224x400 files, one frame of which comes from the 272x736 root.
    let world = shared_world();
    let dir = tempfile::tempdir().unwrap();
    let (good, bad) = (world.join("worlds/magicdrive"), world.join("worlds/magicdrive-272x736"));
    let odd: nrseg_schemas::drift::DriftFile =
        serde_json::from_slice(&std::fs::read(bad.join("drift.json")).unwrap()).unwrap();
    let odd_token = odd.frames[2].sample_token.to_string();
    let index = nrseg_schemas::nuscenes::index::NuScenesIndex::load(world, VERSION).unwrap();
    let odd_stems: Vec<String> = nrseg_schemas::nuscenes::CAMERAS
        .iter()
        .map(|c| {
            let sd = index.key_frame(odd.frames[2].sample_token, c).unwrap();
            nrseg_schemas::nuscenes::index::file_stem(&sd.filename).to_owned()
        })
        .collect();
    for cam in nrseg_schemas::nuscenes::CAMERAS {
        std::fs::create_dir(dir.path().join(cam)).unwrap();
        for e in std::fs::read_dir(good.join(cam)).unwrap() {
            let name = e.unwrap().file_name();
            let from_bad = odd_stems.iter().any(|s| name.to_string_lossy().starts_with(s.as_str()));
            symlink((if from_bad { &bad } else { &good }).join(cam).join(&name), dir.path().join(cam).join(&name))
                .unwrap();
        }
    }
    let out = dir.path().join("mixed.parquet");
    let (o, rows) = score("magicdrive", Some(dir.path()), &out, &[]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert_eq!(rows.len(), VARIANT_FRAMES);
    for r in &rows {
        if r.sample_token == odd_token {
            assert!(
                r.error.as_deref().is_some_and(|e| e.starts_with("geometry_mismatch: found bars left 64 top 356")),
                "{:?}",
                r.error
            );
        } else {
            assert_eq!(r.status, "ok", "{:?}", r.error);
        }
    }
}

#[test]
fn inspect_world_names_the_preset_of_every_fixture_root() {
    let world = shared_world();
    let roots: Vec<(String, &str)> =
        [("worlds/magicdrive".to_owned(), "magicdrive"), ("worlds/perldiff".to_owned(), "perldiff")]
            .into_iter()
            .chain(VARIANT_ROOTS.iter().map(|(r, p)| ((*r).to_owned(), *p)))
            .collect();
    for (root, preset) in roots {
        let dir = world.join(&root);
        let mut c = Command::new(env!("CARGO_BIN_EXE_pgcm-score"));
        let o = c.args(["inspect-world", "--world-root", dir.to_str().unwrap(), "--json"]).output().unwrap();
        assert_eq!(o.status.code(), Some(0), "{root}: {}", stderr(&o));
        let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        // PerLDiff and BEVControl share file names and size; the first preset that fits wins.
        assert_eq!(report["preset"].as_str(), Some(preset), "{root}: {report:#}");
        assert_eq!(report["flags"].as_str(), Some(format!("--world {preset}").as_str()), "{root}");
        let text = Command::new(env!("CARGO_BIN_EXE_pgcm-score"))
            .args(["inspect-world", "--world-root", dir.to_str().unwrap()])
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&text.stdout);
        assert!(text.contains(&format!("--world {preset}")) && text.contains("bars"), "{root}: {text}");
        eprintln!("{text}");
    }
    // A directory of something else: exit 2, naming what is missing.
    let o = Command::new(env!("CARGO_BIN_EXE_pgcm-score"))
        .args(["inspect-world", "--world-root", world.join("maps").to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("no camera directory"), "{}", stderr(&o));
}

#[test]
fn no_frame_of_any_fixture_root_disagrees_with_its_own_preset_night_included() {
    use nrseg_fixtures::WORLD_ROOTS;
    use pgcm::bars::{MATCH_TOLERANCE, find_bars, frame_mismatch};
    use pgcm::world::World;
    let world = shared_world();
    let index = nrseg_schemas::nuscenes::index::NuScenesIndex::load(world, VERSION).unwrap();
    // Each root with its preset; the real images too, as a world of their own (no geometry
    // stated: the whole frame, no padding). Night: perldiff-night, and the night scenes' real
    // images and MagicDrive frames.
    let mut roots: Vec<(String, World)> = WORLD_ROOTS
        .iter()
        .map(|r| {
            let name = r.trim_start_matches("worlds/").trim_end_matches("-night");
            (r.to_string(), World::new(name, "", world.join(r), None, None).unwrap())
        })
        .chain(
            VARIANT_ROOTS.iter().map(|(r, p)| (r.to_string(), World::new(p, "", world.join(r), None, None).unwrap())),
        )
        .collect();
    let real = World::new("real", "", world.to_owned(), Some("samples/{camera}/{basename}.jpg"), None).unwrap();
    roots.push(("samples".to_owned(), real));
    for (root, w) in &roots {
        let samples: Vec<nrseg_schemas::Token> = if root == "samples" {
            index.samples().iter().map(|s| s.token).collect()
        } else {
            let d: nrseg_schemas::drift::DriftFile =
                serde_json::from_slice(&std::fs::read(world.join(root).join("drift.json")).unwrap()).unwrap();
            d.frames.iter().map(|f| f.sample_token).collect()
        };
        let (mut frames, mut cameras, mut cameras_off, mut deepest) = (0, 0, 0, 0u32);
        for &sample in &samples {
            let images: Vec<image::RgbImage> = nrseg_schemas::nuscenes::CAMERAS
                .iter()
                .map(|c| {
                    let sd = index.key_frame(sample, c).unwrap();
                    let path = w.image_path(c, nrseg_schemas::nuscenes::index::file_stem(&sd.filename));
                    image::open(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).to_rgb8()
                })
                .collect();
            assert_eq!(frame_mismatch(w, images.iter()), None, "{root}: frame {sample}");
            frames += 1;
            // Per camera, how far its own bars are from the preset's: the margin the frame rule
            // does not need here.
            for img in &images {
                cameras += 1;
                let found = find_bars(img).padding.edges();
                let stated = w.geometry.padding().edges();
                let off = found.iter().zip(stated).map(|(f, s)| f.abs_diff(s)).max().unwrap_or(0);
                deepest = deepest.max(off);
                cameras_off += usize::from(off > MATCH_TOLERANCE);
            }
        }
        // Smooth sky in a lossless PerLDiff PNG can read as a bar in one camera; never in all six.
        eprintln!(
            "{root} ({}): {frames} frames agree; cameras whose own bars differ from the geometry's by more than \
             {MATCH_TOLERANCE} px: {cameras_off} of {cameras}, largest difference {deepest} px",
            w.name
        );
    }
}
