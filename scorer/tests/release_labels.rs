//! `--raster release` is the NRSeg release's labels: `scripts/release_bev_labels.py` runs a port
//! of LSS's `get_local_map` and the release's `get_static` / `get_divider` (OpenCV's
//! `fillPoly` and `polylines`, through the nuscenes devkit's `NuScenesMap`) on every sample of
//! the fixture world, and `pgcm::bev::local_map` must give the same cells.
//!
//! The script's `--mutate holes` (the polygons' holes cut out, as the devkit does) must make the
//! comparison fail on the carpark, which has a hole: the check can tell the rules apart.

use std::path::Path;

mod label_oracle;

use nrseg_fixtures::{VERSION, shared_world};
use pgcm::bev::{BevClass, BevLabels, LabelSettings, RasterRule};
use pgcm::reference::{Reference, ReferenceSettings};

/// The script's labels of every sample, as `(token, labels)` in table order.
fn release_labels(dir: &Path, mutate: bool) -> Vec<(String, BevLabels)> {
    label_oracle::labels("release_bev_labels.py", dir, if mutate { &["--mutate", "holes"] } else { &[] })
}

/// Cells of class `c` where `a` and `b` differ.
fn differing(a: &BevLabels, b: &BevLabels, c: BevClass) -> usize {
    a.packed().iter().zip(b.packed()).filter(|(x, y)| (*x & c.bit() != 0) != (*y & c.bit() != 0)).count()
}

#[test]
fn release_labels_are_get_local_maps_cells_for_every_sample() {
    let dir = tempfile::tempdir().unwrap();
    let reference_labels = release_labels(&dir.path().join("release"), false);
    let settings = ReferenceSettings {
        bev: LabelSettings { raster: RasterRule::Release, ..LabelSettings::default() },
        ..ReferenceSettings::default()
    };
    let reference = Reference::open(shared_world(), VERSION, settings).unwrap();
    let mut ours = Vec::new();
    let mut present = [0usize; 6];
    for (token, expected) in &reference_labels {
        let sample = reference.index.samples().iter().find(|s| s.token.to_string() == *token).unwrap().token;
        let labels = reference.bev_labels(&reference.frame(sample).unwrap()).unwrap();
        for c in BevClass::ALL {
            present[c.index()] += usize::from(expected.count(c) > 0);
            let d = differing(&labels, expected, c);
            assert_eq!(d, 0, "sample {token}: {d} {} cells differ from get_local_map's", c.name());
        }
        ours.push(labels);
    }
    for c in BevClass::ALL {
        assert!(present[c.index()] > 0, "the fixture world never shows {}", c.name());
    }
    // How far the release's labels are from the devkit's, per class over all samples (printed
    // for docs/training.md): the polygon classes without holes agree, carparks lose their holes,
    // dividers are rounded where the devkit truncates.
    let devkit = Reference::open(shared_world(), VERSION, ReferenceSettings::default()).unwrap();
    let mut iou = [(0usize, 0usize); 6];
    let (mut worst, mut best) = ([1.0f64; 6], [0.0f64; 6]);
    for (labels, (token, _)) in ours.iter().zip(&reference_labels) {
        let sample = devkit.index.samples().iter().find(|s| s.token.to_string() == *token).unwrap().token;
        let d = devkit.bev_labels(&devkit.frame(sample).unwrap()).unwrap();
        for c in BevClass::ALL {
            let (mut inter, mut union) = (0, 0);
            for (x, y) in labels.packed().iter().zip(d.packed()) {
                let (x, y) = (x & c.bit() != 0, y & c.bit() != 0);
                inter += usize::from(x && y);
                union += usize::from(x || y);
            }
            let k = c.index();
            iou[k] = (iou[k].0 + inter, iou[k].1 + union);
            if union > 0 {
                let v = inter as f64 / union as f64;
                worst[k] = worst[k].min(v);
                best[k] = best[k].max(v);
            }
        }
    }
    for c in BevClass::ALL {
        let k = c.index();
        println!(
            "{}: release vs devkit IoU {:.3} pooled, {:.3}..{:.3} per sample",
            c.name(),
            iou[k].0 as f64 / iou[k].1.max(1) as f64,
            worst[k],
            best[k]
        );
    }
    assert!(worst[BevClass::Carpark.index()] < 1.0 && worst[BevClass::Divider.index()] < 1.0);
    // A wrong port (the holes cut out) is told apart, on the carpark only.
    let mutated = release_labels(&dir.path().join("mutated"), true);
    let carpark: usize = ours.iter().zip(&mutated).map(|(a, (_, b))| differing(a, b, BevClass::Carpark)).sum();
    assert!(carpark > 0, "cutting the holes out changes no carpark cell: the comparison cannot fail");
}
