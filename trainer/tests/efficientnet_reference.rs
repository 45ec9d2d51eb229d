//! The EfficientNet-B0 trunk against its reference implementation, PyPI `efficientnet_pytorch`
//! 0.7.1 (what LSS and the NRSeg release build on): `scripts/convert_efficientnet.py
//! --random-reference` builds `EfficientNet.from_name("efficientnet-b0")` with seeded random
//! weights and BatchNorm statistics, converts them as it converts an ImageNet checkpoint, and
//! writes the package's `extract_endpoints` features of a seeded 128 x 352 input in eval mode.
//! The Rust trunk loads the converted file through `--pretrained`'s loader and must reproduce
//! every endpoint within 1e-4: the same names, shapes, "same" padding, squeeze-excitation,
//! swish and BatchNorm constants.

use nrseg::model::efficientnet::{EfficientNet, EfficientNetConfig};
use nrseg::model::pretrained::load_pretrained;
use tch::{Device, Kind, Tensor, nn};

mod common;
use common::run_project_script;

#[test]
fn the_b0_trunk_matches_efficientnet_pytorch_on_converted_weights() {
    let dir = tempfile::tempdir().unwrap();
    run_project_script("convert_efficientnet.py", &["--random-reference", dir.path().to_str().unwrap(), "--seed", "7"]);

    let vs = nn::VarStore::new(Device::Cpu);
    let trunk = EfficientNet::new(&(vs.root() / "camencode" / "trunk"), EfficientNetConfig::B0);
    let report = load_pretrained(&vs, &dir.path().join("weights.safetensors")).unwrap();
    assert!(
        report.missing.is_empty() && report.unused.is_empty() && report.mismatched.is_empty(),
        "the converted file and the trunk disagree: {report:?}"
    );
    assert_eq!(report.loaded, vs.variables().len());

    let reference: std::collections::HashMap<String, Tensor> =
        Tensor::read_safetensors(dir.path().join("reference.safetensors")).unwrap().into_iter().collect();
    let endpoints = tch::no_grad(|| trunk.endpoints(&reference["input"], false));
    assert_eq!(endpoints.len(), 5);
    for (k, got) in endpoints.iter().enumerate() {
        let name = format!("reduction_{}", k + 1);
        let expected = &reference[&name];
        assert_eq!(got.size(), expected.size(), "{name}");
        let diff = (got - expected).abs().max().double_value(&[]);
        let scale = expected.abs().max().to_kind(Kind::Double).double_value(&[]);
        assert!(diff <= 1e-4, "{name}: max |rust - pytorch| = {diff} (max |pytorch| = {scale})");
        assert!(scale > 1e-2, "{name}: the reference is degenerate ({scale})");
    }
}
