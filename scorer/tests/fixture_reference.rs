//! The reference masks on the fixture world, checked against the fixture renderer: a separate
//! implementation that draws the world by forward projection of triangulated polygons with a
//! depth buffer and writes its own reference road mask per real image (`labels_ref/`).

mod common;

use nrseg_fixtures::{LABELS_REF_DIR, VERSION, shared_world};
use nrseg_schemas::drift::GrossError;
use nrseg_schemas::nuscenes::CAMERAS;
use nrseg_schemas::nuscenes::index::{NuScenesIndex, file_stem};
use pgcm::geometry::camera::ImageTransform;
use pgcm::masks::Mask;
use pgcm::reference::{Reference, ReferenceSettings};
use pgcm::score::{Counts, EmptyRule};

fn reference() -> Reference {
    Reference::open(shared_world(), VERSION, ReferenceSettings::default()).expect("fixture world opens")
}

fn read_mask(path: &std::path::Path) -> Mask {
    let img = image::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).to_luma8();
    Mask { width: img.width(), height: img.height(), data: img.as_raw().iter().map(|&v| u8::from(v > 127)).collect() }
}

fn iou(a: &Mask, b: &Mask) -> f64 {
    Counts::of(a, b).iou(EmptyRule::Perfect).unwrap()
}

#[test]
fn the_index_pairs_every_camera_and_synthetic_file_name() {
    let index = NuScenesIndex::load(shared_world(), VERSION).unwrap();
    assert_eq!(index.scenes().len(), 6);
    assert_eq!(index.samples().len(), 60);
    for sample in index.samples() {
        for cam in CAMERAS {
            let sd = index.key_frame(sample.token, cam).unwrap();
            assert_eq!(index.sensor(sd).channel, cam);
            let stem = file_stem(&sd.filename);
            assert_eq!(index.resolve_synthetic(&format!("x/{cam}/{stem}.png")).unwrap().token, sd.token);
            assert_eq!(index.resolve_synthetic(&format!("{stem}_gen_3.jpg")).unwrap().token, sd.token);
        }
        assert!(index.annotations(sample.token).unwrap().count() > 0);
    }
    assert!(index.resolve_synthetic("n000__CAM_FRONT__0.png").is_none());
}

#[test]
fn reference_road_matches_the_renderers_mask_in_every_camera() {
    // Per camera IoU >= 0.98 wherever the camera sees road worth the name (1 % of the image);
    // a camera that sees a 100-pixel sliver of road near the horizon can disagree on a handful of
    // pixels there, which says nothing about the geometry, so those count in the pooled IoU only.
    let r = reference();
    let (mut worst, mut inter, mut union) = ((1.0f64, String::new()), 0u64, 0u64);
    for sample in r.index.samples() {
        let frame = r.frame(sample.token).unwrap();
        let road = r.road_labels(&frame).unwrap();
        for (i, view) in frame.cameras.iter().enumerate() {
            let t = ImageTransform::identity(view.camera.width, view.camera.height);
            let ours = r.masks(&frame, &road, i, &t).mr;
            let path = shared_world()
                .join(LABELS_REF_DIR)
                .join(view.channel)
                .join(format!("{}.png", file_stem(&view.filename)));
            let theirs = read_mask(&path);
            let c = Counts::of(&ours, &theirs);
            (inter, union) = (inter + c.intersection, union + c.union);
            let v = c.iou(EmptyRule::Perfect).unwrap();
            if c.reference.max(c.segmented) * 100 >= u64::from(view.camera.width * view.camera.height) && v < worst.0 {
                worst = (v, path.display().to_string());
            }
        }
    }
    let pooled = inter as f64 / union as f64;
    eprintln!("pooled IoU {pooled:.4}, lowest camera IoU {:.4}", worst.0);
    assert!(pooled >= 0.99, "pooled IoU {pooled:.4}");
    assert!(worst.0 >= 0.98, "lowest IoU {:.4} at {}", worst.0, worst.1);
}

/// Road of a synthetic image as the fixture segmenter sees it, at `size`.
fn segmented_road(seg: &mut pgcm::segment::Segmenter, path: &std::path::Path, size: (u32, u32)) -> Mask {
    let img = image::open(path).unwrap().to_rgb8();
    // The network at the compared size: this test is about the geometry of the drift, and the
    // fixture segmenter reads colours, so NRSeg's 1536x1024 would only cost 16 times as much.
    let pre = pgcm::segment::Preprocess::Direct { input_size: size };
    let q = seg.infer(&[pre.run(&img).as_slice()]).unwrap().remove(0);
    let ids =
        pgcm::segment::semantic_map(&q, pgcm::segment::Postprocess::default(), pre.network_size(), size.0, size.1);
    Mask { width: size.0, height: size.1, data: ids.iter().map(|&t| u8::from(t == 0)).collect() }
}

#[test]
fn a_rigidly_drifted_frame_loses_the_iou_the_geometry_predicts() {
    // The drifted map, projected like the true one, predicts what the world model drew; the
    // segmented road of the synthetic image must lose as much IoU against the true M_r as the
    // drifted M_r does.
    let r = reference();
    let root = shared_world();
    let drift = common::drift("perldiff");
    let rt = pgcm::runtime::load(None).unwrap();
    let size = (384, 256);
    let mut seg = pgcm::segment::Segmenter::open(
        &rt,
        &nrseg_fixtures::segmenter_model(),
        &pgcm::segment::SegmenterOptions {
            preprocess: pgcm::segment::Preprocess::Direct { input_size: size },
            ..pgcm::segment::SegmenterOptions::default()
        },
    )
    .unwrap();
    let t = ImageTransform::resize(1600, 900, size.0, size.1);
    let mut checked = 0;
    // Frames with an object drift carry an error the map geometry does not predict.
    for f in drift.frames.iter().filter(|f| f.gross_error == GrossError::None && !f.has_object_drift()) {
        let frame = r.frame(f.sample_token).unwrap();
        let road = r.road_labels(&frame).unwrap();
        let (pred, cams) = common::predicted_ious(&r, f, &t);
        let obs: Vec<f64> = cams
            .iter()
            .map(|&(_, cam)| {
                let view = &frame.cameras[cam];
                let truth = r.masks(&frame, &road, cam, &t).mr;
                let path = root
                    .join("worlds/perldiff/samples")
                    .join(view.channel)
                    .join(format!("{}.png", file_stem(&view.filename)));
                iou(&truth, &segmented_road(&mut seg, &path, size))
            })
            .collect();
        let (p, o) = (common::mean(&pred), common::mean(&obs));
        assert!(
            (p - o).abs() < 0.06,
            "sample {}: shift {:?} rot {}: predicted R {p:.3}, observed {o:.3} ({pred:.3?} vs {obs:.3?})",
            f.sample_token,
            f.shift_m,
            f.rotation_deg
        );
        if f.is_exact() {
            assert!(o >= 0.95, "a zero-drift frame scores {o:.3}");
        } else if f.shift_norm() > 2.0 {
            assert!(p < 0.9, "a {} m shift should cost IoU: {p:.3}", f.shift_norm());
        }
        checked += 1;
    }
    assert!(checked >= 10, "{checked} rigid frames checked");
}
