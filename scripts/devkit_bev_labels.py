#!/usr/bin/env python3
"""BEV labels of every sample as nuscenes-devkit makes them, for comparison with pgcm's.

For each sample this opens the dataset with the devkit's own `NuScenes` and `NuScenesMap`,
takes the LSS / BEVFusion patch around the ego pose of the sample's LIDAR_TOP key frame
(`patch_box = (x, y, 100, 100)` for the default grid, `patch_angle` = the ego yaw in degrees,
canvas 200 x 200) and calls `NuScenesMapExplorer.get_map_mask` (python-sdk/nuscenes/
map_expansion/map_api.py) for the layers of the six classes. Each mask is transposed as the LSS
label code does (rows = ego x, columns = ego y) and the layers of a class are OR-ed:

  drivable     road_segment + lane (NRSeg)   or drivable_area (--drivable drivable_area)
  ped_crossing ped_crossing
  walkway      walkway
  stop_line    stop_line
  carpark      carpark_area
  divider      road_divider + lane_divider

Writes `<out>/<sample_token>.npy` (uint8 [6, H, W], 0/1, class order as above) and
`<out>/samples.json` (the tokens in table order).

The devkit draws a divider that leaves and re-enters the patch by iterating the clipped
MultiLineString, which shapely 2 no longer allows; the only change made here is to hand the
devkit's own `mask_for_lines` one part at a time, which is what it did under shapely 1.
"""

import argparse
import json
import math
import os

import numpy as np
from nuscenes.map_expansion.map_api import NuScenesMap, NuScenesMapExplorer
from nuscenes.nuscenes import NuScenes
from pyquaternion import Quaternion
from shapely.geometry import MultiLineString

CLASSES = ["drivable", "ped_crossing", "walkway", "stop_line", "carpark", "divider"]

_mask_for_lines = NuScenesMapExplorer.mask_for_lines


def _mask_for_lines_parts(lines, mask):
    if isinstance(lines, MultiLineString):
        for part in lines.geoms:
            mask = _mask_for_lines(part, mask)
        return mask
    return _mask_for_lines(lines, mask)


NuScenesMapExplorer.mask_for_lines = staticmethod(_mask_for_lines_parts)


def yaw_degrees(rotation):
    """The heading of the ego's x axis, as the devkit's `quaternion_yaw`, in degrees."""
    q = Quaternion(rotation)
    v = np.dot(q.rotation_matrix, np.array([1.0, 0.0, 0.0]))
    return math.atan2(v[1], v[0]) / math.pi * 180.0


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataroot", required=True)
    ap.add_argument("--version", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--range", type=float, default=50.0, help="half-width of the patch, metres")
    ap.add_argument("--resolution", type=float, default=0.5, help="metres per cell")
    ap.add_argument("--drivable", choices=["road_segment_lane", "drivable_area"], default="road_segment_lane")
    args = ap.parse_args()

    layers = {
        "drivable": ["road_segment", "lane"] if args.drivable == "road_segment_lane" else ["drivable_area"],
        "ped_crossing": ["ped_crossing"],
        "walkway": ["walkway"],
        "stop_line": ["stop_line"],
        "carpark": ["carpark_area"],
        "divider": ["road_divider", "lane_divider"],
    }
    names = [n for c in CLASSES for n in layers[c]]
    size = int(round(2 * args.range / args.resolution))

    nusc = NuScenes(version=args.version, dataroot=args.dataroot, verbose=False)
    maps = {}
    os.makedirs(args.out, exist_ok=True)
    tokens = []
    for sample in nusc.sample:
        scene = nusc.get("scene", sample["scene_token"])
        location = nusc.get("log", scene["log_token"])["location"]
        if location not in maps:
            maps[location] = NuScenesMap(dataroot=args.dataroot, map_name=location)
        lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        ego = nusc.get("ego_pose", lidar["ego_pose_token"])
        patch = (ego["translation"][0], ego["translation"][1], 2 * args.range, 2 * args.range)
        masks = maps[location].get_map_mask(patch, yaw_degrees(ego["rotation"]), names, (size, size))
        masks = masks.transpose(0, 2, 1)
        by_layer = dict(zip(names, masks))
        out = np.stack([np.any([by_layer[n] for n in layers[c]], axis=0) for c in CLASSES]).astype(np.uint8)
        np.save(os.path.join(args.out, f"{sample['token']}.npy"), out)
        tokens.append(sample["token"])
    with open(os.path.join(args.out, "samples.json"), "w") as f:
        json.dump(tokens, f)


if __name__ == "__main__":
    main()
