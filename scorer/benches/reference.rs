//! Reference-side costs on the fixture world, single thread: index load, BEV labels per
//! sample (devkit and centre rules), and M_r for the six cameras of a frame at PerLDiff (256x384) and full (900x1600)
//! resolution.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use nrseg_fixtures::{VERSION, shared_world};
use nrseg_schemas::nuscenes::index::NuScenesIndex;
use pgcm::bev::map::MapGeometry;
use pgcm::bev::raster::rasterize_labels;
use pgcm::bev::{LabelSettings, RasterRule};
use pgcm::geometry::camera::ImageTransform;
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
}

criterion_group! {
    name = reference;
    config = Criterion::default().sample_size(20);
    targets = benches
}
criterion_main!(reference);
