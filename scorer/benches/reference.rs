//! Reference-side costs on the fixture world, single thread: index load, BEV labels per
//! sample (devkit and centre rules), M_r for the six cameras of a frame at PerLDiff (256x384)
//! and full (900x1600) resolution, and the `--drift` search of a frame at 384x256 (its M_s the
//! M_r of the map moved by a known offset), and the geometry check's bar search on 1600x900
//! world-model images (MagicDrive 224x400 and 272x736).

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use nrseg_fixtures::{VERSION, shared_world};
use nrseg_schemas::nuscenes::index::NuScenesIndex;
use pgcm::bev::map::MapGeometry;
use pgcm::bev::raster::rasterize_labels;
use pgcm::bev::{LabelSettings, RasterRule};
use pgcm::drift::{DriftCamera, DriftSettings, Offset, estimate};
use pgcm::geometry::camera::ImageTransform;
use pgcm::masks::boxes::box_mask;
use pgcm::masks::{road_mask, without};
use pgcm::reference::{Reference, ReferenceSettings};

fn benches(c: &mut Criterion) {
    let root = shared_world();
    let samples = NuScenesIndex::load(root, VERSION).unwrap().samples().len();
    c.bench_function(&format!("index load ({samples} samples)"), |b| {
        b.iter(|| black_box(NuScenesIndex::load(root, VERSION).unwrap()));
    });

    let r = Reference::open(root, VERSION, ReferenceSettings::default()).unwrap();
    let frames: Vec<_> = r.index.samples().iter().take(10).map(|s| r.frame(s.token).unwrap()).collect();
    let maps: Vec<MapGeometry> = frames.iter().map(|f| MapGeometry::load(root, &f.location).unwrap()).collect();
    for rule in [RasterRule::Devkit, RasterRule::Centre] {
        let settings = LabelSettings { raster: rule, ..r.settings.bev };
        c.bench_function(&format!("BEV labels 200x200, {rule:?} rule (per sample)"), |b| {
            let mut i = 0;
            b.iter(|| {
                i = (i + 1) % frames.len();
                black_box(rasterize_labels(&maps[i], &frames[i].bev, &settings))
            });
        });
    }
    let roads: Vec<_> = frames.iter().map(|f| r.road_labels(f).unwrap()).collect();
    for (w, h) in [(384u32, 256u32), (1600, 900)] {
        let t = ImageTransform::resize(1600, 900, w, h);
        c.bench_function(&format!("M_r 6 cameras at {h}x{w} (per frame)"), |b| {
            let mut i = 0;
            b.iter(|| {
                i = (i + 1) % frames.len();
                for cam in 0..6 {
                    black_box(r.masks(&frames[i], &roads[i], cam, &t));
                }
            });
        });
    }

    let t = ImageTransform::resize(1600, 900, 384, 256);
    let region = (0, 384, 0, 256);
    let drifted = Offset { x_m: 0.7, y_m: -0.4, yaw_deg: 1.0 };
    let inputs: Vec<Vec<_>> = frames
        .iter()
        .zip(&roads)
        .map(|(f, road)| {
            f.cameras
                .iter()
                .map(|v| {
                    let camera = v.camera.transformed(&t);
                    let seen = drifted.camera_seeing_moved(&camera, &f.bev);
                    // The map drifted, the objects where annotated (the search's default).
                    let mo = road_mask(&seen, &f.bev, road, region);
                    let ms = without(&mo, &box_mask(&camera, &f.boxes, r.settings.masks.near_m, region));
                    (camera, ms)
                })
                .collect()
        })
        .collect();
    c.bench_function("drift search 6 cameras at 256x384 (per frame)", |b| {
        let mut i = 0;
        b.iter(|| {
            i = (i + 1) % frames.len();
            let cameras: Vec<DriftCamera<'_>> = inputs[i]
                .iter()
                .enumerate()
                .map(|(index, (camera, segmented))| DriftCamera { index, camera, region, segmented })
                .collect();
            black_box(estimate(&frames[i], &roads[i], &r.settings.masks, &cameras, &DriftSettings::default()))
        });
    });

    for world in ["magicdrive", "magicdrive-272x736"] {
        let dir = root.join("worlds").join(world).join("CAM_FRONT");
        let mut files: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).collect();
        files.sort();
        let img = image::open(&files[0]).unwrap().to_rgb8();
        c.bench_function(&format!("bars: geometry check of one 1600x900 {world} image"), |b| {
            b.iter(|| black_box(pgcm::bars::find_bars(&img)));
        });
    }
}

criterion_group! {
    name = reference;
    config = Criterion::default().sample_size(20);
    targets = benches
}
criterion_main!(reference);
