"""Ported pieces of the NRSeg release, for the per-term checks of `trainer/tests/release_reference.rs`.

Each subcommand runs one term or choice of the release (`lynn-yu/NRSeg`, and the authors'
`lynn-yu/HierDAMap` `tools.py` where NRSeg's own `tools.py` is not published) on seeded inputs,
or on the inputs the Rust test wrote, and saves the inputs, the result, and the result of a
plausible wrong port (`*_mutated`): the Rust test must agree with the first and disagree with the
second, so a comparison that cannot tell them apart fails.

    depth-loss OUT      HierDAMap tools.py DepthLoss (filter_empty, cross_entropy with weights) and
                        train_UDA.py's 41 depth_weights; mutated: the unweighted cross-entropy
    dice OUT            HierDAMap tools.py Dice_Loss (sums over the batch per class, 1e-5 below);
                        mutated: one Dice per sample and class
    views OUT           data/Stream_nus_seg.py sample_augmentation (not training: the bottom crop),
                        sample_augmentation_simple + data/tools.py img_transform_simple (the
                        teacher's squashed view), and LSS's centred evaluation crop, as post_rot /
                        post_tran; mutated: the released view with the centred crop
    lidar DATAROOT REQ OUT
                        data/tools.py get_lidar_data_to_img (nsweeps, min_distance 2.2, the
                        augmentation's post_rots / post_trans from REQ), on the fixture world through
                        the nuscenes devkit; mutated: np.add.at counts instead of the `+= 1` occupancy
    temporal OUT        model/LSS_stream_model.py update_bev_feature: the whole-cell shift
                        (`// 0.5`), torchvision's affine (transforms/functional.py affine,
                        _get_inverse_affine_matrix; _functional_tensor.py _gen_affine_grid,
                        _apply_grid_transform with fill=[0.0]) and trans_loss; mutated: the
                        fractional shift without `// 0.5`
    consistency IN OUT  train_UDA.py loss_bev = 0.1 w1 mean((x_bev_un - x_bev_un_ori)^2) + w1 a,
                        a = mean((sig_s - sig_t)^2 + w_edl (p_s - p_t)^2); mutated: 0.5 beta on the
                        evidential part (this project's paper recipe)
    split OUT           data/sampler/group_sampler.py _sample_sub_sequence's cut points
                        (seq_split_num); mutated: without idx.remove(0)
    erfnet OUT          model/erfnet.py Decoder(6, k=2) after CamEncode_2.conc, seeded weights and
                        BatchNorm statistics, float64, eval mode, under nrseg's variable names;
                        mutated: BatchNorm eps 1e-5 instead of ERFNet's 1e-3
"""

import argparse
import json
import math
import os
import sys

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

# train_UDA.py, depth_weights.
DEPTH_WEIGHTS = [2.4, 1.2, 1.0, 1.1, 1.2, 1.4, 1.8, 2.3, 2.7, 3.5,
                 3.6, 3.9, 4.8, 5.8, 5.4, 5.3, 5.0, 5.4, 5.3, 5.9,
                 6.5, 7.0, 7.5, 7.5, 8.5, 10.3, 10.9, 9.8, 11.5, 13.1,
                 15.1, 15.1, 16.3, 16.3, 17.8, 19.6, 21.8, 24.5, 24.5, 28.0,
                 28.0]  # fmt: skip


def save(path, tensors):
    save_file({k: v.contiguous() for k, v in tensors.items()}, path)


# --- depth loss: HierDAMap tools.py, DepthLoss ----------------------------------------------


class DepthLoss(torch.nn.Module):
    def __init__(self, depth_weight=None):
        super().__init__()
        self.depth_weight = depth_weight

    def cross_entropy(self, pred, soft_targets):
        if self.depth_weight is None:
            return torch.mean(torch.sum(-soft_targets * torch.log(pred), 1))
        return torch.mean(torch.matmul(-soft_targets * torch.log(pred), self.depth_weight))

    def filter_empty(self, depth, lidars):
        d = lidars.shape[-1]
        lidars, depth = lidars.reshape(-1, d), depth.reshape(-1, d)
        mask = torch.logical_and(torch.sum(lidars, 1) > 0, torch.min(depth, 1)[0] > 0)
        return depth[mask, :], lidars[mask, :]

    def forward(self, depth, lidars):
        depth, lidars = depth.permute(0, 1, 3, 4, 2), lidars.permute(0, 1, 3, 4, 2)
        depth, lidars = self.filter_empty(depth, lidars)
        lidars = lidars / lidars.sum(dim=1).view(-1, 1)
        loss = self.cross_entropy(depth, lidars)
        return loss, torch.isnan(loss).item()


def depth_loss(args):
    g = torch.Generator().manual_seed(args.seed)
    depth = torch.randn(2, 3, 41, 4, 6, generator=g, dtype=torch.float64).mul(2.0).softmax(2)
    # One cell with a zero probability: filter_empty drops it even though it has points.
    depth[0, 0, :, 0, 0] = 0.0
    depth[0, 0, 5, 0, 0] = 1.0
    occupancy = (torch.rand(2, 3, 41, 4, 6, generator=g, dtype=torch.float64) < 0.06).double()
    occupancy[0, 0, 5, 0, 0] = 1.0
    occupancy[1, 2, :, 1, :] = 0.0  # a row of cells without points
    w = torch.tensor(DEPTH_WEIGHTS, dtype=torch.float64)
    loss, nan = DepthLoss(w)(depth, occupancy)
    mutated, _ = DepthLoss(None)(depth, occupancy)
    _, empty_nan = DepthLoss(w)(depth, torch.zeros_like(occupancy))
    assert not nan and empty_nan, "the release's loss is finite with points, NaN without"
    save(args.out, dict(depth=depth, occupancy=occupancy, loss=loss.view(1), loss_mutated=mutated.view(1)))


# --- Dice: HierDAMap tools.py, Dice_Loss ----------------------------------------------------


def dice_loss(logits, labels, per_sample=False):
    p = logits.sigmoid()
    if per_sample:  # the wrong port: one Dice per sample and class, then the mean
        intersection = (2 * p * labels).sum(dim=-1).sum(dim=-1)
        union = (p + labels).sum(dim=-1).sum(dim=-1)
        return 1 - (intersection / (union + 1e-5)).mean()
    intersection = (2 * p * labels).sum(dim=0).sum(dim=-1).sum(dim=-1)
    union = (p + labels).sum(dim=0).sum(dim=-1).sum(dim=-1)
    return 1 - (intersection / (union + 1e-5)).mean()


def dice(args):
    g = torch.Generator().manual_seed(args.seed)
    logits = torch.randn(3, 6, 8, 8, generator=g, dtype=torch.float64)
    labels = (torch.rand(3, 6, 8, 8, generator=g, dtype=torch.float64) < 0.3).double()
    labels[:, 4] = 0.0  # a class absent from the whole batch
    save(args.out, dict(
        logits=logits, labels=labels,
        loss=dice_loss(logits, labels).view(1), loss_mutated=dice_loss(logits, labels, per_sample=True).view(1),
    ))  # fmt: skip


# --- views: data/Stream_nus_seg.py and data/tools.py ----------------------------------------


def get_rot(h):
    return torch.tensor([[np.cos(h), np.sin(h)], [-np.sin(h), np.cos(h)]], dtype=torch.float64)


def img_transform_post(resize, crop, flip, rotate):
    """data/tools.py img_transform's post-homography (the image itself is not needed here)."""
    post_rot, post_tran = torch.eye(2, dtype=torch.float64), torch.zeros(2, dtype=torch.float64)
    if isinstance(resize, tuple):
        resize = torch.tensor([[resize[0], 0], [0, resize[1]]], dtype=torch.float64)
    post_rot = post_rot * resize
    post_tran = post_tran - torch.tensor(crop[:2], dtype=torch.float64)
    if flip:
        a = torch.tensor([[-1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
        b = torch.tensor([crop[2] - crop[0], 0.0], dtype=torch.float64)
        post_rot, post_tran = a.matmul(post_rot), a.matmul(post_tran) + b
    a = get_rot(rotate / 180 * np.pi)
    b = torch.tensor([crop[2] - crop[0], crop[3] - crop[1]], dtype=torch.float64) / 2
    b = a.matmul(-b) + b
    return a.matmul(post_rot), a.matmul(post_tran) + b


def eval_crop(h, w, fh, fw, bot_pct):
    """sample_augmentation when not training, with the bottom fraction `bot_pct` cut off (the
    release: 0; LSS's centred view: the middle of bot_pct_lim)."""
    resize = max(fh / h, fw / w)
    new_w, new_h = int(w * resize), int(h * resize)
    crop_h = int((1 - bot_pct) * new_h) - fh
    crop_w = int(max(0, new_w - fw) / 2)
    return resize, (crop_w, crop_h, crop_w + fw, crop_h + fh)


def img_transform_simple_post(resize):
    rot_resize = torch.tensor([[resize[0], 0], [0, resize[1]]], dtype=torch.float64)
    return rot_resize @ torch.eye(2, dtype=torch.float64), rot_resize @ torch.zeros(2, dtype=torch.float64)


def views(args):
    out = []
    for (h, w), (fh, fw) in [((900, 1600), (128, 352)), ((900, 1600), (64, 192)), ((900, 1600), (256, 704))]:
        resize, crop = eval_crop(h, w, fh, fw, 0.0)
        released = img_transform_post(resize, crop, False, 0)
        resize_c, crop_c = eval_crop(h, w, fh, fw, float(np.mean((0.0, 0.22))))
        centred = img_transform_post(resize_c, crop_c, False, 0)
        # sample_augmentation_simple: resize = (fW / 1600, fH / 900), resize_dims = (fW, fH).
        squashed = img_transform_simple_post((fw / w, fh / h))
        as_list = lambda m: [m[0].tolist(), m[1].tolist()]
        out.append(dict(
            real=[w, h], input=[fw, fh], released=as_list(released), centred=as_list(centred),
            squashed=as_list(squashed), released_mutated=as_list(centred), squashed_mutated=as_list(released),
        ))  # fmt: skip
    with open(args.out, "w") as f:
        json.dump(out, f)


# --- LiDAR depth targets: data/tools.py get_lidar_data_to_img -------------------------------


def get_lidar_data_to_img(nusc, sample_rec, final_dim, post_rots, post_trans, cams, downsample, nsweeps,
                          min_distance, counts=False):  # fmt: skip
    from functools import reduce

    from nuscenes.utils.data_classes import LidarPointCloud
    from nuscenes.utils.geometry_utils import transform_matrix
    from pyquaternion import Quaternion

    points = np.zeros((4, 0))
    ref_sd_rec = nusc.get("sample_data", sample_rec["data"]["LIDAR_TOP"])
    ref_pose_rec = nusc.get("ego_pose", ref_sd_rec["ego_pose_token"])
    car_from_global = transform_matrix(ref_pose_rec["translation"], Quaternion(ref_pose_rec["rotation"]), inverse=True)
    current_sd_rec = ref_sd_rec
    for _ in range(nsweeps):
        current_pc = LidarPointCloud.from_file(os.path.join(nusc.dataroot, current_sd_rec["filename"]))
        current_pc.remove_close(min_distance)
        current_pose_rec = nusc.get("ego_pose", current_sd_rec["ego_pose_token"])
        global_from_car = transform_matrix(current_pose_rec["translation"], Quaternion(current_pose_rec["rotation"]), inverse=False)
        current_cs_rec = nusc.get("calibrated_sensor", current_sd_rec["calibrated_sensor_token"])
        car_from_current = transform_matrix(current_cs_rec["translation"], Quaternion(current_cs_rec["rotation"]), inverse=False)
        current_pc.transform(reduce(np.dot, [car_from_global, global_from_car, car_from_current]))
        points = np.concatenate((points, current_pc.points), 1)
        if current_sd_rec["prev"] == "":
            break
        current_sd_rec = nusc.get("sample_data", current_sd_rec["prev"])

    ogfh, ogfw = final_dim
    fh, fw = ogfh // downsample, ogfw // downsample
    depth_bins = np.array([4.0, 45.0, 1.0])
    d = np.rint((depth_bins[1] - depth_bins[0]) / depth_bins[2]).astype(int)
    points_imgs = np.zeros((len(cams), d, fh, fw))
    for count, cam in enumerate(cams):
        cam_rec = nusc.get("sample_data", sample_rec["data"][cam])
        cam_calib_rec = nusc.get("calibrated_sensor", cam_rec["calibrated_sensor_token"])
        cam_pose_rec = nusc.get("ego_pose", cam_rec["ego_pose_token"])
        car_to_global = transform_matrix(ref_pose_rec["translation"], Quaternion(ref_pose_rec["rotation"]), inverse=False)
        global_to_cam_ego = transform_matrix(cam_pose_rec["translation"], Quaternion(cam_pose_rec["rotation"]), inverse=True)
        cam_ego_to_cam = transform_matrix(cam_calib_rec["translation"], Quaternion(cam_calib_rec["rotation"]), inverse=True)
        trans_matrix = reduce(np.dot, [cam_ego_to_cam, global_to_cam_ego, car_to_global])
        pl = trans_matrix.dot(np.vstack((points[:3, :], np.ones(points.shape[1]))))[:3, :]
        # project_to_image(normalize=True, keep_depth=True)
        view = np.array(cam_calib_rec["camera_intrinsic"])
        pl = np.dot(view, pl)
        pl = np.concatenate((pl[0:2, :] / pl[2:3, :], pl[2:3, :]), axis=0)
        pl = np.dot(post_rots[count], pl) + post_trans[count].reshape(3, 1)
        mask = np.ones(pl.shape[1], dtype=bool)
        mask = np.logical_and(mask, pl[2, :] > (depth_bins[0] - depth_bins[2] / 2.0))
        mask = np.logical_and(mask, pl[2, :] < (depth_bins[1] - depth_bins[2] / 2.0))
        mask = np.logical_and(mask, pl[0, :] > 0)
        mask = np.logical_and(mask, (pl[0, :] // downsample) < fw)
        mask = np.logical_and(mask, pl[1, :] > 0)
        mask = np.logical_and(mask, (pl[1, :] // downsample) < fh)
        pl = pl[:, mask]
        index = (count, np.rint((pl[2, :] - depth_bins[0]) / depth_bins[2]).astype(int),
                 pl[1, :].astype(int) // downsample, pl[0, :].astype(int) // downsample)  # fmt: skip
        if counts:
            np.add.at(points_imgs, index, 1)
        else:
            points_imgs[index] += 1
    return points_imgs


def lidar(args):
    from nuscenes.nuscenes import NuScenes

    with open(args.request) as f:
        req = json.load(f)
    nusc = NuScenes(version=req["version"], dataroot=args.dataroot, verbose=False)
    sample = nusc.get("sample", req["sample"])
    post_rots, post_trans = [], []
    for rows in req["affines"]:
        r = np.eye(3)
        r[:2, :2] = np.array(rows)[:, :2]
        t = np.zeros(3)
        t[:2] = np.array(rows)[:, 2]
        post_rots.append(r)
        post_trans.append(t)
    post_rots, post_trans = np.stack(post_rots), np.stack(post_trans)
    final_dim = (req["input"][1], req["input"][0])
    common = (nusc, sample, final_dim, post_rots, post_trans, req["cameras"], req["downsample"], req["sweeps"], 2.2)
    occupancy = get_lidar_data_to_img(*common)
    mutated = get_lidar_data_to_img(*common, counts=True)
    save(args.out, dict(occupancy=torch.from_numpy(occupancy), occupancy_mutated=torch.from_numpy(mutated)))


# --- temporal: LSS_stream_model.py update_bev_feature with torchvision's affine -------------


def _get_inverse_affine_matrix(center, angle, translate, scale, shear):
    """torchvision transforms/functional.py."""
    rot = math.radians(angle)
    sx, sy = math.radians(shear[0]), math.radians(shear[1])
    cx, cy = center
    tx, ty = translate
    a = math.cos(rot - sy) / math.cos(sy)
    b = -math.cos(rot - sy) * math.tan(sx) / math.cos(sy) - math.sin(rot)
    c = math.sin(rot - sy) / math.cos(sy)
    d = -math.sin(rot - sy) * math.tan(sx) / math.cos(sy) + math.cos(rot)
    matrix = [d, -b, 0.0, -c, a, 0.0]
    matrix = [x / scale for x in matrix]
    matrix[2] += matrix[0] * (-cx - tx) + matrix[1] * (-cy - ty)
    matrix[5] += matrix[3] * (-cx - tx) + matrix[4] * (-cy - ty)
    matrix[2] += cx
    matrix[5] += cy
    return matrix


def _gen_affine_grid(theta, w, h, ow, oh):
    """torchvision transforms/_functional_tensor.py."""
    d = 0.5
    base_grid = torch.empty(1, oh, ow, 3, dtype=theta.dtype)
    base_grid[..., 0].copy_(torch.linspace(-ow * 0.5 + d, ow * 0.5 + d - 1, steps=ow, dtype=theta.dtype))
    base_grid[..., 1].copy_(torch.linspace(-oh * 0.5 + d, oh * 0.5 + d - 1, steps=oh, dtype=theta.dtype).unsqueeze_(-1))
    base_grid[..., 2].fill_(1)
    rescaled_theta = theta.transpose(1, 2) / torch.tensor([0.5 * w, 0.5 * h], dtype=theta.dtype)
    return base_grid.view(1, oh * ow, 3).bmm(rescaled_theta).view(1, oh, ow, 2)


def affine(img, angle, translate, scale, shear, fill):
    """torchvision functional.affine on a tensor [C, H, W], bilinear, with `fill` (a list)."""
    if isinstance(shear, (int, float)):
        shear = [shear, 0.0]
    matrix = _get_inverse_affine_matrix([0.0, 0.0], angle, [1.0 * t for t in translate], scale, shear)
    theta = torch.tensor(matrix, dtype=img.dtype).reshape(1, 2, 3)
    grid = _gen_affine_grid(theta, w=img.shape[-1], h=img.shape[-2], ow=img.shape[-1], oh=img.shape[-2])
    x = img.unsqueeze(0)
    x = torch.cat((x, torch.ones((1, 1, x.shape[2], x.shape[3]), dtype=x.dtype)), dim=1)
    x = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    mask = x[:, -1:].expand_as(x[:, :-1])
    x = x[:, :-1]
    fill_img = torch.tensor(fill, dtype=x.dtype).view(1, len(fill), 1, 1).expand_as(x)
    return (x * mask + (1.0 - mask) * fill_img).squeeze(0)


def warp(prev, yaw_prev, yaw_curr, t_prev, t_curr, whole_cells=True):
    """update_bev_feature's alignment of one buffered feature (the yaws stand for quaternion_yaw)."""
    de = np.array(t_curr) - np.array(t_prev)
    patch_angle = yaw_curr / np.pi * 180
    rot = patch_angle / 180 * np.pi
    patch_angle_pre = yaw_prev / np.pi * 180
    delta_translation_global = torch.tensor([de[0], de[1]], dtype=torch.float64).unsqueeze(1)
    curr_transform_matrix = torch.tensor([[np.cos(-rot), -np.sin(-rot)], [np.sin(-rot), np.cos(-rot)]], dtype=torch.float64)
    delta = torch.matmul(curr_transform_matrix, delta_translation_global).squeeze()
    delta = (delta // 0.5) if whole_cells else (delta / 0.5)
    delta = delta.round().tolist() if whole_cells else delta.tolist()
    theta = patch_angle - patch_angle_pre
    tran = [-delta[1], -delta[0]]
    return affine(prev, angle=theta, translate=tran, scale=1, shear=0, fill=[0.0])


def temporal(args):
    g = torch.Generator().manual_seed(args.seed)
    prev = torch.randn(3, 4, 200, 200, generator=g, dtype=torch.float64)
    curr = torch.randn(3, 4, 200, 200, generator=g, dtype=torch.float64)
    # (yaw_prev, yaw_curr, origin_prev, origin_curr) per slot; slot 2 is a stream's first frame.
    poses = [
        (0.3, 0.34, (100.0, 50.0), (103.1, 51.4)),
        (-2.0, -2.12, (-40.0, 7.0), (-42.6, 4.9)),
        (1.0, 1.0, (0.0, 0.0), (0.0, 0.0)),
    ]
    first = [False, False, True]
    warped, mutated = [], []
    trans_loss = torch.zeros(1, dtype=torch.float64)
    for i, (yp, yc, tp, tc) in enumerate(poses):
        if first[i]:
            warped.append(torch.zeros_like(prev[i]))
            mutated.append(torch.zeros_like(prev[i]))
            continue
        w = warp(prev[i], yp, yc, tp, tc)
        warped.append(w)
        mutated.append(warp(prev[i], yp, yc, tp, tc, whole_cells=False))
        trans_loss = trans_loss + torch.nn.L1Loss()(w, curr[i])
    trans_loss = trans_loss / len(poses)
    pose_table = torch.tensor([[yp, yc, *tp, *tc] for yp, yc, tp, tc in poses], dtype=torch.float64)
    save(args.out, dict(
        prev=prev, curr=curr, poses=pose_table, first=torch.tensor(first, dtype=torch.float64),
        warped=torch.stack(warped), warped_mutated=torch.stack(mutated), trans_loss=trans_loss,
    ))  # fmt: skip


# --- the target consistency of train_UDA.py -------------------------------------------------


def consistency(args):
    t = load_file(args.input)
    w1, w_edl = float(t["w1"].item()), 1.0
    a = torch.square(t["student_logits"].sigmoid() - t["teacher_logits"].sigmoid()) + w_edl * torch.square(
        t["student_p"] - t["teacher_p"]
    )
    a = a.mean()
    loss_bev = 0.1 * w1 * torch.square(t["student_fused"] - t["teacher_fused"]).mean() + w1 * a
    a_mut = torch.square(t["student_logits"].sigmoid() - t["teacher_logits"].sigmoid()) + 0.5 * torch.square(
        t["student_p"] - t["teacher_p"]
    )
    mutated = 0.1 * w1 * torch.square(t["student_fused"] - t["teacher_fused"]).mean() + w1 * a_mut.mean()
    save(args.out, dict(loss_bev=loss_bev.view(1), loss_bev_mutated=mutated.view(1)))


# --- stream sub-sequences: group_sampler.py _sample_sub_sequence ----------------------------


def sub_sequences(sample_ids, perm, seq_split_num, remove_zero=True):
    idx = list(perm)
    if remove_zero:
        idx.remove(0)
    idx = sorted(idx[: seq_split_num - 1])
    split_idx = [0] + idx + [len(sample_ids)]
    return [sample_ids[split_idx[i] : split_idx[i + 1]] for i in range(len(split_idx) - 1)]


def split(args):
    g = torch.Generator().manual_seed(args.seed)
    cases = []
    for length in [1, 2, 3, 5, 17, 40]:
        for n in [2, 3]:
            for _ in range(4):
                perm = torch.randperm(length, generator=g).tolist()
                ids = list(range(length))
                pieces = sub_sequences(ids, perm, n)
                mutated = sub_sequences(ids, perm, n, remove_zero=False)
                as_ranges = lambda ps: [[p[0], p[-1] + 1] if p else None for p in ps]
                cases.append(dict(len=length, parts=n, permutation=perm, pieces=as_ranges(pieces), mutated=as_ranges(mutated)))
    with open(args.out, "w") as f:
        json.dump(cases, f)


# --- the perspective branch: model/erfnet.py Decoder after CamEncode_2.conc -----------------


class NonBottleneck1d(nn.Module):
    def __init__(self, chann, dropprob, dilated, eps):
        super().__init__()
        self.conv3x1_1 = nn.Conv2d(chann, chann, (3, 1), stride=1, padding=(1, 0), bias=True)
        self.conv1x3_1 = nn.Conv2d(chann, chann, (1, 3), stride=1, padding=(0, 1), bias=True)
        self.bn1 = nn.BatchNorm2d(chann, eps=eps)
        self.conv3x1_2 = nn.Conv2d(chann, chann, (3, 1), stride=1, padding=(1 * dilated, 0), bias=True, dilation=(dilated, 1))
        self.conv1x3_2 = nn.Conv2d(chann, chann, (1, 3), stride=1, padding=(0, 1 * dilated), bias=True, dilation=(1, dilated))
        self.bn2 = nn.BatchNorm2d(chann, eps=eps)
        self.dropout = nn.Dropout2d(dropprob)

    def forward(self, input):
        output = F.relu(self.conv3x1_1(input))
        output = F.relu(self.bn1(self.conv1x3_1(output)))
        output = F.relu(self.conv3x1_2(output))
        output = self.bn2(self.conv1x3_2(output))
        if self.dropout.p != 0:
            output = self.dropout(output)
        return F.relu(output + input)


class UpsamplerBlock(nn.Module):
    def __init__(self, ninput, noutput, eps):
        super().__init__()
        self.conv = nn.ConvTranspose2d(ninput, noutput, 3, stride=2, padding=1, output_padding=1, bias=True)
        self.bn = nn.BatchNorm2d(noutput, eps=eps)

    def forward(self, input):
        return F.relu(self.bn(self.conv(input)))


class Decoder(nn.Module):
    def __init__(self, num_classes, chanel=16, k=1, eps=1e-3):
        super().__init__()
        c1, c2, c3 = chanel, chanel * 2 * k, chanel * 4 * k
        self.layers = nn.ModuleList()
        self.layers.append(UpsamplerBlock(c3, c2, eps))
        self.layers.append(NonBottleneck1d(c2, 0, 1, eps))
        self.layers.append(NonBottleneck1d(c2, 0, 1, eps))
        self.layers.append(UpsamplerBlock(c2, c1, eps))
        self.layers.append(NonBottleneck1d(c1, 0, 1, eps))
        self.layers.append(NonBottleneck1d(c1, 0, 1, eps))
        self.output_conv = nn.ConvTranspose2d(c1, num_classes, 2, stride=2, padding=0, output_padding=0, bias=True)

    def forward(self, input):
        output = input
        for layer in self.layers:
            output = layer(output)
        return self.output_conv(output)


class PvBranch(nn.Module):
    """CamEncode_2's `conc` (1x1, C -> 128) and `decoder_pv = Decoder(6, k=2)`."""

    def __init__(self, context, eps=1e-3):
        super().__init__()
        self.conc = nn.Conv2d(context, 128, kernel_size=1, padding=0)
        self.decoder = Decoder(6, k=2, eps=eps)

    def forward(self, pv_fea):
        return self.decoder(self.conc(pv_fea))


def erfnet(args):
    torch.manual_seed(args.seed)
    g = torch.Generator().manual_seed(args.seed)
    model = PvBranch(64).double()
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    model.eval()
    mutated = PvBranch(64, eps=1e-5).double()
    mutated.load_state_dict(model.state_dict())
    mutated.eval()
    context = torch.randn(3, 64, 16, 44, generator=g, dtype=torch.float64)
    with torch.no_grad():
        logits, logits_mutated = model(context), mutated(context)
    weights = {f"pvhead.{k}": v for k, v in model.state_dict().items() if not k.endswith("num_batches_tracked")}
    save(args.out, dict(context=context, logits=logits, logits_mutated=logits_mutated, **weights))


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, fn in [("depth-loss", depth_loss), ("dice", dice), ("temporal", temporal), ("split", split), ("erfnet", erfnet), ("views", views)]:
        p = sub.add_parser(name)
        p.add_argument("out")
        p.add_argument("--seed", type=int, default=0)
        p.set_defaults(fn=fn)
    p = sub.add_parser("lidar")
    p.add_argument("dataroot")
    p.add_argument("request")
    p.add_argument("out")
    p.set_defaults(fn=lidar)
    p = sub.add_parser("consistency")
    p.add_argument("input")
    p.add_argument("out")
    p.set_defaults(fn=consistency)
    args = parser.parse_args()
    args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
