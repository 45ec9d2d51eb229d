//! World adapters and `--resume` against the fixture world: MagicDrive's two layouts and its
//! identity geometry, stated geometries and the aspect check, NRSeg's mask directories per
//! world, and resumes that retry errors and refuse to mix runs.

use std::os::unix::fs::symlink;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use nrseg_fixtures::{LABELS_DIR, LABELS_REF_DIR, VERSION, segmenter_model, shared_world};
use nrseg_schemas::manifest::{self, ManifestRow};
use nrseg_schemas::nuscenes::index::file_stem;
use nrseg_schemas::splits::SplitsFile;
use pgcm::geometry::camera::ImageTransform;
use pgcm::masks::Mask;
use pgcm::pipeline::jobs;
use pgcm::reference::{Reference, ReferenceSettings};
use pgcm::score::{Counts, EmptyRule};
use pgcm::world::ImageGeometry;

fn pgcm(args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_pgcm-score"));
    c.env_remove("PGCM_MODEL").env_remove("NUSCENES_DATAROOT");
    c.args(["--dataroot", shared_world().to_str().unwrap(), "--version", VERSION, "--quiet", "--workers", "2"]);
    c.args(args);
    c
}

fn run(args: &[&str]) -> Output {
    pgcm(args).output().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn model() -> String {
    segmenter_model().display().to_string()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The real images' trainId labels as a `--masks` template.
fn real_labels() -> String {
    format!("{}/{LABELS_DIR}/{{camera}}/{{basename}}.png", shared_world().display())
}

fn reference() -> Reference {
    Reference::open(shared_world(), VERSION, ReferenceSettings::default()).unwrap()
}

/// The first `n` samples of the val split, in the scorer's order.
fn first_val_samples(r: &Reference, n: usize) -> Vec<nrseg_schemas::Token> {
    let splits = SplitsFile::for_dataset(shared_world(), None).unwrap();
    jobs::select(&r.index, Some(&splits.splits.val), None, Some(n))
}

/// The rows without the image paths, which name the root they were read from.
fn without_paths(rows: &[ManifestRow]) -> Vec<ManifestRow> {
    let mut rows = rows.to_vec();
    for c in rows.iter_mut().flat_map(|r| r.cameras.iter_mut()) {
        c.image.clear();
    }
    rows
}

#[test]
fn magicdrive_scores_the_same_from_its_own_layout_and_from_the_samples_copy() {
    let own = shared_world().join("worlds/magicdrive");
    assert!(own.join("CAM_FRONT").is_dir() && !own.join("samples").exists(), "the fixture writes MagicDrive's layout");
    // NRSeg's copy and the pre-generated download: the same files one `samples/` level down.
    let copy = tempfile::tempdir().unwrap();
    symlink(&own, copy.path().join("samples")).unwrap();
    let out = tempfile::tempdir().unwrap();
    let score = |root: &Path, name: &str| {
        let path = out.path().join(name);
        let o = run(&[
            "--world",
            "magicdrive",
            "--world-root",
            s(root),
            "--model",
            &model(),
            "--limit",
            "3",
            "--preprocess",
            "direct",
            "--input-size",
            "384x256",
            "--out",
            s(&path),
        ]);
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        manifest::read(&path).unwrap()
    };
    let (a, b) = (score(&own, "own.parquet"), score(copy.path(), "copy.parquet"));
    assert_eq!(a.rows.len(), 3);
    assert!(a.rows.iter().all(|r| r.status == "ok" && r.r.is_some()));
    assert_eq!(without_paths(&a.rows), without_paths(&b.rows));
    assert!(a.rows[0].cameras[0].image.contains("/worlds/magicdrive/CAM_FRONT/"), "{}", a.rows[0].cameras[0].image);
    assert!(b.rows[0].cameras[0].image.contains("/samples/CAM_FRONT/"), "{}", b.rows[0].cameras[0].image);
    assert!(a.metadata["pgcm.world_layout"].contains("val_set_gen.py"), "{:?}", a.metadata);
    assert!(b.metadata["pgcm.world_layout"].contains("samples"), "{:?}", b.metadata);
    assert_eq!(a.metadata["pgcm.geometry"], "crop=0,4,1600,896,back-resize=1600x896,pad-top=4");
}

fn read_mask(path: &Path) -> Mask {
    let img = image::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).to_luma8();
    Mask { width: img.width(), height: img.height(), data: img.as_raw().iter().map(|&v| u8::from(v > 127)).collect() }
}

#[test]
fn magicdrive_identity_geometry_matches_the_renderers_reference_mask() {
    // MagicDrive's file is the real frame below its 4 padding rows, so M_r through the preset at
    // full resolution is the renderer's own reference road mask of the real camera with those
    // rows cleared. The old "resize to 896 rows, pad 4" geometry is off by up to 4 px at the
    // bottom and is measured alongside.
    let r = reference();
    let g = ImageGeometry::MAGICDRIVE;
    let old = ImageTransform::resize_pad(1600, 900, 1600, 896, 0, 4, 1600, 900);
    let (mut worst, mut worst_old) = (1.0f64, 1.0f64);
    for sample in first_val_samples(&r, 4) {
        let frame = r.frame(sample).unwrap();
        let road = r.road_labels(&frame).unwrap();
        for (cam, view) in frame.cameras.iter().enumerate() {
            let t = g.check(1600, 900).unwrap();
            let region = g.region(&t);
            assert_eq!(region, (0, 1600, 4, 900));
            let ours = r.masks_in(&frame, &road, cam, &t, region).mr;
            let path = shared_world()
                .join(LABELS_REF_DIR)
                .join(view.channel)
                .join(format!("{}.png", file_stem(&view.filename)));
            let truth = read_mask(&path).clipped(region);
            let c = Counts::of(&ours, &truth);
            // Cameras that see road worth the name (1 % of the image), as fixture_reference.rs.
            if c.reference.max(c.segmented) * 100 < 1600 * 900 {
                continue;
            }
            let iou = c.iou(EmptyRule::Perfect).unwrap();
            let iou_old =
                Counts::of(&r.masks_in(&frame, &road, cam, &old, region).mr, &truth).iou(EmptyRule::Perfect).unwrap();
            worst = worst.min(iou);
            worst_old = worst_old.min(iou_old);
            assert!(iou >= 0.999, "{}: IoU {iou:.4}", path.display());
        }
    }
    eprintln!("lowest camera IoU against the renderer: identity {worst:.4}, old 896-row resize {worst_old:.4}");
    assert!(worst > worst_old, "identity {worst:.4} vs old {worst_old:.4}");
}

/// A world root of `n` real frames for a custom `--layout`: the real images through `edit`.
fn edited_real_root(
    samples: &[nrseg_schemas::Token],
    edit: impl Fn(image::RgbImage) -> image::RgbImage,
) -> tempfile::TempDir {
    let r = reference();
    let dir = tempfile::tempdir().unwrap();
    for &sample in samples {
        for view in r.frame(sample).unwrap().cameras {
            let img = image::open(shared_world().join(&view.filename)).unwrap().to_rgb8();
            let dst = dir.path().join(view.channel).join(format!("{}.png", file_stem(&view.filename)));
            std::fs::create_dir_all(dst.parent().unwrap()).unwrap();
            edit(img).save(&dst).unwrap();
        }
    }
    dir
}

#[test]
fn a_cropped_output_without_a_stated_geometry_is_an_error_row_naming_both_sizes() {
    let r = reference();
    let samples = first_val_samples(&r, 1);
    let root = edited_real_root(&samples, |img| image::imageops::crop_imm(&img, 0, 20, 1600, 880).to_image());
    let out = tempfile::tempdir().unwrap();
    let labels = real_labels();
    let base = ["--world", "cropped", "--world-root", s(root.path()), "--layout", "{camera}/{basename}.png"];
    let base: Vec<&str> = base.into_iter().chain(["--masks", &labels, "--limit", "1"]).collect();
    let path = out.path().join("a.parquet");
    let o = run(&[&base[..], &["--out", s(&path)]].concat());
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let rows = manifest::read(&path).unwrap().rows;
    let e = rows[0].error.as_deref().unwrap();
    assert!(e.contains("1600x880") && e.contains("1600x900") && e.contains("--geometry"), "{e}");
    // Stated, the crop is scored: the labels of the whole frame, nearest-resized, against M_r of
    // the cropped view, on the real frame's geometry.
    let path = out.path().join("b.parquet");
    let o = run(&[&base[..], &["--geometry", "crop=0,20,1600,880", "--out", s(&path)]].concat());
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let m = manifest::read(&path).unwrap();
    assert!(m.rows[0].r.is_some());
    assert_eq!(m.metadata["pgcm.geometry"], "crop=0,20,1600,880");
}

/// A world root in NRSeg's layout for `world`: the fixture's images one `samples/` level down
/// (symlinked) and the real images' trainId labels as NRSeg's masks of the first `n` val frames.
fn nrseg_root(world: &str, samples: &[nrseg_schemas::Token]) -> tempfile::TempDir {
    let r = reference();
    let dir = tempfile::tempdir().unwrap();
    let fixture = shared_world().join("worlds").join(world);
    let images = if world == "magicdrive" { fixture } else { fixture.join("samples") };
    symlink(images, dir.path().join("samples")).unwrap();
    for &sample in samples {
        for view in r.frame(sample).unwrap().cameras {
            let stem = file_stem(&view.filename);
            let labels = image::open(shared_world().join(LABELS_DIR).join(view.channel).join(format!("{stem}.png")))
                .unwrap()
                .to_luma8();
            let dst = match world {
                "perldiff" => format!("new_nuscenes_semanti_mask_mask2former/{}/{stem}.png", view.channel),
                "magicdrive" => format!("new_semantic_mask_mask2former/{}/{stem}_gen_0.jpg", view.channel),
                _ => format!("nuscenes_semanti_mask_mask2former/{}/{stem}.png", view.channel),
            };
            let dst = dir.path().join(dst);
            std::fs::create_dir_all(dst.parent().unwrap()).unwrap();
            labels.save(&dst).unwrap();
        }
    }
    dir
}

#[test]
fn nrseg_masks_are_read_from_each_worlds_directory() {
    // The real images' labels stand in for NRSeg's masks: each world then scores the geometry of
    // its own preset, close to 1; MagicDrive's masks are JPEG, counted and warned about once.
    let r = reference();
    let samples = first_val_samples(&r, 2);
    for world in ["perldiff", "magicdrive", "bevcontrol"] {
        let root = nrseg_root(world, &samples);
        let out = root.path().join("s.parquet");
        let o = run(&[
            "--world",
            world,
            "--world-root",
            s(root.path()),
            "--masks",
            "nrseg",
            "--limit",
            "2",
            "--json",
            "--out",
            s(&out),
        ]);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(0), "{world}: {err}");
        let summary: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        let rows = manifest::read(&out).unwrap().rows;
        let mean = rows.iter().map(|r| r.r.unwrap()).sum::<f64>() / rows.len() as f64;
        eprintln!("{world}: mean R {mean:.4} with NRSeg-layout masks");
        assert!(mean > 0.9, "{world}: mean R {mean:.4}");
        let jpeg = if world == "magicdrive" { 12 } else { 0 };
        assert_eq!(summary["jpeg_label_maps"], jpeg, "{world}: {summary}");
        assert_eq!(err.matches("JPEG label maps").count(), usize::from(jpeg > 0), "{world}: {err}");
    }
}

#[test]
fn a_resume_with_another_score_size_or_model_is_refused_naming_the_keys() {
    let out = tempfile::tempdir().unwrap();
    let path = out.path().join("s.parquet");
    let masks = real_labels();
    let base = ["--world", "perldiff", "--limit", "2", "--out", s(&path)];
    let o = run(&[&base[..], &["--masks", &masks]].concat());
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    // Resuming with the same flags is fine.
    let o = run(&[&base[..], &["--masks", &masks, "--resume"]].concat());
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let before = std::fs::read(&path).unwrap();
    for (extra, keys) in [
        (vec!["--masks", &masks, "--score-size", "192x128"], vec!["pgcm.score_settings"]),
        (vec!["--model", &model()], vec!["pgcm.model_sha256", "pgcm.score_settings"]),
        (vec!["--masks", &masks, "--split", "all"], vec!["pgcm.split"]),
    ] {
        let o = run(&[&base[..], &extra[..], &["--resume"]].concat());
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{extra:?}: {err}");
        for key in keys {
            assert!(err.contains(key), "{extra:?}: {err}");
        }
        assert!(!err.contains("pgcm.world in"), "{extra:?}: {err}");
        assert_eq!(std::fs::read(&path).unwrap(), before, "a refused resume leaves the manifest alone");
    }
}

#[test]
fn a_resume_retries_error_rows_and_they_turn_ok_once_fixed() {
    let r = reference();
    let samples = first_val_samples(&r, 3);
    let root = edited_real_root(&samples, |img| img);
    let view = &r.frame(samples[1]).unwrap().cameras[2];
    let victim = root.path().join(view.channel).join(format!("{}.png", file_stem(&view.filename)));
    let hidden = victim.with_extension("hidden");
    std::fs::rename(&victim, &hidden).unwrap();
    let out = root.path().join("s.parquet");
    let labels = real_labels();
    let base = ["--world", "real", "--world-root", s(root.path()), "--layout", "{camera}/{basename}.png"];
    let base: Vec<&str> =
        base.into_iter().chain(["--masks", &labels, "--limit", "3", "--json", "--out", s(&out)]).collect();
    let o = run(&base);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let summary = |o: &Output| -> serde_json::Value { serde_json::from_slice(&o.stdout).unwrap() };
    // --keep-errors keeps the error row; nothing is scored.
    let o = run(&[&base[..], &["--resume", "--keep-errors"]].concat());
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert_eq!((summary(&o)["scored_now"].as_u64(), summary(&o)["failed"].as_u64()), (Some(0), Some(1)));
    // Still missing: retried, still an error.
    let o = run(&[&base[..], &["--resume"]].concat());
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert_eq!(summary(&o)["retried_errors"].as_u64(), Some(1));
    // Fixed: retried and ok; the other rows are kept as they were.
    std::fs::rename(&hidden, &victim).unwrap();
    let kept = manifest::read(&out).unwrap().rows;
    let o = run(&[&base[..], &["--resume"]].concat());
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!((summary(&o)["scored_now"].as_u64(), summary(&o)["retried_errors"].as_u64()), (Some(1), Some(1)));
    let rows = manifest::read(&out).unwrap().rows;
    assert!(rows.iter().all(|r| r.status == "ok"), "{rows:?}");
    assert_eq!(rows[0], kept[0]);
    assert_eq!(rows[1].sample_token, samples[1].to_string());
}

#[test]
fn split_scenes_missing_from_the_tables_warn_or_refuse() {
    let dir = tempfile::tempdir().unwrap();
    let splits = dir.path().join("splits.json");
    let mut file: serde_json::Value =
        serde_json::from_slice(&std::fs::read(shared_world().join("splits.json")).unwrap()).unwrap();
    let val = file["splits"]["val"].as_array_mut().unwrap();
    let n = val.len() + 2;
    val.extend(["scene-9998".into(), "scene-9999".into()]);
    std::fs::write(&splits, file.to_string()).unwrap();
    let out = dir.path().join("s.parquet");
    let labels = real_labels();
    let base = ["--world", "perldiff", "--masks", &labels, "--splits-file", s(&splits), "--limit", "1"];
    let o = run(&[&base[..], &["--out", s(&out)]].concat());
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(0), "{err}");
    assert!(err.contains(&format!("names 2 of its {n} scenes")) && err.contains("scene-9998, scene-9999"), "{err}");
    let o = run(&[&base[..], &["--strict-split", "--out", s(&dir.path().join("t.parquet"))]].concat());
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("--strict-split"), "{}", stderr(&o));
}

#[test]
fn the_model_and_the_dataroot_can_come_from_the_environment() {
    // The README's command: `pgcm-score --world perldiff --out scores.parquet`.
    let dir = tempfile::tempdir().unwrap();
    let out: PathBuf = dir.path().join("scores.parquet");
    let o = Command::new(env!("CARGO_BIN_EXE_pgcm-score"))
        .env("NUSCENES_DATAROOT", shared_world())
        .env("PGCM_MODEL", segmenter_model())
        .args(["--version", VERSION, "--quiet", "--limit", "1", "--world", "perldiff", "--out", s(&out)])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let m = manifest::read(&out).unwrap();
    assert!(m.metadata.contains_key("pgcm.model_sha256"));
    // A model from the environment gives way to --masks; one on the command line does not.
    let labels = real_labels();
    let masks = ["--masks", labels.as_str()];
    let o = Command::new(env!("CARGO_BIN_EXE_pgcm-score"))
        .env("NUSCENES_DATAROOT", shared_world())
        .env("PGCM_MODEL", segmenter_model())
        .args(["--version", VERSION, "--quiet", "--limit", "1", "--world", "perldiff", "--out"])
        .arg(dir.path().join("m.parquet"))
        .args(masks)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let o =
        run(&[&["--world", "perldiff", "--model", &model(), "--out", s(&dir.path().join("x.parquet"))], &masks[..]]
            .concat());
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
}

#[test]
fn variant_all_scores_every_variant_root_into_one_manifest_and_resumes_by_variant() {
    let out = tempfile::tempdir().unwrap();
    let model = model();
    let score = |name: &str, extra: &[&str]| {
        let path = out.path().join(name);
        let flags = ["--world", "perldiff", "--model", &model, "--preprocess", "direct", "--input-size", "384x256"];
        let o = run(&[&flags[..], extra, &["--json", "--out", s(&path)]].concat());
        assert_eq!(o.status.code(), Some(0), "{extra:?}: {}", stderr(&o));
        let summary: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        (manifest::read(&path).unwrap(), summary)
    };
    let (all, _) = score("all.parquet", &["--variant", "all", "--limit", "2"]);
    let (day, _) = score("day.parquet", &["--limit", "2"]);
    let (night, _) = score("night.parquet", &["--variant", "night", "--limit", "2"]);
    // The fixture has perldiff and perldiff-night: the default variant's block, then night's,
    // each row what a run of that variant alone gives.
    assert_eq!(all.rows, [day.rows.clone(), night.rows.clone()].concat());
    assert!(night.rows.iter().all(|r| r.variant == "night" && r.cameras[0].image.contains("/perldiff-night/")));
    assert_ne!(day.rows[0].r, night.rows[0].r, "the two variants are different images");
    let worlds = pgcm::world::worlds_from_metadata(&all.metadata["pgcm.world"]).unwrap();
    assert_eq!(worlds.iter().map(|w| w.variant.as_str()).collect::<Vec<_>>(), ["", "night"]);

    // Interrupted after one sample of each variant, resumed: the same sample in the other
    // variant is not "done", and the result is the uninterrupted run's.
    let (_, first) = score("resumed.parquet", &["--variant", "all", "--limit", "1"]);
    assert_eq!(first["frames"].as_u64(), Some(2));
    let (resumed, summary) = score("resumed.parquet", &["--variant", "all", "--limit", "2", "--resume"]);
    assert_eq!(summary["scored_now"].as_u64(), Some(2), "{summary}");
    assert_eq!(resumed.rows, all.rows);
    // A resume of one variant's run with every variant is another world: refused.
    let o = run(&[
        "--world",
        "perldiff",
        "--variant",
        "all",
        "--model",
        &model,
        "--preprocess",
        "direct",
        "--input-size",
        "384x256",
        "--limit",
        "2",
        "--resume",
        "--out",
        s(&out.path().join("day.parquet")),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("pgcm.world"), "{}", stderr(&o));
}
