//! The perspective head's labels against the fixture renderer: the drivable channel of a real
//! frame's perspective labels, at the feature stride of the network's input view, agrees with
//! the renderer's own reference road mask (`labels_ref/`, drawn by forward projection with a
//! depth buffer, not by the scorer's back-projection) at the real-image pixel under each
//! feature cell's centre.

use nalgebra::Vector3;
use nrseg::data::manifest::SyntheticSet;
use nrseg::data::perspective::{PV_CLASSES, PvLabelSource};
use nrseg::data::sample::CameraPose;
use nrseg::data::sample::prepare;
use nrseg::data::views::Views;
use nrseg::data::{Augment, Dataset, FramePlan, ImageChoice};
use nrseg_fixtures::{LABELS_REF_DIR, VERSION, shared_world};
use nrseg_schemas::nuscenes::index::file_stem;
use pgcm::bev::BevClass;
use pgcm::reference::{Reference, ReferenceSettings};

/// The network input `(W, H)` and feature stride of these tests.
const INPUT: (u32, u32) = (704, 256);
const STRIDE: u32 = 8;

/// A dataset over the fixture world that prepares perspective labels, from `masks` where given.
fn dataset(masks: Option<String>) -> Dataset {
    dataset_with(masks, PvLabelSource::Projected)
}

fn dataset_with(masks: Option<String>, pv_labels: PvLabelSource) -> Dataset {
    Dataset {
        reference: Reference::open(shared_world(), VERSION, ReferenceSettings::default()).unwrap(),
        synthetic: SyntheticSet::default(),
        input_size: INPUT,
        pv_stride: Some(STRIDE),
        pv_masks: masks,
        pv_labels,
        views: Views::default(),
        camera_pose: CameraPose::default(),
        depth: None,
    }
}

/// The evaluation view of a sample's real images.
fn real_frame(sample: nrseg_schemas::Token, labelled: bool) -> FramePlan {
    FramePlan {
        sample,
        images: ImageChoice::Real,
        labelled,
        augment: Augment::Eval,
        teacher_view: false,
        previous: None,
    }
}

/// Sample `k` of every scene.
fn samples(d: &Dataset, k: usize) -> Vec<nrseg_schemas::Token> {
    let index = &d.reference.index;
    index.scenes().iter().filter_map(|s| index.scene_samples(s).nth(k)).map(|s| s.token).collect()
}

#[test]
fn projected_drivable_labels_agree_with_the_renderers_road_mask() {
    let world = shared_world();
    let dataset = dataset(None);
    let samples = [samples(&dataset, 0), samples(&dataset, 1)].concat();
    let (input, stride) = (INPUT, STRIDE);
    let (fw, fh) = (input.0 / stride, input.1 / stride);
    let classes = BevClass::ALL.len();
    let (mut agree, mut total, mut road) = (0_u64, 0_u64, 0_u64);
    for &sample in &samples {
        let plan = real_frame(sample, true);
        let host = prepare(&dataset, &plan).unwrap();
        let pv = &host.pv_labels.as_ref().expect("perspective labels were asked for").labels;
        assert_eq!(pv.len(), 6 * classes * (fw * fh) as usize);
        let frame = dataset.reference.frame(sample).unwrap();
        for (cam, view) in frame.cameras.iter().enumerate() {
            let real = (view.camera.width, view.camera.height);
            let to_real = dataset.views.eval(real, input).affine.matrix().try_inverse().unwrap();
            let stem = file_stem(&view.filename);
            let path = world.join(LABELS_REF_DIR).join(view.channel).join(format!("{stem}.png"));
            let truth = image::open(&path).unwrap().to_luma8();
            let drivable = &pv[(cam * classes) * (fw * fh) as usize..][..(fw * fh) as usize];
            for i in 0..fh {
                for j in 0..fw {
                    let centre = Vector3::new(
                        (f64::from(j) + 0.5) * f64::from(stride),
                        (f64::from(i) + 0.5) * f64::from(stride),
                        1.0,
                    );
                    let p = to_real * centre;
                    let (x, y) = (p.x.floor(), p.y.floor());
                    if x < 0.0 || y < 0.0 || x >= f64::from(real.0) || y >= f64::from(real.1) {
                        continue;
                    }
                    let t = u8::from(truth.get_pixel(x as u32, y as u32).0[0] > 127);
                    let ours = drivable[(i * fw + j) as usize];
                    agree += u64::from(t == ours);
                    road += u64::from(t);
                    total += 1;
                }
            }
        }
    }
    let share = agree as f64 / total as f64;
    eprintln!("{total} feature cells of {} samples, {road} road; agreement {share:.4}", samples.len());
    assert!(road > total / 20, "the check needs road in view: {road} of {total}");
    assert!(share > 0.97, "perspective drivable labels agree with the renderer on {share:.4} of cells");
}

#[test]
fn mask_labels_agree_with_projected_ones_and_label_unlabelled_frames() {
    let template = format!("{{dataroot}}/{}/{{camera}}/{{basename}}.png", nrseg_fixtures::LABELS_DIR);
    let (with_masks, projected) = (dataset(Some(template)), dataset(None));
    let samples = samples(&projected, 3);
    let (input, stride) = (INPUT, STRIDE);
    let plane = ((input.0 / stride) * (input.1 / stride)) as usize;
    let classes = BevClass::ALL.len();
    let channel = |c: BevClass| BevClass::ALL.iter().position(|&k| k == c).unwrap();
    let (mut agree, mut total) = ([0_u64; 2], 0_u64);
    for &sample in &samples {
        for labelled in [true, false] {
            let plan = real_frame(sample, labelled);
            let m = prepare(&with_masks, &plan).unwrap().pv_labels.unwrap();
            // Every camera has a mask: drivable and walkway are labels, the rest are not.
            let expected: Vec<u8> = (0..6)
                .flat_map(|_| BevClass::ALL.map(|c| u8::from(matches!(c, BevClass::Drivable | BevClass::Walkway))))
                .collect();
            assert_eq!(m.valid, expected, "labelled = {labelled}");
            let p = prepare(&projected, &plan).unwrap().pv_labels.unwrap();
            if !labelled {
                assert!(p.valid.iter().all(|&v| v == 0), "an unlabelled frame without masks has no perspective label");
                continue;
            }
            for cam in 0..6 {
                for (k, class) in [BevClass::Drivable, BevClass::Walkway].into_iter().enumerate() {
                    let at = (cam * classes + channel(class)) * plane;
                    let (a, b) = (&m.labels[at..at + plane], &p.labels[at..at + plane]);
                    agree[k] += a.iter().zip(b).filter(|(x, y)| x == y).count() as u64;
                }
                total += plane as u64;
            }
        }
    }
    let share = agree.map(|a| a as f64 / total as f64);
    eprintln!("mask vs projected agreement: drivable {:.4}, walkway {:.4}", share[0], share[1]);
    // The masks show occlusion by scenery and beyond-range surfaces the projection does not.
    assert!(share[0] > 0.95 && share[1] > 0.9, "{share:?}");
}

#[test]
fn mask_labels_are_the_releases_six_classes_of_every_image() {
    // The fixture's trainId maps of the real images, under the `real` set of a
    // `pgcm-score --save-trainids` directory.
    let dir = tempfile::tempdir().unwrap();
    std::os::unix::fs::symlink(shared_world().join(nrseg_fixtures::LABELS_DIR), dir.path().join("real")).unwrap();
    let template = format!("{}/{{set}}/{{camera}}/{{basename}}.png", dir.path().display());
    let masks = dataset_with(Some(template), PvLabelSource::Masks);
    // The same maps read as `projected` labels' drivable channel (trainId 0, road).
    let roads = dataset(Some(format!("{{dataroot}}/{}/{{camera}}/{{basename}}.png", nrseg_fixtures::LABELS_DIR)));
    let plane = ((INPUT.0 / STRIDE) * (INPUT.1 / STRIDE)) as usize;
    let classes = PV_CLASSES.len();
    let drivable = BevClass::ALL.iter().position(|&k| k == BevClass::Drivable).unwrap();
    let road = PV_CLASSES.iter().position(|&c| c == "road").unwrap();
    let mut seen = [0_u64; 6];
    for sample in samples(&masks, 2) {
        for labelled in [true, false] {
            let plan = real_frame(sample, labelled);
            let m = prepare(&masks, &plan).unwrap().pv_labels.unwrap();
            assert!(m.valid.iter().all(|&v| v == 1), "every class of every camera is a label (labelled = {labelled})");
            let r = prepare(&roads, &plan).unwrap().pv_labels.unwrap();
            for cam in 0..6 {
                let at = |c: usize| (cam * classes + c) * plane;
                // One class per cell.
                for cell in 0..plane {
                    let hot: u8 = (0..classes).map(|c| m.labels[at(c) + cell]).sum();
                    assert_eq!(hot, 1, "camera {cam}, cell {cell}");
                }
                for (c, n) in seen.iter_mut().enumerate() {
                    *n += m.labels[at(c)..at(c) + plane].iter().map(|&v| u64::from(v)).sum::<u64>();
                }
                assert_eq!(&m.labels[at(road)..at(road) + plane], &r.labels[at(drivable)..at(drivable) + plane]);
            }
        }
    }
    eprintln!("cells per class {PV_CLASSES:?}: {seen:?}");
    assert!(seen[0] > 0 && seen[road] > 0, "background and road appear: {seen:?}");

    // A missing map is an error naming the file.
    let empty = tempfile::tempdir().unwrap();
    let missing = dataset_with(
        Some(format!("{}/{{set}}/{{camera}}/{{basename}}.png", empty.path().display())),
        PvLabelSource::Masks,
    );
    let plan = real_frame(samples(&missing, 0)[0], true);
    let e = prepare(&missing, &plan).unwrap_err().to_string();
    assert!(e.contains(&empty.path().join("real").display().to_string()) && e.contains("--save-trainids"), "{e}");
}
