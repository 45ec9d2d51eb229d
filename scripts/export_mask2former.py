"""Exports a Hugging Face Mask2Former semantic-segmentation checkpoint to the ONNX model `pgcm` scores with.

The scorer's model contract (FACTS.md section 5, docs/segmentation.md):
  input   pixel_values          f32 [1, 3, H, W]  ImageNet-normalised RGB
  outputs class_queries_logits  f32 [1, Q, K+1]   the last class is "no object"
          masks_queries_logits  f32 [1, Q, H/4, W/4]
          ... plus whatever other tensors the HF model returns (hidden states), which pgcm ignores.
The batch is fixed at 1 and the spatial size at --height x --width, by default 1024 x 1536: NRSeg
resized each image to 384x256 (Pillow BICUBIC) and detectron2's ResizeShortestEdge(1024) scaled
that x4, so its network ran at 1536x1024 (FACTS.md section 4), which is what `pgcm-score
--preprocess nrseg` (the default) feeds.

Exporter: the TorchScript exporter (`torch.onnx.export(..., dynamo=False)`). The dynamo exporter
of torch 2.15 needs `onnxscript`, which the project does not pin.

The GridSample fix: the TorchScript exporter turns the multi-scale deformable attention's
reference points (built with `torch.linspace`) into float64 ONNX tensors, so each GridSample gets
a float64 grid, which ONNX Runtime's CPU provider rejects ("Could not find an implementation for
GridSample(16)"). Two layers fix it (`--grid-fix both`, the default):
  patch  while exporting, `torch.nn.functional.grid_sample` is wrapped to cast its grid to the
         input's dtype, so the traced graph has a Cast(float32) in front of every GridSample;
  graph  after exporting, ONNX shape inference types every GridSample's grid, and a Cast to the
         input's type is inserted before any grid that is still not of that type.
The script then checks that every GridSample's grid is float32 and that the model loads in ONNX
Runtime's CPU provider.

Usage (with the project's venv; nothing is downloaded unless --checkpoint names a hub id):
  # a checkpoint downloaded beforehand with
  #   huggingface-cli download facebook/mask2former-swin-large-cityscapes-semantic --local-dir DIR
  HF_HUB_OFFLINE=1 .venv/bin/python scripts/export_mask2former.py --checkpoint DIR \\
      --out models/mask2former-cityscapes.onnx --check [--image frame.png]
  # a randomly initialised tiny Mask2Former (real architecture, 19 Cityscapes classes), for tests
  .venv/bin/python scripts/export_mask2former.py --tiny-random --check --out /tmp/tiny.onnx

--check runs ONNX Runtime and PyTorch on a random input (and on --image) and fails (exit 1) when
the logits differ by more than atol + rtol * max|PyTorch logits| or the semantic maps, computed in
detectron2's order (mask logits upsampled to the input before the sigmoid, then resized to a
quarter of the input: NRSeg's 384x256 at 1536x1024), agree on fewer than --min-agreement of the
pixels. A JSON sidecar `<out>.json` records the provenance
(checkpoint, sizes, opset, versions, output names, GridSample fixes, measured differences).

--dump-reference IMAGE OUT.npy writes the PyTorch model's own semantic map of IMAGE (uint8
[H/4, W/4] Cityscapes trainIds) for tests that compare the scorer's segmentation with PyTorch's:
IMAGE is preprocessed as NRSeg did with Pillow (at the default 1536x1024: `Image.resize((384,
256))`, BICUBIC, then BILINEAR x4 as detectron2's ResizeShortestEdge does on uint8; at another
export size one BILINEAR resize to it, as `--preprocess direct` does), run through PyTorch, and
post-processed in detectron2's order (OUT.npy) and in HF's (OUT.hf.npy).

Exit codes: 0 success, 1 a --check tolerance failed, 2 bad arguments or an export/load failure.
"""

import argparse
import contextlib
import json
import pathlib
import sys
import time

import numpy as np

# ImageNet statistics, as in pgcm::segment::{IMAGENET_MEAN, IMAGENET_STD} and HF's processor.
MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)

CITYSCAPES_TRAIN_IDS = [
    "road", "sidewalk", "building", "wall", "fence", "pole", "traffic light", "traffic sign",
    "vegetation", "terrain", "sky", "person", "rider", "car", "truck", "bus", "train",
    "motorcycle", "bicycle",
]  # fmt: skip

REQUIRED_INPUT = "pixel_values"
REQUIRED_OUTPUTS = ("class_queries_logits", "masks_queries_logits")


class ExportError(Exception):
    """An export or load failure (exit code 2)."""


def parse_args(argv):
    p = argparse.ArgumentParser(
        description="Export a Hugging Face Mask2Former semantic checkpoint to the ONNX model pgcm "
        "accepts (fixed batch 1, float32 GridSample grids), optionally checking ONNX Runtime "
        "against PyTorch.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--checkpoint",
        metavar="DIR_OR_HUB_ID",
        help="a local directory with config.json and the weights (e.g. from `huggingface-cli "
        "download facebook/mask2former-swin-large-cityscapes-semantic --local-dir DIR`), or a hub "
        "id, which transformers downloads unless HF_HUB_OFFLINE=1",
    )
    src.add_argument(
        "--tiny-random",
        action="store_true",
        help="a randomly initialised, seeded, tiny Mask2Former (small Swin backbone, 12 queries, 19 "
        "Cityscapes classes): the real architecture, for tests",
    )
    src.add_argument(
        "--swin-tiny-random",
        action="store_true",
        help="a randomly initialised Mask2Former with the architecture of "
        "facebook/mask2former-swin-tiny-cityscapes-semantic (Swin-T, 100 queries): the real "
        "model's size and cost without its weights, for timing the scorer",
    )
    p.add_argument("--out", required=True, type=pathlib.Path, help="the ONNX file to write")
    p.add_argument(
        "--height", type=int, default=1024, help="export input height (multiple of 32; NRSeg's network ran at 1024)"
    )
    p.add_argument(
        "--width", type=int, default=1536, help="export input width (multiple of 32; NRSeg's network ran at 1536)"
    )
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (GridSample needs >= 16)")
    p.add_argument("--seed", type=int, default=0, help="seed of --tiny-random and of the random check input")
    p.add_argument(
        "--grid-fix",
        choices=["both", "patch", "graph", "none"],
        default="both",
        help="how GridSample grids are made float32 (see the module docstring); `none` reproduces "
        "the float64 grids ONNX Runtime's CPU provider rejects",
    )
    p.add_argument("--check", action="store_true", help="compare ONNX Runtime with PyTorch; exit 1 above tolerance")
    p.add_argument(
        "--image",
        type=pathlib.Path,
        help="with --check: also compare on this image (any format Pillow reads)",
    )
    p.add_argument("--atol", type=float, default=1e-3, help="absolute logit tolerance of --check")
    p.add_argument("--rtol", type=float, default=1e-3, help="tolerance relative to max |PyTorch logit| of --check")
    p.add_argument(
        "--min-agreement",
        type=float,
        default=0.999,
        help="smallest fraction of pixels on which ONNX Runtime's and PyTorch's semantic maps must agree",
    )
    p.add_argument(
        "--dump-reference",
        nargs=2,
        metavar=("IMAGE", "OUT_NPY"),
        type=pathlib.Path,
        help="write the PyTorch model's semantic map of IMAGE (uint8 [H/4, W/4], NRSeg's preprocessing with "
        "Pillow, detectron2's post-processing order) to OUT_NPY, and HF's order to OUT.hf.npy",
    )
    args = p.parse_args(argv)
    if args.height <= 0 or args.width <= 0 or args.height % 32 or args.width % 32:
        p.error(f"--height and --width must be positive multiples of 32 (Swin), got {args.height} x {args.width}")
    if args.opset < 16:
        p.error(f"--opset must be >= 16 (GridSample), got {args.opset}")
    if args.image and not args.check:
        p.error("--image is only used by --check")
    return args


# ---------------------------------------------------------------------------------------------
# Images (Pillow: NRSeg resized with it, and so does the reference here).


def read_image(path):
    """An RGB image as uint8 [H, W, 3]."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"), np.uint8)
    except OSError as e:
        raise ExportError(f"{path}: cannot read the image: {e}") from e


# NRSeg's resize before detectron2 (release `mask2former_demo/demo_pre.py`) and detectron2's
# ResizeShortestEdge of it with the Cityscapes MIN_SIZE_TEST.
NRSEG_IMAGE_SIZE = (384, 256)
NRSEG_NETWORK_SIZE = (1536, 1024)


def resized(img, height, width):
    """The uint8 image the network sees, resized with Pillow as `pgcm-score --preprocess` does.

    At NRSeg's network size (1536x1024): `Image.resize((384, 256))` (Pillow's default BICUBIC), then
    BILINEAR to 1536x1024 (detectron2's ResizeShortestEdge resizes uint8 with Pillow); at any other
    size one BILINEAR resize (`--preprocess direct`).
    """
    from PIL import Image

    im = Image.fromarray(img)
    if (width, height) == NRSEG_NETWORK_SIZE:
        if im.size != NRSEG_IMAGE_SIZE:
            im = im.resize(NRSEG_IMAGE_SIZE, Image.Resampling.BICUBIC)
        im = im.resize(NRSEG_NETWORK_SIZE, Image.Resampling.BILINEAR)
    elif im.size != (width, height):
        im = im.resize((width, height), Image.Resampling.BILINEAR)
    return np.asarray(im, np.uint8)


def pixel_values(img, height, width):
    """ImageNet-normalised [1, 3, H, W] float32 of the resized image, as pgcm feeds the network."""
    import torch

    x = torch.from_numpy(resized(img, height, width).astype(np.float32) / 255.0).permute(2, 0, 1)[None]
    mean = torch.from_numpy(MEAN)[None, :, None, None]
    std = torch.from_numpy(STD)[None, :, None, None]
    return ((x - mean) / std).contiguous()


# ---------------------------------------------------------------------------------------------
# The model.


def allow_without_scipy():
    """Lets Mask2FormerForUniversalSegmentation be built without scipy.

    Only its training loss (Hungarian matching) uses scipy, yet the constructor requires it.
    Inference and export never reach the loss, so when scipy is missing the check is skipped.
    """
    try:
        import scipy.optimize  # noqa: F401
    except ImportError:
        import transformers.models.mask2former.modeling_mask2former as m2f

        m2f.requires_backends = lambda *args, **kwargs: None
        return False
    return True


def random_model(seed, backbone, **decoder):
    """A seeded, randomly initialised Mask2Former for the 19 Cityscapes classes: a Swin backbone
    with `backbone` settings, the pixel and transformer decoders with `decoder` (Mask2Former's
    defaults, the published Cityscapes configuration, for what is not given)."""
    import torch
    from transformers import Mask2FormerConfig, Mask2FormerForUniversalSegmentation, SwinConfig

    torch.manual_seed(seed)
    swin = SwinConfig(drop_path_rate=0.0, out_features=["stage1", "stage2", "stage3", "stage4"], **backbone)
    id2label = dict(enumerate(CITYSCAPES_TRAIN_IDS))
    config = Mask2FormerConfig(
        backbone_config=swin,
        num_labels=len(id2label),
        id2label=id2label,
        label2id={v: k for k, v in id2label.items()},
        **decoder,
    )
    return Mask2FormerForUniversalSegmentation(config)


def tiny_random_model(seed):
    return random_model(
        seed,
        dict(embed_dim=16, depths=[1, 1, 1, 1], num_heads=[1, 2, 2, 4], window_size=7),
        feature_size=32,  # GroupNorm(32, .) needs multiples of 32
        mask_feature_size=32,
        hidden_dim=32,
        encoder_feedforward_dim=64,
        encoder_layers=1,
        decoder_layers=2,
        num_attention_heads=2,
        dim_feedforward=64,
        num_queries=12,
        # The default init_std (0.02) gives near-uniform class scores and a one-class semantic
        # map; 0.4 gives several classes with boundaries, as a trained model's map has.
        init_std=0.4,
    )


def swin_tiny_random_model(seed):
    # The architecture of facebook/mask2former-swin-tiny-cityscapes-semantic: Swin-T and
    # Mask2Former's default decoders (256-d features, 100 queries, 6 pixel-decoder encoder
    # layers, 10 transformer decoder layers).
    return random_model(seed, dict(embed_dim=96, depths=[2, 2, 6, 2], num_heads=[3, 6, 12, 24], window_size=7))


def load_model(args):
    from transformers import Mask2FormerForUniversalSegmentation

    if args.tiny_random:
        model = tiny_random_model(args.seed)
    elif args.swin_tiny_random:
        model = swin_tiny_random_model(args.seed)
    else:
        local = pathlib.Path(args.checkpoint).expanduser()
        looks_local = args.checkpoint.startswith(("/", ".", "~")) or local.exists()
        if looks_local and not (local / "config.json").is_file():
            raise ExportError(f"{local} is not a checkpoint directory (no config.json)")
        try:
            model = Mask2FormerForUniversalSegmentation.from_pretrained(local if looks_local else args.checkpoint)
        except (OSError, ValueError) as e:
            raise ExportError(f"cannot load checkpoint {args.checkpoint}: {e}") from e
    model = model.float().eval()
    k = model.config.num_labels
    if k != len(CITYSCAPES_TRAIN_IDS):
        print(
            f"export: warning: the checkpoint has {k} classes, not the 19 Cityscapes trainIds pgcm scores with",
            file=sys.stderr,
        )
    return model


class TensorOutputs:
    """Wraps the HF model as `pixel_values -> every tensor of its output`, in the output's order."""

    def __init__(self, model):
        import torch

        class Wrapper(torch.nn.Module):
            def __init__(self, inner):
                super().__init__()
                self.inner = inner
                self.names = None

            def forward(self, pixel_values):
                out = self.inner(pixel_values=pixel_values, return_dict=True)
                items = [(k, v) for k, v in out.items() if isinstance(v, torch.Tensor)]
                if self.names is None:
                    self.names = [k for k, _ in items]
                return tuple(v for _, v in items)

        self.module = Wrapper(model).eval()

    def run(self, x):
        import torch

        with torch.no_grad():
            outs = self.module(x)
        return {name: t.numpy() for name, t in zip(self.module.names, outs)}


@contextlib.contextmanager
def float_grids(enabled):
    """While active, `F.grid_sample` casts its grid to its input's dtype (a Cast in the trace)."""
    import torch.nn.functional as F

    original = F.grid_sample

    def grid_sample(input, grid, *args, **kwargs):
        return original(input, grid.to(input.dtype), *args, **kwargs)

    if enabled:
        F.grid_sample = grid_sample
    try:
        yield
    finally:
        F.grid_sample = original


def export(wrapped, args):
    import torch

    x = torch.zeros(1, 3, args.height, args.width)
    wrapped.run(x)  # learns the output names
    names = list(wrapped.module.names)
    missing = [n for n in REQUIRED_OUTPUTS if n not in names]
    if missing:
        raise ExportError(f"the model returns no {missing} (outputs: {names})")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    with float_grids(args.grid_fix in ("both", "patch")), torch.no_grad():
        torch.onnx.export(
            wrapped.module,
            (x,),
            str(args.out),
            input_names=[REQUIRED_INPUT],
            output_names=names,
            opset_version=args.opset,
            do_constant_folding=True,
            dynamo=False,
        )
    print(f"export: traced {len(names)} outputs ({', '.join(names)}) in {time.time() - t0:.1f}s", file=sys.stderr)
    return names


def fix_grid_samples(path, repair):
    """Types every GridSample grid; with `repair`, casts grids not of the input's type to it.

    Returns (GridSample count, casts inserted, grid types after the pass).
    """
    import onnx
    from onnx import TensorProto, helper, shape_inference

    model = onnx.load(str(path))
    inferred = shape_inference.infer_shapes(model)
    g = inferred.graph
    elem = {
        v.name: v.type.tensor_type.elem_type
        for v in [*g.value_info, *g.input, *g.output]
        if v.type.HasField("tensor_type")
    }
    elem.update({t.name: t.data_type for t in g.initializer})
    nodes, inserted, new_nodes = 0, 0, []
    grid_types = []
    for node in model.graph.node:
        if node.op_type == "GridSample":
            nodes += 1
            want = elem.get(node.input[0], TensorProto.FLOAT) or TensorProto.FLOAT
            have = elem.get(node.input[1], TensorProto.UNDEFINED)
            if have != want and repair:
                cast_out = f"{node.input[1]}__float_grid_{inserted}"
                name = f"{node.name or 'GridSample'}/grid_cast"
                new_nodes.append(helper.make_node("Cast", [node.input[1]], [cast_out], to=want, name=name))
                model.graph.value_info.append(helper.make_empty_tensor_value_info(cast_out))
                model.graph.value_info[-1].type.tensor_type.elem_type = want
                node.input[1] = cast_out
                inserted += 1
                have = want
            grid_types.append(TensorProto.DataType.Name(have))
        new_nodes.append(node)
    if inserted:
        del model.graph.node[:]
        model.graph.node.extend(new_nodes)
        onnx.checker.check_model(model)
        if model.ByteSize() > 2_000_000_000:
            onnx.save(model, str(path), save_as_external_data=True, location=path.name + ".data")
        else:
            onnx.save(model, str(path))
    return nodes, inserted, grid_types


# ---------------------------------------------------------------------------------------------
# Post-processing and the check.


def hf_semantic_map(class_logits, mask_logits, target_size):
    """Mask2FormerImageProcessor.post_process_semantic_segmentation (transformers 5.27), verbatim.

    `check_against_hf_processor` confirms the two agree when transformers' processor can be
    built (it needs torchvision or Pillow).
    """
    import torch

    class_queries_logits = torch.from_numpy(class_logits)
    masks_queries_logits = torch.nn.functional.interpolate(
        torch.from_numpy(mask_logits), size=(384, 384), mode="bilinear", align_corners=False
    )
    masks_classes = class_queries_logits.softmax(dim=-1)[..., :-1]
    masks_probs = masks_queries_logits.sigmoid()
    segmentation = torch.einsum("bqc, bqhw -> bchw", masks_classes, masks_probs)
    maps = []
    for idx in range(segmentation.shape[0]):
        resized = torch.nn.functional.interpolate(
            segmentation[idx].unsqueeze(dim=0), size=target_size, mode="bilinear", align_corners=False
        )
        maps.append(resized[0].argmax(dim=0).numpy())
    return np.stack(maps)


def detectron2_semantic_map(class_logits, mask_logits, input_size, target_size):
    """detectron2's order (Mask2Former `mask2former/maskformer_model.py` `MaskFormer.forward` with
    SEM_SEG_POSTPROCESSING_BEFORE_INFERENCE = False, `semantic_inference`, detectron2
    `modeling/postprocessing.py` `sem_seg_postprocess`), in PyTorch.

    The mask logits are upsampled to the network input size before the sigmoid, combined with the
    class softmax (without "no object"), and the class scores resized to `target_size`; argmax.
    The network input here is never padded (export sizes are multiples of 32), so the crop is a
    no-op.
    """
    import torch

    masks = torch.nn.functional.interpolate(
        torch.from_numpy(mask_logits), size=input_size, mode="bilinear", align_corners=False
    )
    masks_classes = torch.from_numpy(class_logits).softmax(dim=-1)[..., :-1]
    segmentation = torch.einsum("bqc, bqhw -> bchw", masks_classes, masks.sigmoid())
    resized_scores = torch.nn.functional.interpolate(
        segmentation, size=target_size, mode="bilinear", align_corners=False
    )
    return resized_scores.argmax(dim=1).numpy()


def check_against_hf_processor(class_logits, mask_logits, target_size, ours):
    try:
        import torch
        from transformers import Mask2FormerImageProcessor
        from transformers.utils import ModelOutput

        processor = Mask2FormerImageProcessor()
    except Exception:  # noqa: BLE001 - the processor's optional backends are missing
        return None
    out = ModelOutput(
        class_queries_logits=torch.from_numpy(class_logits), masks_queries_logits=torch.from_numpy(mask_logits)
    )
    theirs = processor.post_process_semantic_segmentation(out, target_sizes=[target_size] * len(class_logits))
    same = all(np.array_equal(t.numpy(), o) for t, o in zip(theirs, ours))
    if not same:
        raise ExportError("the copied HF post-processing disagrees with transformers' processor")
    return True


def compare(session, wrapped, x, args, label):
    ort_out = dict(zip([o.name for o in session.get_outputs()], session.run(None, {REQUIRED_INPUT: x.numpy()})))
    pt_out = wrapped.run(x)
    report = {"input": label}
    ok = True
    for name in REQUIRED_OUTPUTS:
        a, b = ort_out[name], pt_out[name]
        if a.shape != b.shape:
            raise ExportError(f"{label}: `{name}` has shape {a.shape} in ONNX Runtime but {b.shape} in PyTorch")
        if not np.all(np.isfinite(a)):
            raise ExportError(f"{label}: ONNX Runtime's `{name}` is not finite")
        diff = float(np.max(np.abs(a.astype(np.float64) - b)))
        scale = float(np.max(np.abs(b)))
        tol = args.atol + args.rtol * scale
        report[name] = {"max_abs_diff": diff, "max_abs_value": scale, "tolerance": tol}
        ok &= diff <= tol
    size, out = (args.height, args.width), (args.height // 4, args.width // 4)
    m_ort = detectron2_semantic_map(ort_out["class_queries_logits"], ort_out["masks_queries_logits"], size, out)
    m_pt = detectron2_semantic_map(pt_out["class_queries_logits"], pt_out["masks_queries_logits"], size, out)
    agreement = float(np.mean(m_ort == m_pt))
    report["semantic_map_agreement"] = agreement
    hf_pt = hf_semantic_map(pt_out["class_queries_logits"], pt_out["masks_queries_logits"], out)
    report["hf_processor_cross_check"] = check_against_hf_processor(
        pt_out["class_queries_logits"], pt_out["masks_queries_logits"], out, hf_pt
    )
    # Informational: how much HF's post-processing order and detectron2's differ on this model.
    report["detectron2_vs_hf_order_agreement"] = float(np.mean(m_pt == hf_pt))
    ok &= agreement >= args.min_agreement
    c, m = report["class_queries_logits"], report["masks_queries_logits"]
    print(
        f"check [{label}]: max |ORT - PyTorch| class logits {c['max_abs_diff']:.3g} (tol {c['tolerance']:.3g}), "
        f"mask logits {m['max_abs_diff']:.3g} (tol {m['tolerance']:.3g}); detectron2-order maps agree on "
        f"{100 * agreement:.3f}% of pixels (min {100 * args.min_agreement:.3f}%) -> {'ok' if ok else 'FAIL'}",
        file=sys.stderr,
    )
    report["ok"] = bool(ok)
    return report


def open_session(path):
    import onnxruntime as ort

    try:
        return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    except Exception as e:  # noqa: BLE001 - ORT raises its own exception types
        raise ExportError(f"ONNX Runtime's CPU provider cannot load {path}: {e}") from e


def write_npy(path, array):
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, np.ascontiguousarray(array, np.uint8))


def main(argv=None):
    args = parse_args(argv)
    t0 = time.time()
    import onnx
    import onnxruntime
    import torch
    import transformers

    torch.set_grad_enabled(False)
    has_scipy = allow_without_scipy()
    model = load_model(args)
    wrapped = TensorOutputs(model)
    names = export(wrapped, args)
    nodes, inserted, grid_types = fix_grid_samples(args.out, repair=args.grid_fix in ("both", "graph"))
    print(
        f"export: {nodes} GridSample nodes, {inserted} grid casts inserted after export, "
        f"grid types {sorted(set(grid_types))}",
        file=sys.stderr,
    )
    session = open_session(args.out)
    shapes = {o.name: o.shape for o in session.get_outputs()}
    inputs = {i.name: i.shape for i in session.get_inputs()}
    if list(inputs) != [REQUIRED_INPUT] or inputs[REQUIRED_INPUT] != [1, 3, args.height, args.width]:
        raise ExportError(f"unexpected inputs {inputs}")

    sidecar = {
        "source": "tiny-random" if args.tiny_random else "swin-tiny-random" if args.swin_tiny_random else str(args.checkpoint),
        "seed": args.seed if args.tiny_random or args.swin_tiny_random else None,
        "model_type": model.config.model_type,
        "backbone": getattr(model.config.backbone_config, "model_type", None),
        "num_labels": model.config.num_labels,
        "num_queries": model.config.num_queries,
        "id2label": {str(k): v for k, v in model.config.id2label.items()},
        "input": {"name": REQUIRED_INPUT, "shape": inputs[REQUIRED_INPUT], "height": args.height, "width": args.width},
        "outputs": {n: shapes[n] for n in names},
        "opset": args.opset,
        "exporter": "torch.onnx.export(dynamo=False) (TorchScript)",
        "grid_fix": args.grid_fix,
        "gridsample_nodes": nodes,
        "gridsample_casts_inserted_after_export": inserted,
        "versions": {
            "torch": torch.__version__,
            "transformers": transformers.__version__,
            "onnx": onnx.__version__,
            "onnxruntime": onnxruntime.__version__,
            "scipy_available": has_scipy,
        },
        "check": None,
    }
    ok = True
    if args.check:
        g = torch.Generator().manual_seed(args.seed)
        reports = [compare(session, wrapped, torch.randn(1, 3, args.height, args.width, generator=g), args, "random")]
        if args.image:
            img = read_image(args.image)
            reports.append(compare(session, wrapped, pixel_values(img, args.height, args.width), args, str(args.image)))
        ok = all(r["ok"] for r in reports)
        sidecar["check"] = {"atol": args.atol, "rtol": args.rtol, "min_agreement": args.min_agreement, "runs": reports}
    if args.dump_reference:
        image, out = args.dump_reference
        img = read_image(image)
        pt = wrapped.run(pixel_values(img, args.height, args.width))
        size, target = (args.height, args.width), (args.height // 4, args.width // 4)
        ref = detectron2_semantic_map(pt["class_queries_logits"], pt["masks_queries_logits"], size, target)[0]
        ref_hf = hf_semantic_map(pt["class_queries_logits"], pt["masks_queries_logits"], target)[0]
        out_hf = out.with_name(out.stem + ".hf.npy")
        write_npy(out, ref)
        write_npy(out_hf, ref_hf)
        classes, counts = np.unique(ref, return_counts=True)
        sidecar["reference"] = {
            "image": str(image),
            "detectron2_map": str(out),
            "hf_map": str(out_hf),
            "detectron2_vs_hf_order_agreement": float(np.mean(ref == ref_hf)),
            "detectron2_map_class_pixels": {int(c): int(n) for c, n in zip(classes, counts)},
        }
        agree = sidecar["reference"]["detectron2_vs_hf_order_agreement"]
        print(
            f"export: wrote the PyTorch reference maps of {image} to {out} (detectron2 order) and {out_hf} "
            f"(HF order; they agree on {100 * agree:.2f}% of pixels)",
            file=sys.stderr,
        )
    sidecar["seconds"] = round(time.time() - t0, 1)
    side = args.out.with_name(args.out.name + ".json")
    side.write_text(json.dumps(sidecar, indent=2) + "\n")
    size_mb = args.out.stat().st_size / 1e6
    print(f"export: wrote {args.out} ({size_mb:.1f} MB) and {side} in {sidecar['seconds']}s", file=sys.stderr)
    if not ok:
        print("export: the check FAILED: ONNX Runtime and PyTorch disagree beyond the tolerance", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except ExportError as e:
        print(f"export: error: {e}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        sys.exit(130)
