"""Builds fixtures/models/fixture_segmenter.onnx, a tiny stand-in for a HF Mask2Former export.

The model has exactly the I/O of a Mask2Former ONNX export (FACTS.md section 5):
  input   pixel_values          f32 [B, 3, H, W]  ImageNet-normalised RGB, H and W divisible by 4
  outputs class_queries_logits  f32 [B, Q, 20]    19 Cityscapes classes + "no object"
          masks_queries_logits  f32 [B, Q, H/4, W/4]
and its queries recognise the flat colours of the fixture world (fixtures/palette.json), so the
standard semantic post-processing (softmax over classes without "no object", sigmoid masks,
einsum, bilinear resize, argmax) yields Cityscapes trainIds on fixture images.

How it works: undo the normalisation, take each pixel's chromaticity (r, g, b) / (r + g + b), score
each query per pixel by sigmoid(beta * (tau^2 - |chroma - prototype|^2)), average those
probabilities over 4x4 cells and emit their logits as the mask logits, so sigmoid(mask logit) is the
fraction of the cell that matches the query (thin road strips survive). Chromaticity does not
change under the renderer's shading, night darkening or rain haze, so one prototype per palette
colour serves day, night and rain. Query q's class logits are constant: 8 for its class.
Void colours (trainId 255) vote for the palette's `segmenter_void_class`, and one fallback query
with a constant mask votes weakly for it too, so a pixel that matches no colour (MagicDrive's black
padding, say) never reads as road. The remaining queries are inert "no object" queries, as a real
export has many.

Usage (with the project's venv):
  .venv/bin/python scripts/make_fixture_segmenter.py          # (re)write the model, self-test it
  .venv/bin/python scripts/make_fixture_segmenter.py --check  # also verify the committed model
  .venv/bin/python scripts/make_fixture_segmenter.py --check --images DIR
      # and evaluate it on fixture images exported by the Rust test
      # fixtures/tests/segmenter.rs (DIR/index.json + raw arrays; see there)
"""
import argparse
import json
import pathlib
import sys

import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnx import TensorProto, helper, numpy_helper

ROOT = pathlib.Path(__file__).resolve().parent.parent
PALETTE = ROOT / "fixtures" / "palette.json"
MODEL = ROOT / "fixtures" / "models" / "fixture_segmenter.onnx"

NUM_CLASSES = 19
NUM_QUERIES = 20
MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)
BETA = 2000.0  # sharpness of the colour match
TAU = 0.065  # chromaticity distance at which a query's pixel logit crosses 0 (the palette keeps
# every colour 0.088 away from any mixture of two others)
EPS = 0.005  # keeps black pixels' chromaticity finite
P_MIN = 1e-4  # cell probabilities are clipped to [P_MIN, 1 - P_MIN] before the logit
CLASS_LOGIT = 8.0
INERT_MASK_LOGIT = -10.0
FALLBACK_VOID_PROB = 0.1  # the fallback query's share for the void class


def load_palette():
    p = json.loads(PALETTE.read_text())
    return p["classes"], p["segmenter_void_class"]


def query_tables():
    """Per query: chromaticity prototype, mask bias, sq coefficient, class logits."""
    classes, void_class = load_palette()
    w = np.zeros((NUM_QUERIES, 3), np.float32)
    b = np.full((NUM_QUERIES,), INERT_MASK_LOGIT, np.float32)
    sq = np.zeros((NUM_QUERIES,), np.float32)
    cls = np.zeros((NUM_QUERIES, NUM_CLASSES + 1), np.float32)
    cls[:, NUM_CLASSES] = CLASS_LOGIT  # inert by default
    # One query per distinct (chromaticity, class): the road and its markings share one, and
    # a class with several identical queries would outvote its neighbours at every edge.
    # (Integer RGB makes the road family's chromaticities differ by a few thousandths.)
    queries = []
    for c in classes:
        rgb = np.array(c["rgb"], np.float64)
        proto = rgb / rgb.sum()
        target = c["train_id"] if c["train_id"] < NUM_CLASSES else void_class
        if not any(t == target and np.abs(p - proto).max() < 0.01 for p, t in queries):
            queries.append((proto, target))
    for q, (proto, target) in enumerate(queries):
        w[q] = 2.0 * BETA * proto
        b[q] = BETA * (TAU**2 - float(proto @ proto))
        sq[q] = BETA
        cls[q] = 0.0
        cls[q, target] = CLASS_LOGIT
    fb = len(queries)
    print(f"{fb} colour queries, a fallback query, {NUM_QUERIES - fb - 1} inert queries")
    b[fb] = 0.0  # sigmoid 0.5 everywhere
    # Softmax share FALLBACK_VOID_PROB for the void class, the rest to "no object".
    cls[fb] = -20.0
    cls[fb, void_class] = np.log(FALLBACK_VOID_PROB / (1 - FALLBACK_VOID_PROB))
    cls[fb, NUM_CLASSES] = 0.0
    return w, b, sq, cls


def build_model():
    w, b, sq, cls = query_tables()
    q = NUM_QUERIES
    t = lambda name, arr: numpy_helper.from_array(np.asarray(arr), name)
    inits = [
        t("std", STD.reshape(1, 3, 1, 1)),
        t("mean", MEAN.reshape(1, 3, 1, 1)),
        t("eps", np.array(EPS, np.float32)),
        t("channel_axis", np.array([1], np.int64)),
        t("conv_w", w.reshape(q, 3, 1, 1)),
        t("conv_b", b),
        t("sq_coef", sq.reshape(1, q, 1, 1)),
        t("class_logits", cls.reshape(1, q, NUM_CLASSES + 1)),
        t("zero", np.array([0], np.int64)),
        t("one", np.array([1], np.int64)),
        t("tail_shape", np.array([q, NUM_CLASSES + 1], np.int64)),
        t("p_lo", np.array(P_MIN, np.float32)),
        t("p_hi", np.array(1.0 - P_MIN, np.float32)),
        t("one_f", np.array(1.0, np.float32)),
    ]
    nodes = [
        helper.make_node("Mul", ["pixel_values", "std"], ["scaled"]),
        helper.make_node("Add", ["scaled", "mean"], ["rgb"]),
        helper.make_node("ReduceSum", ["rgb", "channel_axis"], ["total"], keepdims=1),
        helper.make_node("Add", ["total", "eps"], ["total_eps"]),
        helper.make_node("Div", ["rgb", "total_eps"], ["chroma"]),
        helper.make_node("Mul", ["chroma", "chroma"], ["chroma2"]),
        helper.make_node("ReduceSum", ["chroma2", "channel_axis"], ["norm2"], keepdims=1),
        helper.make_node("Conv", ["chroma", "conv_w", "conv_b"], ["linear"]),
        helper.make_node("Mul", ["norm2", "sq_coef"], ["quadratic"]),
        helper.make_node("Sub", ["linear", "quadratic"], ["pixel_logits"]),
        helper.make_node("Sigmoid", ["pixel_logits"], ["pixel_prob"]),
        helper.make_node("AveragePool", ["pixel_prob"], ["cell_prob"], kernel_shape=[4, 4], strides=[4, 4]),
        helper.make_node("Clip", ["cell_prob", "p_lo", "p_hi"], ["cell_prob_clipped"]),
        helper.make_node("Log", ["cell_prob_clipped"], ["log_p"]),
        helper.make_node("Sub", ["one_f", "cell_prob_clipped"], ["cell_prob_not"]),
        helper.make_node("Log", ["cell_prob_not"], ["log_not_p"]),
        helper.make_node("Sub", ["log_p", "log_not_p"], ["masks_queries_logits"]),
        helper.make_node("Shape", ["pixel_values"], ["in_shape"]),
        helper.make_node("Slice", ["in_shape", "zero", "one"], ["batch"]),
        helper.make_node("Concat", ["batch", "tail_shape"], ["class_shape"], axis=0),
        helper.make_node("Expand", ["class_logits", "class_shape"], ["class_queries_logits"]),
    ]
    inputs = [helper.make_tensor_value_info("pixel_values", TensorProto.FLOAT, ["batch_size", 3, "height", "width"])]
    outputs = [
        helper.make_tensor_value_info("class_queries_logits", TensorProto.FLOAT, ["batch_size", q, NUM_CLASSES + 1]),
        helper.make_tensor_value_info("masks_queries_logits", TensorProto.FLOAT, ["batch_size", q, "mask_height", "mask_width"]),
    ]
    graph = helper.make_graph(nodes, "fixture_segmenter", inputs, outputs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="nrseg-fixtures")
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model.SerializeToString()


def normalise(rgb_u8):
    """[H, W, 3] uint8 -> [1, 3, H, W] pixel_values."""
    x = (rgb_u8.astype(np.float32) / 255.0 - MEAN) / STD
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


def semantic(session, rgb_u8, size=None):
    """The standard Mask2Former semantic post-processing; returns [h, w] trainIds."""
    cls, masks = session.run(["class_queries_logits", "masks_queries_logits"], {"pixel_values": normalise(rgb_u8)})
    p_class = torch.softmax(torch.from_numpy(cls), -1)[..., :NUM_CLASSES]
    p_mask = torch.sigmoid(torch.from_numpy(masks))
    seg = torch.einsum("bqc,bqhw->bchw", p_class, p_mask)
    size = size or rgb_u8.shape[:2]
    seg = torch.nn.functional.interpolate(seg, size=size, mode="bilinear", align_corners=False)
    return seg.argmax(1)[0].numpy().astype(np.uint8)


def resize_rgb(rgb_u8, h, w):
    t = torch.from_numpy(rgb_u8.astype(np.float32)).permute(2, 0, 1)[None]
    t = torch.nn.functional.interpolate(t, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
    return t[0].permute(1, 2, 0).round().clamp(0, 255).numpy().astype(np.uint8)


def resize_nearest(lab, h, w):
    rows = ((np.arange(h) + 0.5) * lab.shape[0] / h).astype(int)
    cols = ((np.arange(w) + 0.5) * lab.shape[1] / w).astype(int)
    return lab[rows][:, cols]


def self_test(session):
    """Blocks of every palette colour, shaded, darkened and noisy, must come out as their class."""
    classes, void_class = load_palette()
    rng = np.random.default_rng(0)
    block = 32
    for brightness, sigma in [(1.0, 1.5), (0.35, 2.0), (0.8, 4.0)]:
        img = np.zeros((block, block * len(classes), 3), np.float32)
        want = np.zeros((block, block * len(classes)), np.uint8)
        for i, c in enumerate(classes):
            shade = 0.62 + 0.38 * (i % 3) / 2
            img[:, i * block:(i + 1) * block] = np.array(c["rgb"]) * shade * brightness
            want[:, i * block:(i + 1) * block] = c["train_id"] if c["train_id"] < NUM_CLASSES else void_class
        img += rng.normal(0, sigma, img.shape)
        got = semantic(session, img.round().clip(0, 255).astype(np.uint8))
        inner = np.zeros_like(want, bool)
        for i in range(len(classes)):
            inner[4:-4, i * block + 4:(i + 1) * block - 4] = True
        acc = (got[inner] == want[inner]).mean()
        print(f"self-test brightness {brightness} noise {sigma}: block accuracy {acc:.4f}")
        if acc < 0.999:
            sys.exit(f"self-test failed: accuracy {acc:.4f}")
    # A pixel mixing two colours (an anti-aliased edge) reads as one of them or as void, never as a
    # third class: every pair, mixed 1:3, 1:1 and 3:1, each in its own 16x16 block (judged in the
    # inner 8x8, away from the interpolation with the neighbouring blocks).
    cls_of = lambda c: c["train_id"] if c["train_id"] < NUM_CLASSES else void_class
    pairs = [(a, b) for i, a in enumerate(classes) for b in classes[i + 1:] if cls_of(a) != cls_of(b)]
    img = np.zeros((16, 16 * 3 * len(pairs), 3), np.float32)
    for k, (a, b) in enumerate(pairs):
        for j, f in enumerate([0.25, 0.5, 0.75]):
            img[:, (3 * k + j) * 16:(3 * k + j + 1) * 16] = f * np.array(a["rgb"]) + (1 - f) * np.array(b["rgb"])
    got = semantic(session, img.round().astype(np.uint8))
    for k, (a, b) in enumerate(pairs):
        allowed = {cls_of(a), cls_of(b), void_class}
        for j in range(3):
            x0 = (3 * k + j) * 16
            seen = set(np.unique(got[4:12, x0 + 4:x0 + 12]).tolist())
            if not seen <= allowed:
                sys.exit(f"self-test failed: mixing {a['name']} and {b['name']} gives classes {seen - allowed}")
    print(f"self-test: mixtures of {len(pairs)} colour pairs never read as a third class")
    # Dynamic batch and size: two images of another size in one batch.
    x = np.zeros((2, 3, 64, 96), np.float32)
    cls, masks = session.run(None, {"pixel_values": x})
    assert cls.shape == (2, NUM_QUERIES, NUM_CLASSES + 1) and masks.shape == (2, NUM_QUERIES, 16, 24), (cls.shape, masks.shape)


def evaluate(session, images_dir):
    """Measures the segmenter on fixture images and exits non-zero below the thresholds.

    `index.json` holds `cases` (one image each: `kind` `road_accuracy` (share of the label's road
    pixels predicted road) or `reference_iou` (road IoU with a binary reference mask), a per-image
    `min` that applies when the image's road covers at least `min_road_fraction` of it, and
    optionally `segment_at` [h, w]) and `aggregate_min` per kind: pixel-weighted road accuracy over
    all its cases, mean IoU over all its cases.
    """
    index = json.loads((images_dir / "index.json").read_text())
    failures = []
    totals = {}
    for case in index["cases"]:
        h, w = case["height"], case["width"]
        rgb = np.fromfile(images_dir / case["rgb"], np.uint8).reshape(h, w, 3)
        lab = np.fromfile(images_dir / case["label"], np.uint8).reshape(case["label_height"], case["label_width"])
        size = case.get("segment_at")
        if size:
            seg = semantic(session, resize_rgb(rgb, *size), size)
            lab = resize_nearest(lab, *size)
        else:
            seg = semantic(session, rgb, lab.shape)
        kind = case["kind"]
        if kind == "road_accuracy":
            road = lab == 0
            hit, n = int((seg[road] == 0).sum()), int(road.sum())
            value = hit / n if n else 1.0
            t = totals.setdefault(kind, [0, 0])
            t[0] += hit
            t[1] += n
        else:
            road = lab > 127
            pred = seg == 0
            union = int((road | pred).sum())
            value = float((road & pred).sum() / union) if union else 1.0
            totals.setdefault(kind, []).append(value)
        fraction = road.mean()
        print(f"{case['name']}: {kind} {value:.4f} (road {fraction:.1%} of the image)")
        if fraction >= case["min_road_fraction"] and value < case["min"]:
            failures.append(f"{case['name']}: {kind} {value:.4f} < {case['min']}")
    for kind, t in totals.items():
        value = t[0] / t[1] if kind == "road_accuracy" else float(np.mean(t))
        want = index["aggregate_min"][kind]
        print(f"aggregate {kind}: {value:.4f} (at least {want})")
        if value < want:
            failures.append(f"aggregate {kind} {value:.4f} < {want}")
    if failures:
        sys.exit("segmenter check failed:\n" + "\n".join(failures))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="verify the committed model instead of writing it")
    ap.add_argument("--images", type=pathlib.Path, help="evaluate on images exported by fixtures/tests/segmenter.rs")
    args = ap.parse_args()
    model = build_model()
    if args.check:
        if not MODEL.exists() or MODEL.read_bytes() != model:
            sys.exit(f"{MODEL} is missing or stale: run scripts/make_fixture_segmenter.py")
    else:
        MODEL.parent.mkdir(parents=True, exist_ok=True)
        tmp = MODEL.with_suffix(".onnx.tmp")
        tmp.write_bytes(model)
        tmp.replace(MODEL)
        print(f"wrote {MODEL} ({len(model)} bytes)")
    session = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    self_test(session)
    if args.images:
        evaluate(session, args.images)


if __name__ == "__main__":
    main()
