#!/usr/bin/env python3
"""BEV labels of every sample as the NRSeg release makes them, for comparison with pgcm's
`--raster release`.

Ported from the release (`lynn-yu/NRSeg`, `data/Stream_nus_seg.py`: `get_static`,
`get_divider`) and the LSS function it calls (`nv-tlabs/lift-splat-shoot`, `src/tools.py`:
`get_local_map`, `get_rot`; `gen_dx_bx` as both define it), run with the nuscenes devkit's own
`NuScenes` and `NuScenesMap` on the dataset:

  center   = (x, y, cos yaw, sin yaw) of the LIDAR_TOP key frame's ego pose
  polygons = records of road_segment, lane, ped_crossing, walkway, stop_line, carpark_area
             intersecting the box center +- 50 m (get_records_in_patch 'intersect'), exteriors only
  lines    = every road_divider and lane_divider record of the map
  vertices -> (v - center) @ get_rot(yaw).T, np.round((v - bx + dx / 2) / dx), x and y swapped
  drawing  = cv2.fillPoly(img, [pts], 1) per polygon (road_segment and lane into one image),
             cv2.polylines(img, [pts], False, 1, thickness=2) per divider

Writes `<out>/<sample_token>.npy` (uint8 [6, H, W]: drivable, ped_crossing, walkway, stop_line,
carpark, divider) and `<out>/samples.json` (the tokens in table order). `--mutate holes` cuts
the polygons' holes out as the devkit does (a wrong port the comparison must notice).
"""

import argparse
import json
import os

import cv2
import numpy as np
import torch
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.nuscenes import NuScenes
from pyquaternion import Quaternion

POLYGON_CLASSES = [["road_segment", "lane"], ["ped_crossing"], ["walkway"], ["stop_line"], ["carpark_area"]]
LINE_NAMES = ["road_divider", "lane_divider"]


def gen_dx_bx(xbound, ybound, zbound):
    dx = torch.Tensor([row[2] for row in [xbound, ybound, zbound]])
    bx = torch.Tensor([row[0] + row[2] / 2.0 for row in [xbound, ybound, zbound]])
    nx = torch.LongTensor([int((row[1] - row[0]) / row[2]) for row in [xbound, ybound, zbound]])
    return dx, bx, nx


def get_rot(h):
    return torch.Tensor([[np.cos(h), np.sin(h)], [-np.sin(h), np.cos(h)]])


def get_local_map(nmap, center, stretch, layer_names, line_names, holes=False):
    box_coords = (center[0] - stretch, center[1] - stretch, center[0] + stretch, center[1] + stretch)
    polys = {}
    records_in_patch = nmap.get_records_in_patch(box_coords, layer_names=layer_names, mode="intersect")
    cut = {}
    for layer_name in layer_names:
        polys[layer_name], cut[layer_name] = [], []
        for token in records_in_patch[layer_name]:
            poly_record = nmap.get(layer_name, token)
            polygon_tokens = poly_record["polygon_tokens"] if layer_name == "drivable_area" else [poly_record["polygon_token"]]
            for polygon_token in polygon_tokens:
                polygon = nmap.extract_polygon(polygon_token)
                polys[layer_name].append(np.array(polygon.exterior.xy).T)
                if holes:
                    cut[layer_name].extend(np.array(i.xy).T for i in polygon.interiors)
    for layer_name in line_names:
        polys[layer_name] = []
        for record in getattr(nmap, layer_name):
            line = nmap.extract_line(record["line_token"])
            if line.is_empty:
                continue
            xs, ys = line.xy
            polys[layer_name].append(np.array([xs, ys]).T)
    rot = get_rot(np.arctan2(center[3], center[2])).T
    for group in (polys, cut):
        for layer_name in group:
            for rowi in range(len(group[layer_name])):
                group[layer_name][rowi] -= center[:2]
                group[layer_name][rowi] = np.dot(group[layer_name][rowi], rot)
    return polys, cut


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataroot", required=True)
    ap.add_argument("--version", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--mutate", choices=["holes"])
    args = ap.parse_args()

    grid_conf = {"xbound": [-50.0, 50.0, 0.5], "ybound": [-50.0, 50.0, 0.5], "zbound": [-10.0, 10.0, 20.0]}
    dx, bx, nx = gen_dx_bx(grid_conf["xbound"], grid_conf["ybound"], grid_conf["zbound"])
    dx, bx, nx = dx.numpy(), bx.numpy(), nx.numpy()
    nusc = NuScenes(version=args.version, dataroot=args.dataroot, verbose=False)
    maps, tokens = {}, []
    os.makedirs(args.out, exist_ok=True)
    to_pixels = lambda la: np.round((la - bx[:2] + dx[:2] / 2.0) / dx[:2]).astype(np.int32)[:, [1, 0]]
    for rec in nusc.sample:
        scene = nusc.get("scene", rec["scene_token"])
        location = nusc.get("log", scene["log_token"])["location"]
        if location not in maps:
            maps[location] = NuScenesMap(dataroot=args.dataroot, map_name=location)
        egopose = nusc.get("ego_pose", nusc.get("sample_data", rec["data"]["LIDAR_TOP"])["ego_pose_token"])
        rot = Quaternion(egopose["rotation"]).rotation_matrix
        rot = np.arctan2(rot[1, 0], rot[0, 0])
        center = np.array([egopose["translation"][0], egopose["translation"][1], np.cos(rot), np.sin(rot)])
        names = [n for group in POLYGON_CLASSES for n in group]
        lmap, cut = get_local_map(maps[location], center, 50.0, names, LINE_NAMES, holes=args.mutate == "holes")
        channels = []
        for group in POLYGON_CLASSES:  # get_static
            img = np.zeros((nx[0], nx[1]))
            for name in group:
                for la in lmap[name]:
                    cv2.fillPoly(img, [to_pixels(la)], 1.0)
                for la in cut[name]:
                    cv2.fillPoly(img, [to_pixels(la)], 0.0)
            channels.append(img)
        img = np.zeros((nx[0], nx[1]))  # get_divider
        for name in LINE_NAMES:
            for la in lmap[name]:
                cv2.polylines(img, [to_pixels(la)], isClosed=False, color=1.0, thickness=2)
        channels.append(img)
        np.save(os.path.join(args.out, f"{rec['token']}.npy"), np.stack(channels).astype(np.uint8))
        tokens.append(rec["token"])
    with open(os.path.join(args.out, "samples.json"), "w") as f:
        json.dump(tokens, f)


if __name__ == "__main__":
    main()
