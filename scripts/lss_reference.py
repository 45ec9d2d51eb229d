"""A PyTorch reference of one full NRSeg LSS forward pass, for `trainer/tests/lss_reference.rs`.

The network is built here, independently of the Rust code, from the NRSeg release's
`model/LSS_stream_model.py` (`LiftSplatShoot` with `CamEncode_2`, `Up2`, `BevEncode`, and the
streaming `ConvGRU` of StreamMapNet that the release imports):

    trunk      EfficientNet.from_name("efficientnet-b0") of PyPI efficientnet_pytorch 0.7.1,
               endpoints by the release's rule (a map before the resolution halves, and the last)
    up2        cat[r3, up(r4), up(r5)] (bilinear, align_corners, to r3's size), then
               (conv3x3, BN, ReLU) x 2: 40 + 112 + 320 = 472 -> 512
    depthnet   conv1x1 512 -> D + C; depth = softmax of the first D; context = the next C;
               lifted = depth (x) context (CamEncode_2.get_depth_feat; the depth distribution is
               what train_UDA.py's DepthLoss supervises, saved as `depth`)
    geometry   p = R K^-1 [x z, y z, z] + t with (x, y) = post_rot^-1 ((u, v) - post_trans)
    splat      voxel pooling by sorted ranks and the cumsum trick, summing the points per cell
    stream     first frame: ConvGRU(h = F, x = F): z, r = sigmoid(conv1x1[h, x]),
               q = conv1x1[r h, x], LayerNorm over channels of (1 - z) h + z q
    bevencode  ResNet-18 conv1/bn1/layer1..3, up1 = Up(64 + 256 -> 256, x4), then the head:
               upsample x2, conv3x3 256 -> 128, BN, ReLU, and two conv1x1 (out_1, out_2)

Two conventions are the project's, not the release's, and are documented in
`trainer/src/model/lss.rs`: the frustum puts feature cell (i, j) at the centre of its pixel block,
((j + 1/2) d, (i + 1/2) d), where the release uses linspace(0, W - 1, fW); and a point goes to
the BEV cell the labels use (cell k centred at lo + k res: the release's pooling with bounds
shifted by half a cell, and floor where the release's `.long()` truncates toward zero).

Everything runs in float64, so that no frustum point lands within rounding distance of a cell
border and the two implementations must agree to ~1e-9; the script checks that margin.

    lss_reference.py DIR [--seed N]

writes DIR/weights.safetensors (every tensor under the name nrseg gives it, `release_to_nrseg`
documents the mapping) and DIR/reference.safetensors: the inputs (images, rots, trans, intrins,
post_rots, post_trans), the splat, the fused feature, both heads' logits, the depth distribution
(and `depth_mutated`, a wrong port the check must tell apart), and one ConvGRU step with a state
different from the input (gru_h, gru_x, gru_out).
"""

import argparse
import math

import torch
import torch.nn.functional as F
from efficientnet_pytorch import EfficientNet
from safetensors.torch import save_file
from torch import nn

from convert_efficientnet import DROPPED_PREFIXES

IMAGE = (128, 352)
DOWNSAMPLE = 8
DEPTH = (4.0, 45.0, 1.0)
CAMERA_CHANNELS = 64
GRID = (-50.0, 0.5, 200)  # centre of cell 0, resolution, cells per side
Z_RANGE = (-10.0, 10.0)
CLASSES = 6


def conv_bn_relu(c_in, c_out):
    return [nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU()]


class Up(nn.Module):
    """The release's `Up` / `Up2`: coarse maps upsampled to the fine map, concatenated after it."""

    def __init__(self, c_in, c_out):
        super().__init__()
        self.conv = nn.Sequential(*conv_bn_relu(c_in, c_out), *conv_bn_relu(c_out, c_out))

    def forward(self, fine, *coarse):
        size = fine.shape[-2:]
        ups = [F.interpolate(c, size, mode="bilinear", align_corners=True) for c in coarse]
        return self.conv(torch.cat([fine, *ups], 1))


class CamEncode(nn.Module):
    def __init__(self, depth_bins):
        super().__init__()
        self.depth_bins = depth_bins
        self.trunk = EfficientNet.from_name("efficientnet-b0")
        self.up2 = Up(320 + 112 + 40, 512)
        self.depthnet = nn.Conv2d(512, depth_bins + CAMERA_CHANNELS, 1)

    def endpoints(self, x):
        trunk = self.trunk
        x = trunk._swish(trunk._bn0(trunk._conv_stem(x)))
        out, previous = [], x
        for block in trunk._blocks:
            x = block(x)  # eval mode: no drop-connect
            if previous.shape[2] > x.shape[2]:
                out.append(previous)
            previous = x
        out.append(x)
        return out

    def forward(self, images):
        r = self.endpoints(images)
        x = self.depthnet(self.up2(r[2], r[3], r[4]))
        depth = x[:, : self.depth_bins].softmax(1)
        context = x[:, self.depth_bins : self.depth_bins + CAMERA_CHANNELS]
        # A wrong port for the check to tell apart: the softmax over every channel, then the bins.
        self.depth_mutated = x.softmax(1)[:, : self.depth_bins]
        return depth.unsqueeze(1) * context.unsqueeze(2), depth  # [BN, C, D, fH, fW], [BN, D, fH, fW]


class BasicBlock(nn.Module):
    """torchvision's ResNet basic block (the release takes resnet18's layers)."""

    def __init__(self, c_in, c_out, stride):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x):
        y = self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x)))))
        return F.relu(y + (x if self.downsample is None else self.downsample(x)))


class BevEncode(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(CAMERA_CHANNELS, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        stages = [(64, 64, 1), (64, 128, 2), (128, 256, 2)]
        for k, (c_in, c_out, stride) in enumerate(stages, 1):
            setattr(self, f"layer{k}", nn.Sequential(BasicBlock(c_in, c_out, stride), BasicBlock(c_out, c_out, 1)))
        self.up1 = Up(64 + 256, 256)
        self.up2 = nn.Sequential(nn.Upsample(scale_factor=2, mode="bilinear", align_corners=True), *conv_bn_relu(256, 128))
        self.out_1 = nn.Conv2d(128, CLASSES, 1)
        self.out_2 = nn.Conv2d(128, CLASSES, 1)

    def forward(self, x):
        x = F.relu(self.bn1(self.conv1(x)))
        x1 = self.layer1(x)
        x3 = self.layer3(self.layer2(x1))
        x = self.up2(self.up1(x1, x3))
        return self.out_1(x), self.out_2(x)


class ConvGRU(nn.Module):
    def __init__(self, channels):
        super().__init__()
        self.convz = nn.Conv2d(2 * channels, channels, 1, bias=False)
        self.convr = nn.Conv2d(2 * channels, channels, 1, bias=False)
        self.convq = nn.Conv2d(2 * channels, channels, 1, bias=False)
        self.ln = nn.LayerNorm(channels)

    def forward(self, h, x):
        hx = torch.cat([h, x], 1)
        z = torch.sigmoid(self.convz(hx))
        r = torch.sigmoid(self.convr(hx))
        q = self.convq(torch.cat([r * h, x], 1))
        out = (1 - z) * h + z * q
        return self.ln(out.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


def frustum():
    """[D, fH, fW, 3] of (u, v, depth), feature cells at the centres of their pixel blocks."""
    fh, fw = IMAGE[0] // DOWNSAMPLE, IMAGE[1] // DOWNSAMPLE
    depths = torch.arange(*DEPTH, dtype=torch.float64)
    u = (torch.arange(fw, dtype=torch.float64) + 0.5) * DOWNSAMPLE
    v = (torch.arange(fh, dtype=torch.float64) + 0.5) * DOWNSAMPLE
    d, vv, uu = torch.meshgrid(depths, v, u, indexing="ij")
    return torch.stack([uu, vv, d], -1)


def geometry(points, rots, trans, intrins, post_rots, post_trans):
    """Frustum points in the ego frame, [B, N, D, fH, fW, 3], as the release's get_geometry."""
    b, n = trans.shape[:2]
    p = points.view(1, 1, *points.shape) - post_trans.view(b, n, 1, 1, 1, 3)
    p = torch.inverse(post_rots).view(b, n, 1, 1, 1, 3, 3).matmul(p.unsqueeze(-1)).squeeze(-1)
    p = torch.cat([p[..., :2] * p[..., 2:3], p[..., 2:3]], -1)
    combine = rots.matmul(torch.inverse(intrins))
    return combine.view(b, n, 1, 1, 1, 3, 3).matmul(p.unsqueeze(-1)).squeeze(-1) + trans.view(b, n, 1, 1, 1, 3)


def cell_coordinates(points):
    """(row, column) coordinates whose floor is the cell: (p - lo) / res + 1/2."""
    lo, res, _ = GRID
    return (points[..., :2] - lo) / res + 0.5


def voxel_pooling(lifted, points):
    """Sum pooling by the cumsum trick: sort by cell, cumulative sum, differences at the ends."""
    b = lifted.shape[0]
    channels = lifted.shape[-1]
    _, _, size = GRID
    x = lifted.reshape(-1, channels)
    q = cell_coordinates(points).reshape(-1, 2).floor().long()
    z = points.reshape(-1, 3)[:, 2]
    batch = torch.arange(b).repeat_interleave(x.shape[0] // b)
    kept = (q >= 0).all(1) & (q < size).all(1) & (z >= Z_RANGE[0]) & (z < Z_RANGE[1])
    x, q, batch = x[kept], q[kept], batch[kept]
    ranks = (batch * size + q[:, 0]) * size + q[:, 1]
    order = ranks.argsort()
    x, ranks = x[order].cumsum(0), ranks[order]
    last = torch.ones_like(ranks, dtype=torch.bool)
    last[:-1] = ranks[1:] != ranks[:-1]
    x, ranks = x[last], ranks[last]
    x = torch.cat([x[:1], x[1:] - x[:-1]])
    final = torch.zeros(b * size * size, channels, dtype=x.dtype)
    final[ranks] = x
    return final.view(b, size, size, channels).permute(0, 3, 1, 2).contiguous()


class Lss(nn.Module):
    def __init__(self):
        super().__init__()
        self.depth_bins = len(torch.arange(*DEPTH))
        self.camencode = CamEncode(self.depth_bins)
        self.stream_fusion_neck = ConvGRU(CAMERA_CHANNELS)
        self.bevencode = BevEncode()

    def forward(self, images, rots, trans, intrins, post_rots, post_trans):
        b, n, c, h, w = images.shape
        lifted, depth = self.camencode(images.view(b * n, c, h, w))
        self.depth = depth.view(b, n, *depth.shape[1:])
        self.depth_mutated = self.camencode.depth_mutated.view(b, n, *depth.shape[1:])
        fh, fw = h // DOWNSAMPLE, w // DOWNSAMPLE
        lifted = lifted.view(b, n, CAMERA_CHANNELS, self.depth_bins, fh, fw).permute(0, 1, 3, 4, 5, 2)
        points = geometry(frustum(), rots, trans, intrins, post_rots, post_trans)
        splat = voxel_pooling(lifted, points)
        fused = self.stream_fusion_neck(splat, splat)
        return points, splat, fused, self.bevencode(fused)


# The release's module names (left) to nrseg's variable names (right), by prefix.
RELEASE_TO_NRSEG = [
    ("stream_fusion_neck.", "temporal."),
    ("bevencode.up2.1.", "bidpp.shared.conv."),
    ("bevencode.up2.2.", "bidpp.shared.bn."),
    ("bevencode.out_1.", "bidpp.multinomial.out."),
    ("bevencode.out_2.", "bidpp.dirichlet.out."),
]
# The trunk's classification head, which LSS does not use (as convert_efficientnet.py drops it).
UNUSED = tuple(f"camencode.trunk.{prefix}" for prefix in DROPPED_PREFIXES)


def release_to_nrseg(state_dict):
    out = {}
    for name, tensor in state_dict.items():
        if name.startswith(UNUSED) or name.endswith("num_batches_tracked"):
            continue
        for old, new in RELEASE_TO_NRSEG:
            if name.startswith(old):
                name = new + name[len(old) :]
                break
        out[name] = tensor.detach().contiguous()
    return out


def randomise(model):
    """Seeded non-trivial BatchNorm and LayerNorm parameters, so eval-mode normalisation counts."""
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, nn.BatchNorm2d):
                module.running_mean.uniform_(-0.5, 0.5)
                module.running_var.uniform_(0.5, 2.0)
                module.weight.uniform_(0.5, 1.5)
                module.bias.uniform_(-0.2, 0.2)
            elif isinstance(module, nn.LayerNorm):
                module.weight.uniform_(0.5, 1.5)
                module.bias.uniform_(-0.2, 0.2)


def rotation(yaw, pitch):
    """Camera (x right, y down, z forward) to ego (x forward, y left, z up), yawed and pitched."""
    to_ego = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)
    cp, sp, cy, sy = math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    pitch_m = torch.tensor([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]], dtype=torch.float64)
    yaw_m = torch.tensor([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return yaw_m @ pitch_m @ to_ego


def cameras(generator):
    """Two samples of three cameras each, nuScenes-like: 1600 x 900 intrinsics, then a resize to
    0.22, a crop to 128 x 352, and per camera a different augmentation (none, a flip, a rotation)."""
    yaws = [[0.0, 0.96, -0.96], [math.pi, 1.9, -1.9]]
    rots, trans, intrins, post_rots, post_trans = [], [], [], [], []
    for sample in yaws:
        for k, yaw in enumerate(sample):
            jitter = torch.rand(4, generator=generator, dtype=torch.float64) - 0.5
            rots.append(rotation(yaw + 0.05 * jitter[0].item(), 0.03 * jitter[1].item()))
            trans.append(torch.tensor([1.2 * math.cos(yaw) + jitter[2].item(), 0.5 * math.sin(yaw), 1.55 + 0.1 * jitter[3].item()], dtype=torch.float64))
            f = 1260.0 + 20.0 * k
            intrins.append(torch.tensor([[f, 0.0, 800.0 + 10 * k], [0.0, f, 460.0 - 5 * k], [0.0, 0.0, 1.0]], dtype=torch.float64))
            scale, crop = 0.22, 70.0
            post = torch.tensor([[scale, 0.0], [0.0, scale]], dtype=torch.float64)
            shift = torch.tensor([0.0, -crop], dtype=torch.float64)
            if k == 1:  # a horizontal flip of the 352-wide image
                post = torch.tensor([[-1.0, 0.0], [0.0, 1.0]], dtype=torch.float64) @ post
                shift = torch.tensor([IMAGE[1] - shift[0].item(), shift[1].item()], dtype=torch.float64)
            if k == 2:  # a 4 degree rotation about the image centre
                a = math.radians(4.0)
                turn = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=torch.float64)
                centre = torch.tensor([IMAGE[1] / 2, IMAGE[0] / 2], dtype=torch.float64)
                post, shift = turn @ post, turn @ (shift - centre) + centre
            rot3 = torch.eye(3, dtype=torch.float64)
            rot3[:2, :2] = post
            post_rots.append(rot3)
            post_trans.append(torch.cat([shift, torch.zeros(1, dtype=torch.float64)]))
    view = lambda ts, *shape: torch.stack(ts).view(2, 3, *shape)
    return view(rots, 3, 3), view(trans, 3), view(intrins, 3, 3), view(post_rots, 3, 3), view(post_trans, 3)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("directory")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    torch.manual_seed(args.seed)
    generator = torch.Generator().manual_seed(args.seed)
    model = Lss().double()
    randomise(model)
    model.eval()
    images = torch.randn(2, 3, 3, *IMAGE, generator=generator, dtype=torch.float64)
    geometry_inputs = cameras(generator)
    with torch.no_grad():
        points, splat, fused, (multinomial, dirichlet) = model(images, *geometry_inputs)
        gru_h = torch.randn(2, CAMERA_CHANNELS, 5, 7, generator=generator, dtype=torch.float64)
        gru_x = torch.randn(2, CAMERA_CHANNELS, 5, 7, generator=generator, dtype=torch.float64)
        gru_out = model.stream_fusion_neck(gru_h, gru_x)

    # No kept point may sit within rounding distance of a cell border, or the two
    # implementations could disagree on a cell for reasons that are not the model's.
    q = cell_coordinates(points)
    inside = ((q >= 0) & (q < GRID[2])).all(-1) & (points[..., 2] >= Z_RANGE[0]) & (points[..., 2] < Z_RANGE[1])
    margin = (q - q.round()).abs()[inside].min().item()
    assert margin > 1e-7, f"a frustum point lies {margin} cells from a border: change --seed"
    assert inside.sum() > 100_000, "too few frustum points land on the grid"

    save_file(release_to_nrseg(model.state_dict()), f"{args.directory}/weights.safetensors")
    names = ["images", "rots", "trans", "intrins", "post_rots", "post_trans"]
    reference = dict(zip(names, (images, *geometry_inputs)))
    reference.update(splat=splat, fused=fused, multinomial=multinomial, dirichlet=dirichlet)
    reference.update(gru_h=gru_h, gru_x=gru_x, gru_out=gru_out)
    reference.update(depth=model.depth, depth_mutated=model.depth_mutated)
    save_file({name: t.contiguous() for name, t in reference.items()}, f"{args.directory}/reference.safetensors")
    print(f"{args.directory}: {inside.sum().item()} frustum points on the grid, nearest border {margin:.2e} cells")


if __name__ == "__main__":
    main()
