//! The real Mask2Former architecture, exported by `scripts/export_mask2former.py`, runs in the
//! scorer end to end, and the scorer's semantic map matches the PyTorch model's own.
//!
//! No weights can be downloaded here, so the script exports a randomly initialised tiny
//! Mask2Former (Swin backbone, pixel decoder with multi-scale deformable attention, masked
//! attention decoder, 19 Cityscapes classes). Like a real export it has a fixed batch of 1, a
//! fixed input (NRSeg's 1536 x 1024) and extra outputs (hidden states), and its GridSample nodes
//! needed the float32 grid fix. The script checks ONNX Runtime against PyTorch in Python and
//! writes the PyTorch model's semantic maps of a 1600 x 900 test image, preprocessed with Pillow
//! and post-processed in detectron2's order (and in HF's); this test compares pgcm's maps, from
//! its own preprocessing, ONNX Runtime and its own post-processing, against those.

use std::path::{Path, PathBuf};
use std::process::Command;

use image::{Rgb, RgbImage};
use pgcm::segment::{Postprocess, Preprocess, Segmenter, SegmenterOptions, semantic_map};

/// The test image, as large as a nuScenes camera image.
const IMAGE: (u32, u32) = (1600, 900);
/// The trainId maps: NRSeg's 384 x 256, a quarter of the network input.
const WIDTH: u32 = 384;
const HEIGHT: u32 = 256;

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A street-like scene of flat regions: sky, a building, a road and a car; `dim` darkens it.
/// Drawn on a 384 x 256 layout, scaled to [`IMAGE`].
fn scene(dim: f32, car_x: u32) -> RgbImage {
    let shade = |c: [u8; 3]| Rgb(c.map(|v| (f32::from(v) * dim).round() as u8));
    RgbImage::from_fn(IMAGE.0, IMAGE.1, |x, y| {
        let (x, y) = (x * WIDTH / IMAGE.0, y * HEIGHT / IMAGE.1);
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
fn tiny_random_mask2former_export_runs_in_the_scorer_and_matches_pytorch_in_detectron2_order() {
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
            assert!(run[name]["max_abs_diff"].as_f64().unwrap() < 5e-3, "{run}");
        }
    }
    let extra: Vec<&String> = sidecar["outputs"]
        .as_object()
        .unwrap()
        .keys()
        .filter(|k| !["class_queries_logits", "masks_queries_logits"].contains(&k.as_str()))
        .collect();
    assert!(!extra.is_empty(), "the export should carry the HF model's extra outputs: {sidecar}");

    // The scorer opens the export and checks its contract against the signature.
    let rt = pgcm::runtime::load(None).expect("ONNX Runtime (run `just setup`)");
    let options = SegmenterOptions { threads: 2, ..SegmenterOptions::default() };
    let mut seg = Segmenter::open(&rt, &model, &options).unwrap();
    assert_eq!(seg.fixed_batch(), Some(1), "{seg:?}");
    assert_eq!(seg.classes, 19, "{seg:?}");
    assert_eq!(seg.input_size, (4 * WIDTH, 4 * HEIGHT), "{seg:?}");

    // Two images through the fixed batch of 1.
    let night = scene(0.35, 180);
    let pre = Preprocess::Nrseg;
    let inputs = [pre.run(&day), pre.run(&night)];
    let logits = seg.infer(&[inputs[0].as_slice(), inputs[1].as_slice()]).unwrap();
    assert_eq!(logits.len(), 2);
    for q in &logits {
        assert_eq!((q.queries, q.classes_with_void), (12, 20));
        assert_eq!((q.mask_height, q.mask_width), (HEIGHT as usize, WIDTH as usize), "a quarter of the input");
        assert_eq!(q.class_logits.len(), q.queries * q.classes_with_void);
        assert_eq!(q.mask_logits.len(), q.queries * q.mask_height * q.mask_width);
        assert!(q.class_logits.iter().chain(&q.mask_logits).all(|v| v.is_finite()));
    }
    assert_ne!(logits[0].mask_logits, logits[1].mask_logits, "the two images gave the same masks");
    let input = pre.network_size();
    let maps: Vec<Vec<u8>> =
        logits.iter().map(|q| semantic_map(q, Postprocess::Detectron2, input, WIDTH, HEIGHT)).collect();
    for map in &maps {
        assert_eq!(map.len(), (WIDTH * HEIGHT) as usize);
        assert!(map.iter().all(|&c| c < 19));
    }

    // pgcm's maps of the day image against the PyTorch model's: preprocessing (pgcm's resizes
    // against Pillow's), inference (ONNX Runtime against PyTorch) and post-processing (pgcm's
    // taps against PyTorch's full-resolution tensors) all differ in their arithmetic only.
    let detectron2 = read_npy_u8(&reference);
    let hf = read_npy_u8(&dir.path().join("reference.hf.npy"));
    assert!(classes_present(&detectron2) >= 2, "the reference map is a single class: the test would be vacuous");
    let hf_map = semantic_map(&logits[0], Postprocess::Hf, input, WIDTH, HEIGHT);
    let a_d2 = agreement(&maps[0], &detectron2);
    let a_hf = agreement(&hf_map, &hf);
    let orders = agreement(&detectron2, &hf);
    eprintln!(
        "pgcm vs PyTorch semantic map: {:.4}% (detectron2 order), {:.4}% (HF order); the two orders agree on \
         {:.2}%; {} classes in the reference",
        100.0 * a_d2,
        100.0 * a_hf,
        100.0 * orders,
        classes_present(&detectron2)
    );
    assert!(a_d2 >= 0.999, "pgcm agrees with PyTorch (detectron2 order) on only {:.4}% of pixels", 100.0 * a_d2);
    assert!(a_hf >= 0.999, "pgcm agrees with PyTorch (HF order) on only {:.4}% of pixels", 100.0 * a_hf);
    assert!(orders < 0.999, "the orders agree on {:.4}%: the test cannot tell them apart", 100.0 * orders);

    // `pgcm-score model` describes the export as the scorer will use it.
    let d = Command::new(env!("CARGO_BIN_EXE_pgcm-score")).arg("model").arg(&model).output().unwrap();
    let stdout = String::from_utf8_lossy(&d.stdout);
    assert!(d.status.success(), "{stdout}{}", String::from_utf8_lossy(&d.stderr));
    for line in
        ["fixed input:   1536x1024", "classes K:     19 (+1 no-object)", "queries Q:     12", "contract:      ok"]
    {
        assert!(stdout.contains(line), "no `{line}` in:\n{stdout}");
    }
}
