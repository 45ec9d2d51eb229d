//! The start-up contract: a model that is not a 19-class Cityscapes export, or a fixed-size
//! export of another size than the scorer feeds, is refused with exit 3 and a message that says
//! what was found, before any frame is scored; `pgcm-score model` says the same.
//!
//! The models are built here with `onnx.helper` (the signature is all that matters): constant
//! class logits `[1, 3, K + 1]` and 4x4 average-pooled pixels as the three queries' masks.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use nrseg_fixtures::{VERSION, segmenter_model, shared_world};

/// Builds a Mask2Former-shaped ONNX model: `classes` + 1 class logits, input `[1, 3, H, W]`
/// fixed to `size` (width, height) or symbolic.
fn build_model(dir: &Path, name: &str, classes: usize, size: Option<(u32, u32)>) -> PathBuf {
    build_broken_model(dir, name, classes, size, Broken::No)
}

/// What is wrong with a model of [`build_broken_model`].
#[derive(Clone, Copy, PartialEq)]
enum Broken {
    No,
    /// The class logits are int64.
    Int64Classes,
    /// Four class queries against three mask queries, with the mask queries unknown to shape
    /// inference (only a run can tell: the start-up probe).
    QueryCount,
}

fn build_broken_model(dir: &Path, name: &str, classes: usize, size: Option<(u32, u32)>, broken: Broken) -> PathBuf {
    let path = dir.join(name);
    let (ty, dtype) = if broken == Broken::Int64Classes { ("INT64", "np.int64") } else { ("FLOAT", "np.float32") };
    let (q, q_decl) = if broken == Broken::QueryCount { ("4", "None") } else { ("3", "3") };
    let hide_q = if broken == Broken::QueryCount { "True" } else { "False" };
    let (h, w) = size.map_or(("'height'".to_owned(), "'width'".to_owned()), |(w, h)| (h.to_string(), w.to_string()));
    let script = format!(
        r#"
import numpy as np, onnx
from onnx import TensorProto, helper, numpy_helper
k1 = {classes} + 1
inp = helper.make_tensor_value_info("pixel_values", TensorProto.FLOAT, [1, 3, {h}, {w}])
cls = helper.make_tensor_value_info("class_queries_logits", TensorProto.{ty}, [1, {q_decl}, k1])
masks = helper.make_tensor_value_info("masks_queries_logits", TensorProto.FLOAT, [1, {q_decl}, None, None])
logits = numpy_helper.from_array(np.zeros((1, {q}, k1), {dtype}), "logits")
nodes = [
    helper.make_node("Constant", [], ["class_queries_logits"], value=logits),
    helper.make_node("AveragePool", ["pixel_values"], ["pooled"], kernel_shape=[4, 4], strides=[4, 4]),
]
if {hide_q}:
    # Reshape to [1, -1, h, w] with h, w read at run time: Q is unknown to shape inference.
    nodes += [
        helper.make_node("Shape", ["pooled"], ["hw"], start=2),
        helper.make_node("Constant", [], ["lead"], value=numpy_helper.from_array(np.array([1, -1], np.int64))),
        helper.make_node("Concat", ["lead", "hw"], ["shape"], axis=0),
        helper.make_node("Reshape", ["pooled", "shape"], ["masks_queries_logits"]),
    ]
else:
    nodes.append(helper.make_node("Identity", ["pooled"], ["masks_queries_logits"]))
graph = helper.make_graph(nodes, "contract", [inp], [cls, masks])
model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
model.ir_version = 8
onnx.checker.check_model(model)
onnx.save(model, r"{}")
"#,
        path.display()
    );
    let python = Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python");
    let out = Command::new(python).args(["-c", &script]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    path
}

fn score(model: &Path, extra: &[&str], out: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pgcm-score"))
        .args(["--dataroot", shared_world().to_str().unwrap(), "--version", VERSION, "--quiet"])
        .args(["--world", "perldiff", "--split", "all", "--limit", "1", "--model"])
        .arg(model)
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

fn describe(model: &Path, extra: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pgcm-score")).arg("model").arg(model).args(extra).output().unwrap()
}

#[test]
fn a_150_class_model_exits_3_naming_the_class_count() {
    let dir = tempfile::tempdir().unwrap();
    let ade = build_model(dir.path(), "ade20k.onnx", 150, None);
    let out = dir.path().join("o.parquet");
    let o = score(&ade, &[], &out);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(3), "{stderr}");
    assert!(stderr.contains("has 150 classes") && stderr.contains("not the 19 Cityscapes"), "{stderr}");
    assert!(stderr.contains("--num-classes 150"), "{stderr}");
    assert!(!out.exists(), "nothing may be written for a refused model");

    let d = describe(&ade, &[]);
    let stdout = String::from_utf8_lossy(&d.stdout);
    assert_eq!(d.status.code(), Some(3), "{stdout}{}", String::from_utf8_lossy(&d.stderr));
    assert!(stdout.contains("150 (+1 no-object)") && stdout.contains("REFUSED"), "{stdout}");

    // Declaring the label set (and its road ids) accepts it.
    let d = describe(&ade, &["--num-classes", "150", "--road-ids", "6,11"]);
    assert_eq!(d.status.code(), Some(0), "{}", String::from_utf8_lossy(&d.stderr));
    // --num-classes alone is a usage error: trainId 0 is road only in Cityscapes.
    let d = describe(&ade, &["--num-classes", "150"]);
    assert_eq!(d.status.code(), Some(2), "{}", String::from_utf8_lossy(&d.stderr));
}

#[test]
fn a_fixed_size_export_of_another_size_exits_3_naming_both_sizes() {
    let dir = tempfile::tempdir().unwrap();
    let small = build_model(dir.path(), "small.onnx", 19, Some((384, 256)));
    let out = dir.path().join("o.parquet");
    // The default preprocessing feeds NRSeg's 1536x1024.
    let o = score(&small, &[], &out);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(3), "{stderr}");
    assert!(stderr.contains("fixed 384x256") && stderr.contains("feeds 1536x1024"), "{stderr}");
    assert!(stderr.contains("--width 1536 --height 1024"), "the fix is named: {stderr}");
    assert!(!out.exists());

    let d = describe(&small, &[]);
    let stdout = String::from_utf8_lossy(&d.stdout);
    assert_eq!(d.status.code(), Some(3), "{stdout}");
    assert!(stdout.contains("fixed input:   384x256") && stdout.contains("scorer feeds:  1536x1024"), "{stdout}");
    // Feeding its size is accepted.
    let d = describe(&small, &["--preprocess", "direct", "--input-size", "384x256"]);
    assert_eq!(d.status.code(), Some(0), "{}", String::from_utf8_lossy(&d.stdout));
}

#[test]
fn the_fixture_segmenter_meets_the_contract() {
    let d = describe(&segmenter_model(), &[]);
    let stdout = String::from_utf8_lossy(&d.stdout);
    assert_eq!(d.status.code(), Some(0), "{stdout}{}", String::from_utf8_lossy(&d.stderr));
    for line in
        ["classes K:     19 (+1 no-object)", "queries Q:     20", "fixed input:   no (dynamic)", "contract:      ok"]
    {
        assert!(stdout.contains(line), "no `{line}` in:\n{stdout}");
    }
}

#[test]
fn int64_logits_and_disagreeing_query_counts_exit_3_at_start_up() {
    let dir = tempfile::tempdir().unwrap();
    for (broken, needle) in [
        (Broken::Int64Classes, "`class_queries_logits` must be float32, found"),
        (Broken::QueryCount, "do not agree on [B, Q]"),
    ] {
        let model = build_broken_model(dir.path(), "broken.onnx", 19, None, broken);
        let out = dir.path().join("o.parquet");
        let o = score(&model, &["--preprocess", "direct", "--input-size", "64x32"], &out);
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(3), "{stderr}");
        assert!(stderr.contains(needle), "no `{needle}` in: {stderr}");
        assert!(!out.exists(), "nothing may be written for a refused model");
    }
}
