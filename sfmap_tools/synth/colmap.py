"""A synthetic session as a COLMAP sparse model (tests, fuzz seeds, densify benchmarks).

The model has the session's camera, its ground-truth poses and, per image, ``points`` 3-D
points lifted from the exact rendered depth at random pixels with depth (one observation
each), much like the sparse points an SfM run leaves: a few per cent of the depth grid.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["write_colmap_model"]


def _tum_rows(path: Path) -> list[list[float]]:
    return [[float(v) for v in line.split()] for line in path.read_text().splitlines()
            if line.strip() and not line.startswith("#")]


def write_colmap_model(session: Path, out: Path, *, points: int = 150, binary: bool = False,
                       seed: int = 0) -> Path:
    """Write ``out/sparse`` (text or binary) and ``out/images`` (hard links) for the synthetic
    session folder ``session``; returns ``out``."""
    rng = np.random.default_rng(seed)
    camera = json.loads((session / "camera.json").read_text())
    unit = json.loads((session / "sfmap-import.json").read_text())["depth"]["unit_m"]
    fx, fy, cx, cy = camera["params"][:4]
    model = out / "sparse"
    model.mkdir(parents=True)
    shutil.copytree(session / "images", out / "images", copy_function=os.link)
    images, world_points = [], []
    for k, (row, name) in enumerate(zip(_tum_rows(session / "groundtruth.txt"),
                                        sorted((session / "images").iterdir()))):
        R_wc = Rotation.from_quat(row[4:8]).as_matrix()
        R_cw, t_cw = R_wc.T, -R_wc.T @ np.array(row[1:4])
        q = Rotation.from_matrix(R_cw).as_quat()  # x y z w
        depth = cv2.imread(str(session / "depth" / f"{name.stem}.png"), cv2.IMREAD_UNCHANGED)
        v, u = np.nonzero(depth)
        pick = rng.choice(len(u), min(points, len(u)), replace=False)
        u, v = u[pick], v[pick]
        z = depth[v, u] * unit
        xyz_cam = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=1)
        xyz = (xyz_cam - t_cw) @ R_cw  # R_cw^T (x - t)
        ids = len(world_points) + 1 + np.arange(len(xyz))
        world_points.extend((int(i), p, k + 1, j) for j, (i, p) in enumerate(zip(ids, xyz)))
        images.append((k + 1, [q[3], *q[:3]], t_cw, name.name,
                       [(float(a + 0.5), float(b + 0.5), int(i)) for a, b, i in zip(u, v, ids)]))
    w, h = camera["width"], camera["height"]
    if binary:
        _write_binary(model, (w, h, fx, fy, cx, cy), images, world_points)
    else:
        (model / "cameras.txt").write_text(f"1 PINHOLE {w} {h} {fx} {fy} {cx + 0.5} {cy + 0.5}\n")
        (model / "images.txt").write_text("".join(
            f"{i} {' '.join(map(str, q))} {' '.join(map(str, t))} 1 {name}\n"
            + " ".join(f"{x} {y} {p}" for x, y, p in obs) + "\n"
            for i, q, t, name, obs in images))
        (model / "points3D.txt").write_text("".join(
            f"{i} {p[0]} {p[1]} {p[2]} 128 128 128 0.5 {img} {j}\n"
            for i, p, img, j in world_points))
    return out


def _write_binary(model: Path, camera: tuple, images: list, world_points: list) -> None:
    w, h, fx, fy, cx, cy = camera
    with open(model / "cameras.bin", "wb") as f:
        f.write(struct.pack("<QiiQQ4d", 1, 1, 1, w, h, fx, fy, cx + 0.5, cy + 0.5))
    with open(model / "images.bin", "wb") as f:
        f.write(struct.pack("<Q", len(images)))
        for i, q, t, name, obs in images:
            f.write(struct.pack("<i7di", i, *q, *t, 1) + name.encode() + b"\0")
            f.write(struct.pack("<Q", len(obs)))
            f.write(b"".join(struct.pack("<ddq", *o) for o in obs))
    with open(model / "points3D.bin", "wb") as f:
        f.write(struct.pack("<Q", len(world_points)))
        for i, p, img, j in world_points:
            f.write(struct.pack("<Q3d3BdQii", i, *p, 128, 128, 128, 0.5, 1, img, j))
