//! NRSeg's pipeline read JPEGs with Pillow (libjpeg-turbo). This compares, pixel by pixel, the
//! `image` crate's decoder (zune-jpeg, what pgcm-score used before) and the scorer's
//! (`pgcm::jpeg`: libjpeg-turbo's decoder built by the `mozjpeg` crate) with Pillow's, on the
//! fixture's MagicDrive-style `.jpg` files (day and night, 224x400 and 272x736) and on JPEGs
//! Pillow writes itself (baseline and progressive, 4:2:0 and 4:4:4 chroma, MagicDrive's own
//! quality 75), and measures what each difference does to M_s: the decodes go through the
//! scorer's preprocessing and the fixture segmenter, and the trainId maps at the scoring size
//! (384x256) are compared with those of Pillow's pixels. zune-jpeg moved more than 0.1 % of the
//! trainIds on night frames, which is why the scorer decodes with libjpeg-turbo; its bound here:
//! at most 0.1 % on every image (docs/segmentation.md has the figures).

use std::path::{Path, PathBuf};
use std::process::Command;

use nrseg_fixtures::{segmenter_model, shared_world};
use pgcm::segment::{Postprocess, Preprocess, Segmenter, SegmenterOptions, semantic_map};

/// Pillow's side: `argv[1]` is the output directory, `argv[2]` the number of PNGs that follow
/// (decoded pixels to write test JPEGs from), then those PNGs, then the fixture's JPEGs. Writes
/// the test JPEGs as `enc_<i>_<kind>.jpg`, then every JPEG's Pillow decode as raw RGB
/// `<i>.rgb`, in the order listed in `files.txt`.
const PILLOW: &str = r#"
import sys
from PIL import Image
out, n = sys.argv[1], int(sys.argv[2])
sources, fixture = sys.argv[3:3 + n], sys.argv[3 + n:]
encoded = []
for i, source in enumerate(sources):
    im = Image.open(source).convert("RGB")
    for name, kwargs in [
        ("baseline_q75_420", dict(quality=75)),  # what MagicDrive's PIL .save() writes
        ("baseline_q95_444", dict(quality=95, subsampling=0)),
        ("progressive_q75_420", dict(quality=75, progressive=True)),
        ("progressive_q90_444", dict(quality=90, subsampling=0, progressive=True)),
    ]:
        path = f"{out}/enc_{i}_{name}.jpg"
        im.save(path, **kwargs)
        encoded.append(path)
files = fixture + encoded
with open(f"{out}/files.txt", "w") as f:
    f.write("\n".join(files))
for i, path in enumerate(files):
    with open(f"{out}/{i}.rgb", "wb") as f:
        f.write(Image.open(path).convert("RGB").tobytes())
"#;

/// The first and the last image (sorted by name) of a camera directory: the fixture's first
/// scene is a Boston day, its last a Singapore night.
fn first_and_last(dir: &Path) -> [PathBuf; 2] {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    files.sort();
    assert!(!files.is_empty(), "no file in {}", dir.display());
    [files[0].clone(), files[files.len() - 1].clone()]
}

/// Per-pixel comparison of two decodes of one file.
struct Difference {
    max: u8,
    mean: f64,
    /// Share of channel values that differ at all.
    changed: f64,
}

fn difference(a: &[u8], b: &[u8]) -> Difference {
    assert_eq!(a.len(), b.len());
    let (mut max, mut sum, mut changed) = (0u8, 0u64, 0usize);
    for (x, y) in a.iter().zip(b) {
        let d = x.abs_diff(*y);
        max = max.max(d);
        sum += u64::from(d);
        changed += usize::from(d > 0);
    }
    Difference { max, mean: sum as f64 / a.len() as f64, changed: changed as f64 / a.len() as f64 }
}

/// Per decoder over all images: trainIds moved, M_s pixels moved, pixels, the worst image's
/// share, the largest and the mean grey-level difference.
#[derive(Default)]
struct Tally {
    moved: usize,
    road: usize,
    total: usize,
    worst: f64,
    max: u8,
    mean: f64,
}

#[test]
fn the_scorer_decodes_jpegs_as_pillow_does_which_zune_jpeg_does_not_on_night_frames() {
    let root = shared_world();
    let dir = tempfile::tempdir().unwrap();
    // The fixture's MagicDrive files (224x400 and 272x736, bars and all; day and night) and, as
    // the sources of Pillow's own JPEGs, a day and a night real camera image decoded to PNG.
    let fixture: Vec<PathBuf> = [
        "worlds/magicdrive/CAM_FRONT",
        "worlds/magicdrive/CAM_BACK",
        "worlds/magicdrive/CAM_FRONT_LEFT",
        "worlds/magicdrive-272x736/CAM_FRONT",
    ]
    .iter()
    .flat_map(|d| first_and_last(&root.join(d)))
    .collect();
    let sources: Vec<PathBuf> = first_and_last(&root.join("samples/CAM_FRONT"))
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let png = dir.path().join(format!("source_{i}.png"));
            image::open(p).unwrap().to_rgb8().save(&png).unwrap();
            png
        })
        .collect();
    let python = Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python");
    let out = Command::new(python)
        .args(["-c", PILLOW])
        .arg(dir.path())
        .arg(sources.len().to_string())
        .args(&sources)
        .args(&fixture)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let files: Vec<PathBuf> =
        std::fs::read_to_string(dir.path().join("files.txt")).unwrap().lines().map(PathBuf::from).collect();
    assert_eq!(files.len(), fixture.len() + 4 * sources.len());

    let rt = pgcm::runtime::load(None).unwrap();
    let preprocess = Preprocess::default();
    let options = SegmenterOptions { preprocess, ..SegmenterOptions::default() };
    let mut seg = Segmenter::open(&rt, &segmenter_model(), &options).unwrap();
    let mut train_ids = |img: &image::RgbImage| {
        let q = seg.infer(&[&preprocess.run(img)]).unwrap().remove(0);
        semantic_map(&q, Postprocess::default(), preprocess.network_size(), 384, 256)
    };
    let mut tallies = [Tally::default(), Tally::default()];
    for (i, path) in files.iter().enumerate() {
        let pillow_raw = std::fs::read(dir.path().join(format!("{i}.rgb"))).unwrap();
        let zune = image::open(path).unwrap().to_rgb8();
        let ours = pgcm::jpeg::open(path).unwrap().to_rgb8();
        let pillow = image::RgbImage::from_raw(ours.width(), ours.height(), pillow_raw).expect("same size");
        let reference = train_ids(&pillow);
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        for (tally, (label, img)) in tallies.iter_mut().zip([("zune-jpeg", &zune), ("libjpeg-turbo", &ours)]) {
            let d = difference(img.as_raw(), pillow.as_raw());
            let ids = train_ids(img);
            let m = ids.iter().zip(&reference).filter(|(x, y)| x != y).count();
            // M_s: road (trainId 0) or not.
            let r = ids.iter().zip(&reference).filter(|(x, y)| (**x == 0) != (**y == 0)).count();
            let share = m as f64 / ids.len() as f64;
            eprintln!(
                "{name} {label}: grey levels max {} mean {:.4} ({:.2} % of values differ); trainIds moved {m} of {} \
                 ({:.4} %), M_s {r} ({:.4} %)",
                d.max,
                d.mean,
                100.0 * d.changed,
                ids.len(),
                100.0 * share,
                100.0 * r as f64 / ids.len() as f64
            );
            tally.moved += m;
            tally.road += r;
            tally.total += ids.len();
            tally.worst = tally.worst.max(share);
            tally.max = tally.max.max(d.max);
            tally.mean += d.mean / files.len() as f64;
        }
    }
    for (label, t) in ["zune-jpeg", "libjpeg-turbo"].iter().zip(&tallies) {
        eprintln!(
            "{label} over {} images: grey levels max {} mean {:.4}; {} of {} trainIds moved ({:.4} %, worst image {:.4} %), \
             M_s pixels {} ({:.4} %)",
            files.len(),
            t.max,
            t.mean,
            t.moved,
            t.total,
            100.0 * t.moved as f64 / t.total as f64,
            100.0 * t.worst,
            t.road,
            100.0 * t.road as f64 / t.total as f64
        );
    }
    // Both implement the same standard: zune-jpeg's differences are IDCT and chroma-upsampling
    // rounding, a few grey levels, never a different picture.
    let (zune, ours) = (&tallies[0], &tallies[1]);
    assert!(zune.mean < 1.0 && zune.max <= 24, "zune-jpeg: max {} mean {:.3}", zune.max, zune.mean);
    assert!(ours.worst <= 0.001, "libjpeg-turbo: {:.4} % of an image's trainIds moved", 100.0 * ours.worst);
    assert_eq!(ours.max, 0, "libjpeg-turbo: {} grey levels from Pillow", ours.max);
}
