//! The real Mask2Former architecture, exported by `scripts/export_mask2former.py`, runs in the
//! scorer end to end, and the scorer's semantic map matches the PyTorch model's own.
//!
//! No weights can be downloaded here, so the script exports a randomly initialised tiny
//! Mask2Former (Swin backbone, pixel decoder with multi-scale deformable attention, masked
//! attention decoder, 19 Cityscapes classes). Like a real export it has a fixed batch of 1, a
//! fixed 256 x 384 input and extra outputs (hidden states), and its GridSample nodes needed the
//! float32 grid fix. The script checks ONNX Runtime against PyTorch in Python and writes the
//! PyTorch model's semantic maps of a test image; this test compares pgcm's map against those.

use std::path::{Path, PathBuf};
use std::process::Command;

use image::{Rgb, RgbImage};
use pgcm::segment::{Segmenter, SegmenterOptions, preprocess, semantic_map};

const WIDTH: u32 = 384;
const HEIGHT: u32 = 256;

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A street-like scene of flat regions: sky, a building, a road and a car; `dim` darkens it.
fn scene(dim: f32, car_x: u32) -> RgbImage {
    let shade = |c: [u8; 3]| Rgb(c.map(|v| (f32::from(v) * dim).round() as u8));
    RgbImage::from_fn(WIDTH, HEIGHT, |x, y| {
        if (car_x..car_x + 80).contains(&x) && (140..200).contains(&y) {
            shade([0, 0, 142])
        } else if (40..140).contains(&x) && (40..150).contains(&y) {
            shade([70, 70, 70])
        } else if y > 120 {
            shade([128, 64, 128])
        } else {
            shade([70, 130, 180])
        }
    })
}

/// Reads a uint8 C-order `.npy` array of shape `[HEIGHT, WIDTH]`.
fn read_npy_u8(path: &Path) -> Vec<u8> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(&bytes[..6], b"\x93NUMPY", "{} is not a .npy file", path.display());
    let (header_len, start) = match bytes[6] {
        1 => (usize::from(u16::from_le_bytes([bytes[8], bytes[9]])), 10),
        _ => (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12),
    };
    let header = std::str::from_utf8(&bytes[start..start + header_len]).unwrap();
    assert!(header.contains("'descr': '|u1'"), "{header}");
    assert!(header.contains("'fortran_order': False"), "{header}");
    assert!(header.contains(&format!("'shape': ({HEIGHT}, {WIDTH})")), "{header}");
    let data = bytes[start + header_len..].to_vec();
    assert_eq!(data.len(), (WIDTH * HEIGHT) as usize);
    data
}

fn agreement(a: &[u8], b: &[u8]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).filter(|(x, y)| x == y).count() as f64 / a.len() as f64
}

fn classes_present(map: &[u8]) -> usize {
    let mut seen = [false; 256];
    for &c in map {
        seen[usize::from(c)] = true;
    }
    seen.iter().filter(|&&s| s).count()
}

#[test]
fn tiny_random_mask2former_export_runs_in_the_scorer_and_matches_pytorch() {
    let root = repo_root();
    let python = root.join(".venv/bin/python");
    assert!(python.is_file(), "{} is missing: run `just setup`", python.display());
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("tiny.onnx");
    let image_path = dir.path().join("scene.png");
    let reference = dir.path().join("reference.npy");
    let day = scene(1.0, 250);
    day.save(&image_path).unwrap();

    let out = Command::new(&python)
        .arg(root.join("scripts/export_mask2former.py"))
        .args(["--tiny-random", "--check", "--out"])
        .arg(&model)
        .arg("--image")
        .arg(&image_path)
        .arg("--dump-reference")
        .args([&image_path, &reference])
        .env("HF_HUB_OFFLINE", "1")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "export failed ({}):\n{stderr}", out.status);

    // The script's own checks: ONNX Runtime against PyTorch, on random input and on the image.
    let sidecar: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("tiny.onnx.json")).unwrap()).unwrap();
    assert!(sidecar["gridsample_nodes"].as_u64().unwrap() > 0, "{sidecar}");
    let runs = sidecar["check"]["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 2, "{sidecar}");
    for run in runs {
        assert_eq!(run["ok"], true, "{run}");
        for name in ["class_queries_logits", "masks_queries_logits"] {
            assert!(run[name]["max_abs_diff"].as_f64().unwrap() < 1e-4, "{run}");
        }
    }
    let extra: Vec<&String> = sidecar["outputs"]
        .as_object()
        .unwrap()
        .keys()
        .filter(|k| !["class_queries_logits", "masks_queries_logits"].contains(&k.as_str()))
        .collect();
    assert!(!extra.is_empty(), "the export should carry the HF model's extra outputs: {sidecar}");

    // The scorer opens the export and reads its contract from the signature.
    let rt = pgcm::runtime::load(None).expect("ONNX Runtime (run `just setup`)");
    let options = SegmenterOptions { threads: 2, ..SegmenterOptions::default() };
    let mut seg = Segmenter::open(&rt, &model, &options).unwrap();
    assert_eq!(seg.fixed_batch(), Some(1), "{seg:?}");
    assert_eq!(seg.classes, 19, "{seg:?}");
    assert_eq!(seg.input_size, (WIDTH, HEIGHT), "{seg:?}");

    // Two images through the fixed batch of 1.
    let night = scene(0.35, 180);
    let inputs = [preprocess(&day, seg.input_size), preprocess(&night, seg.input_size)];
    let logits = seg.infer(&[inputs[0].as_slice(), inputs[1].as_slice()]).unwrap();
    assert_eq!(logits.len(), 2);
    for q in &logits {
        assert_eq!((q.queries, q.classes_with_void), (12, 20));
        assert_eq!((q.mask_height, q.mask_width), ((HEIGHT / 4) as usize, (WIDTH / 4) as usize));
        assert_eq!(q.class_logits.len(), q.queries * q.classes_with_void);
        assert_eq!(q.mask_logits.len(), q.queries * q.mask_height * q.mask_width);
        assert!(q.class_logits.iter().chain(&q.mask_logits).all(|v| v.is_finite()));
    }
    assert_ne!(logits[0].mask_logits, logits[1].mask_logits, "the two images gave the same masks");
    let maps: Vec<Vec<u8>> = logits.iter().map(|q| semantic_map(q, WIDTH, HEIGHT)).collect();
    for map in &maps {
        assert_eq!(map.len(), (WIDTH * HEIGHT) as usize);
        assert!(map.iter().all(|&c| c < 19));
    }

    // pgcm's map of the day image against the PyTorch model's. The same formula in pgcm's
    // order (sigmoid and query sum at mask resolution, one resize) must agree all but
    // exactly; HF's post-processing resizes the mask logits before the sigmoid, which moves a
    // few boundary pixels.
    let same_order = read_npy_u8(&dir.path().join("reference.mask_res.npy"));
    let hf = read_npy_u8(&reference);
    assert!(classes_present(&hf) >= 2, "the reference map is a single class: the test would be vacuous");
    let a_same = agreement(&maps[0], &same_order);
    let a_hf = agreement(&maps[0], &hf);
    eprintln!(
        "pgcm vs PyTorch semantic map: {:.4}% (same order), {:.4}% (HF post_process_semantic_segmentation); \
         {} classes in the reference",
        100.0 * a_same,
        100.0 * a_hf,
        classes_present(&hf)
    );
    assert!(a_same >= 0.999, "pgcm agrees with PyTorch (same order) on only {:.4}% of pixels", 100.0 * a_same);
    assert!(a_hf >= 0.99, "pgcm agrees with HF's post-processing on only {:.4}% of pixels", 100.0 * a_hf);
}
