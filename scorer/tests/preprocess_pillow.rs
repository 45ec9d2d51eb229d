//! `--preprocess nrseg` resizes as NRSeg did: Pillow's `Image.resize((384, 256))` (BICUBIC), then
//! BILINEAR to 1536x1024 as detectron2's ResizeShortestEdge does on uint8; `--preprocess direct`
//! as one BILINEAR resize. The reference is Pillow itself, run on fixture images (the real
//! camera images and each world model's) and on noise, the hardest case for rounding and
//! clipping.

use std::path::{Path, PathBuf};
use std::process::Command;

use fast_image_resize::FilterType;
use nrseg_fixtures::shared_world;
use pgcm::segment::Preprocess;
use pgcm::segment::preprocess::resize_rgb;

/// Pillow's resizes of each image in `argv[2:]`, written to `argv[1]/<i>_{small,net,direct}.png`.
const PILLOW: &str = r#"
import sys
from PIL import Image
out = sys.argv[1]
for i, path in enumerate(sys.argv[2:]):
    im = Image.open(path).convert("RGB")
    small = im.resize((384, 256), Image.Resampling.BICUBIC)
    small.save(f"{out}/{i}_small.png")
    small.resize((1536, 1024), Image.Resampling.BILINEAR).save(f"{out}/{i}_net.png")
    im.resize((384, 256), Image.Resampling.BILINEAR).save(f"{out}/{i}_direct.png")
"#;

/// The first image (sorted) under each camera folder of `dir`, for the front and back cameras.
fn images_under(dir: &Path) -> Vec<PathBuf> {
    ["CAM_FRONT", "CAM_BACK_LEFT"]
        .iter()
        .filter_map(|cam| {
            let mut files: Vec<PathBuf> = std::fs::read_dir(dir.join(cam)).ok()?.map(|e| e.unwrap().path()).collect();
            files.sort();
            files.into_iter().next()
        })
        .collect()
}

fn max_diff(a: &image::RgbImage, b: &image::RgbImage) -> u8 {
    assert_eq!(a.dimensions(), b.dimensions());
    a.as_raw().iter().zip(b.as_raw()).map(|(x, y)| x.abs_diff(*y)).max().unwrap_or(0)
}

#[test]
fn nrseg_and_direct_resizes_stay_within_one_grey_level_of_pillow() {
    let root = shared_world();
    let dir = tempfile::tempdir().unwrap();
    let mut inputs = images_under(&root.join("samples"));
    for world in ["perldiff", "magicdrive", "bevcontrol"] {
        let w =
            pgcm::world::World::new(world, "", pgcm::world::World::default_root(root, world, ""), None, None).unwrap();
        let sample = w.image_path("CAM_FRONT", "x");
        inputs.extend(images_under(sample.parent().unwrap().parent().unwrap()));
    }
    // Per-pixel noise: every output pixel mixes very different values.
    let mut state = 99u32;
    let noise = image::RgbImage::from_fn(1600, 900, |_, _| {
        image::Rgb(std::array::from_fn(|_| {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (state >> 24) as u8
        }))
    });
    let noise_path = dir.path().join("noise.png");
    noise.save(&noise_path).unwrap();
    inputs.push(noise_path);
    assert!(inputs.len() >= 6, "fixture images: {inputs:?}");

    // Pillow resizes the pixels pgcm decoded (JPEG decoders differ by a few grey levels).
    let decoded: Vec<PathBuf> = inputs
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let png = dir.path().join(format!("{i}_input.png"));
            image::open(p).unwrap().to_rgb8().save(&png).unwrap();
            png
        })
        .collect();
    let python = Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python");
    let out = Command::new(python).args(["-c", PILLOW]).arg(dir.path()).args(&decoded).output().unwrap();
    assert!(out.status.success(), "Pillow failed: {}", String::from_utf8_lossy(&out.stderr));

    let read = |name: String| image::open(dir.path().join(name)).unwrap().to_rgb8();
    let direct = Preprocess::Direct { input_size: (384, 256) };
    for (i, path) in inputs.iter().enumerate() {
        let img = image::open(path).unwrap().to_rgb8();
        let small = resize_rgb(&img, (384, 256), FilterType::CatmullRom);
        let d_small = max_diff(&small, &read(format!("{i}_small.png")));
        let d_net = max_diff(&Preprocess::Nrseg.resize(&img), &read(format!("{i}_net.png")));
        let d_direct = max_diff(&direct.resize(&img), &read(format!("{i}_direct.png")));
        eprintln!(
            "{} ({}x{}): max |pgcm - Pillow| bicubic {d_small}, then bilinear x4 {d_net}, direct bilinear {d_direct}",
            path.display(),
            img.width(),
            img.height()
        );
        // Coefficient rounding only: fast_image_resize and Pillow round their fixed-point
        // coefficients differently, never by more than one grey level.
        assert!(d_small <= 1 && d_net <= 1 && d_direct <= 1, "{}: {d_small} {d_net} {d_direct}", path.display());
    }
}
