//! The default BEV labels are nuscenes-devkit's: `scripts/devkit_bev_labels.py` opens the
//! fixture world with the devkit's `NuScenes` and `NuScenesMap` and calls
//! `NuScenesMapExplorer.get_map_mask` for every sample (the LSS patch around the LIDAR_TOP ego
//! pose), and `pgcm-score masks` must write the same cells as its `bev_<class>.png`.
//!
//! The two clip differently (shapely's intersection against a per-ring clip) and round
//! coordinates that fall on exact half cells after different float operations, so a few cells
//! may differ: IoU >= 0.99 per class and sample for the polygon classes, >= 0.97 for the
//! 2-pixel dividers (on the fixture world the polygon classes agree cell for cell; dividers
//! that run along the patch border, where shapely splits the clipped line differently, differ
//! by a few cells). The centre rule (`--raster centre`) is checked to be measurably farther
//! from the devkit, so the comparison can tell the rules apart.

use std::path::Path;
use std::process::Command;

mod label_oracle;

use nrseg_fixtures::{VERSION, shared_world};
use pgcm::bev::{BevClass, BevGrid, BevLabels};

/// The devkit's labels of every sample, as `(token, labels)` in table order.
fn devkit_labels(dir: &Path) -> Vec<(String, BevLabels)> {
    label_oracle::labels("devkit_bev_labels.py", dir, &[])
}

/// `pgcm-score masks` for one sample: its six label PNGs, as labels.
fn pgcm_labels(token: &str, out: &Path, raster: &str) -> BevLabels {
    let run = Command::new(env!("CARGO_BIN_EXE_pgcm-score"))
        .args(["masks", "--dataroot"])
        .arg(shared_world())
        .args(["--version", VERSION, "--bev-only", "--raster", raster, "--sample", token, "--out"])
        .arg(out)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "pgcm-score masks failed ({}):\n{}",
        run.status,
        String::from_utf8_lossy(&run.stderr)
    );
    let grid = BevGrid::default();
    let mut packed = vec![0u8; grid.size * grid.size];
    for c in BevClass::ALL {
        let path = out.join(format!("bev_{}.png", c.name()));
        let img = image::open(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).to_luma8();
        assert_eq!((img.width() as usize, img.height() as usize), (grid.size, grid.size), "{}", path.display());
        for (cell, &v) in packed.iter_mut().zip(img.as_raw()) {
            if v > 127 {
                *cell |= c.bit();
            }
        }
    }
    BevLabels::from_packed(grid, packed).unwrap()
}

/// IoU of one class; 1 when both are empty.
fn iou(a: &BevLabels, b: &BevLabels, c: BevClass) -> f64 {
    let (mut inter, mut union) = (0usize, 0usize);
    for (x, y) in a.packed().iter().zip(b.packed()) {
        let (x, y) = (x & c.bit() != 0, y & c.bit() != 0);
        inter += usize::from(x && y);
        union += usize::from(x || y);
    }
    if union == 0 { 1.0 } else { inter as f64 / union as f64 }
}

#[test]
fn default_labels_are_the_devkits_get_map_mask_cells_for_every_sample() {
    let dir = tempfile::tempdir().unwrap();
    let devkit = devkit_labels(&dir.path().join("devkit"));
    let mut worst: [(f64, String); 6] = std::array::from_fn(|_| (1.0, String::new()));
    let mut centre_worst = [1.0f64; 6];
    let mut present = [0usize; 6];
    for (i, (token, reference)) in devkit.iter().enumerate() {
        let ours = pgcm_labels(token, &dir.path().join("devkit-masks"), "devkit");
        // The centre rule on a third of the samples: enough to see it differs.
        let centre = (i % 3 == 0).then(|| pgcm_labels(token, &dir.path().join("centre-masks"), "centre"));
        for c in BevClass::ALL {
            let k = c.index();
            present[k] += usize::from(reference.count(c) > 0);
            let v = iou(&ours, reference, c);
            if v < worst[k].0 {
                worst[k] = (v, token.clone());
            }
            if let Some(centre) = &centre {
                centre_worst[k] = centre_worst[k].min(iou(centre, reference, c));
            }
        }
    }
    let report: Vec<String> = BevClass::ALL
        .iter()
        .map(|c| {
            let k = c.index();
            format!(
                "{}: min IoU {:.4} (sample {}), centre rule {:.4}, in {} samples",
                c.name(),
                worst[k].0,
                worst[k].1,
                centre_worst[k],
                present[k]
            )
        })
        .collect();
    let report = report.join("\n");
    println!("{report}");
    for c in BevClass::ALL {
        let k = c.index();
        assert!(present[k] > 0, "the fixture world never shows {}:\n{report}", c.name());
        let floor = if c == BevClass::Divider { 0.97 } else { 0.99 };
        assert!(worst[k].0 >= floor, "{} below {floor} against the devkit:\n{report}", c.name());
    }
    // The comparison distinguishes the rules: the centre rule misses the devkit's boundary cells.
    let drivable = BevClass::Drivable.index();
    assert!(centre_worst[drivable] < 0.97, "the centre rule should differ from the devkit:\n{report}");
}
