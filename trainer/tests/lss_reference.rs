//! One full forward pass of the paper's model (B0 trunk, stride 8, 41 depth bins, 64 camera
//! channels, the 200 x 200 grid, the streaming ConvGRU, the BEV encoder and both BiDPP heads)
//! against an independent PyTorch implementation of the NRSeg release's `LiftSplatShoot`:
//! `scripts/lss_reference.py` builds it with seeded random weights and BatchNorm statistics,
//! runs two samples of three cameras (one plain, one flipped, one rotated by the augmentation)
//! in eval mode, and writes its weights under nrseg's names with the inputs and outputs.
//!
//! Both sides run in float64, so the splat's cell choices are exact (the script checks that no
//! point sits within rounding distance of a cell border) and everything must agree to 1e-9.
//! The release's `post_rots` / `post_trans` are folded into the intrinsics here, as the data
//! loader does: `K' = [[P, t], [0, 1]] K`.

use std::collections::HashMap;
use std::path::Path;

use nrseg::model::lss::DepthBins;
use nrseg::model::pretrained::load_pretrained;
use nrseg::model::temporal::ConvGru;
use nrseg::model::{CameraBatch, EncoderPreset, Lss, ModelConfig};
use tch::{Device, Kind, Tensor, nn};

mod common;
use common::run_project_script;

const TOLERANCE: f64 = 1e-9;

/// Runs the reference script into a temporary directory: (weights file, reference tensors).
fn reference(dir: &Path) -> (std::path::PathBuf, HashMap<String, Tensor>) {
    run_project_script("lss_reference.py", &[dir.to_str().unwrap(), "--seed", "3"]);
    let tensors = Tensor::read_safetensors(dir.join("reference.safetensors")).unwrap().into_iter().collect();
    (dir.join("weights.safetensors"), tensors)
}

/// `max |got - expected|`, asserting the shapes agree and the reference is not degenerate.
fn assert_close(name: &str, got: &Tensor, expected: &Tensor) {
    assert_eq!(got.size(), expected.size(), "{name}");
    let diff = (got - expected).abs().max().double_value(&[]);
    let spread = expected.std(true).double_value(&[]);
    assert!(diff <= TOLERANCE, "{name}: max |rust - pytorch| = {diff:e}");
    assert!(spread > 1e-3, "{name}: the reference is degenerate (std {spread})");
}

#[test]
fn the_full_model_matches_a_pytorch_implementation_of_the_release() {
    let dir = tempfile::tempdir().unwrap();
    let (weights, r) = reference(dir.path());

    let mut config = ModelConfig::preset(EncoderPreset::B0, (128, 352));
    config.temporal = true;
    assert_eq!((config.downsample, config.depth, config.camera_channels), (8, DepthBins::LSS, 64));
    let mut vs = nn::VarStore::new(Device::Cpu);
    let model = Lss::new(&vs.root(), &config).unwrap();
    vs.set_kind(Kind::Double);
    let report = load_pretrained(&vs, &weights).unwrap();
    assert!(
        report.missing.is_empty() && report.unused.is_empty() && report.mismatched.is_empty(),
        "the reference's weights and the model disagree: {report:?}"
    );
    assert_eq!(report.loaded, vs.variables().len(), "every variable comes from the reference");

    // K' = A K with A the augmentation's affine [[P, t], [0, 0, 1]]: post_rots' first two
    // columns, then post_trans + (0, 0, 1) (post_rots is [[P, 0], [0, 1]], post_trans' z is 0).
    let unit_z = Tensor::from_slice(&[0.0, 0.0, 1.0]);
    let augmentation = Tensor::cat(&[r["post_rots"].narrow(3, 0, 2), (&r["post_trans"] + unit_z).unsqueeze(-1)], 3);
    let batch = CameraBatch {
        images: r["images"].shallow_clone(),
        intrinsics: augmentation.matmul(&r["intrins"]),
        rotation: r["rots"].shallow_clone(),
        translation: r["trans"].shallow_clone(),
    };
    let out = tch::no_grad(|| model.forward_full(&batch, None, false));
    assert_close("splat", &out.splat, &r["splat"]);
    assert_close("fused", out.fused.as_ref().unwrap(), &r["fused"]);
    assert_close("multinomial", &out.heads.multinomial_logits, &r["multinomial"]);
    assert_close("dirichlet", &out.heads.dirichlet_logits, &r["dirichlet"]);
    // The depth distribution the LiDAR depth loss supervises, and a wrong port it is not.
    assert_close("depth", &out.depth, &r["depth"]);
    let mutated = (&out.depth - &r["depth_mutated"]).abs().max().double_value(&[]);
    assert!(mutated > 1e-3, "the depth check cannot tell a softmax over every channel apart ({mutated:e})");

    // One GRU step whose state is not its input, with the same weights (the first frame fuses
    // the splat with itself, which cannot tell h from x).
    let mut gru_vs = nn::VarStore::new(Device::Cpu);
    let gru = ConvGru::new(&(gru_vs.root() / "temporal"), 64);
    gru_vs.set_kind(Kind::Double);
    let gru_report = load_pretrained(&gru_vs, &weights).unwrap();
    assert_eq!(gru_report.loaded, 5, "convz, convr, convq and the LayerNorm's weight and bias");
    let step = tch::no_grad(|| gru.step(&r["gru_h"], &r["gru_x"]));
    assert_close("gru step", &step, &r["gru_out"]);
}
