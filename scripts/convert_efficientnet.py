"""Convert an efficientnet_pytorch checkpoint to the safetensors file `nrseg-train --pretrained` loads.

LSS and the NRSeg release start their image trunk from `EfficientNet.from_pretrained("efficientnet-b0")`
of the PyPI package `efficientnet_pytorch` (0.7.1), whose ImageNet weights are the file
`efficientnet-b0-355c32eb.pth` of the package's GitHub release (the URL is in
`efficientnet_pytorch/utils.py`, `url_map`). This script keeps the trunk's tensors under their
package names (`_conv_stem.weight`, `_blocks.0._depthwise_conv.weight`, ...), which
`nrseg::model::pretrained` maps to `camencode.trunk.*`, and drops what the trunk does not have:
the classifier (`_fc`), the head convolution and its BatchNorm (`_conv_head`, `_bn1`) and the
`num_batches_tracked` counters.

    convert_efficientnet.py efficientnet-b0-355c32eb.pth b0.safetensors

`--random-reference DIR` is the test mode (`trainer/tests/efficientnet_reference.rs`): it builds
`EfficientNet.from_name("efficientnet-b0")` with seeded random weights and BatchNorm statistics,
converts them like a checkpoint to `DIR/weights.safetensors`, and writes a seeded 1 x 3 x 128 x 352
input and the package's `extract_endpoints` features `reduction_1` .. `reduction_5` in eval mode
to `DIR/reference.safetensors`.
"""

import argparse
import sys

import torch
from safetensors.torch import save_file

# Top-level prefixes of the package's model that are not part of the trunk.
DROPPED_PREFIXES = ("_fc.", "_conv_head.", "_bn1.")


def trunk_tensors(state_dict):
    """The trunk's tensors of an efficientnet_pytorch state dict, float32 and contiguous."""
    out = {}
    for name, tensor in state_dict.items():
        if name.startswith(DROPPED_PREFIXES) or name.endswith("num_batches_tracked"):
            continue
        out[name] = tensor.detach().to(torch.float32).contiguous()
    return out


def convert(checkpoint, output):
    state_dict = torch.load(checkpoint, map_location="cpu", weights_only=True)
    if "state_dict" in state_dict:
        state_dict = state_dict["state_dict"]
    tensors = trunk_tensors(state_dict)
    if not any(name.startswith("_blocks.") for name in tensors):
        sys.exit(f"{checkpoint}: no `_blocks.*` tensors: not an efficientnet_pytorch state dict")
    save_file(tensors, output)
    print(f"{output}: {len(tensors)} trunk tensors")


def random_reference(directory, seed):
    from efficientnet_pytorch import EfficientNet

    torch.manual_seed(seed)
    model = EfficientNet.from_name("efficientnet-b0")
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                # Non-trivial statistics and affine parameters, so eval-mode BatchNorm is tested.
                module.running_mean.uniform_(-0.5, 0.5)
                module.running_var.uniform_(0.5, 2.0)
                module.weight.uniform_(0.5, 1.5)
                module.bias.uniform_(-0.2, 0.2)
    model.eval()
    images = torch.randn(1, 3, 128, 352)
    with torch.no_grad():
        endpoints = model.extract_endpoints(images)
    save_file(trunk_tensors(model.state_dict()), f"{directory}/weights.safetensors")
    reference = {"input": images.contiguous()}
    for k in range(1, 6):
        reference[f"reduction_{k}"] = endpoints[f"reduction_{k}"].contiguous()
    save_file(reference, f"{directory}/reference.safetensors")


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", nargs="?", help="efficientnet_pytorch .pth state dict")
    parser.add_argument("output", nargs="?", help="safetensors file to write")
    parser.add_argument("--random-reference", metavar="DIR", help="write seeded random weights and features")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.random_reference:
        random_reference(args.random_reference, args.seed)
    elif args.checkpoint and args.output:
        convert(args.checkpoint, args.output)
    else:
        parser.error("give CHECKPOINT OUTPUT, or --random-reference DIR")


if __name__ == "__main__":
    main()
