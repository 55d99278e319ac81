"""A small synthetic street grid for the tiling tests: frames along east-west and
north-south streets, each looking along its street at a wall 15 m ahead."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sfmap_format import Camera, Datum, DescriptorSetInfo, Frame, MapWriter, ModelCard, Session
from sfmap_format.codecs import depth_to_counts, encode_depth_png, encode_jpeg
from sfmap_format.pose import pose_parts

ORIGIN = (48.137, 11.575, 520.0)
IMAGE = Camera.pinhole("cam", 128, 96, 80, 80, 64, 48)
GRID = Camera.pinhole("g", 64, 48, 40, 40, 32, 24)


def street_points(spacing_m: float = 2.0, extent_m: float = 240.0, streets_every_m: float = 60.0
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Camera centres ``(N, 2)`` and headings (0 = looking east, 1 = north) of a street grid."""
    along = np.arange(0.0, extent_m, spacing_m)
    lines = np.arange(0.0, extent_m, streets_every_m) + 7.0
    east = [np.stack([along, np.full_like(along, y)], 1) for y in lines]
    north = [np.stack([np.full_like(along, x), along], 1) for x in lines]
    points = np.concatenate(east + north)
    headings = np.concatenate([np.zeros(len(along) * len(lines)),
                               np.ones(len(along) * len(lines))]).astype(int)
    return points, headings


def write_street_map(path: Path, points: np.ndarray, headings: np.ndarray, *,
                     session: str = "s0", prefix: str = "f", t0: int = 10**18,
                     origin: tuple[float, float, float] | None = ORIGIN, seed: int = 0,
                     without_depth: frozenset[int] = frozenset()) -> Path:
    """Write the frames at ``points`` (``origin`` None: a local metric datum)."""
    rng = np.random.default_rng(seed)
    card = ModelCard(name="desc", version="1", dim=8)
    looks = {0: [[0, 0, 1], [-1, 0, 0], [0, -1, 0]],   # camera z east, x south, y down
             1: [[1, 0, 0], [0, 0, 1], [0, -1, 0]]}    # camera z north, x east, y down
    datum = Datum.local("metric") if origin is None else Datum(
        origin_lat_deg=origin[0], origin_lon_deg=origin[1], origin_height_m=origin[2])
    with MapWriter(path, datum=datum,
                   cameras=[IMAGE, GRID], sessions=[Session(session_id=session)]) as writer:
        writer.add_descriptor_set(DescriptorSetInfo(name="desc", card=card))
        for i, ((x, y), h) in enumerate(zip(points.tolist(), headings.tolist())):
            T = np.eye(4)
            T[:3, :3] = looks[h]
            T[:3, 3] = [x, y, 1.5]
            t, q = pose_parts(T)
            row = rng.normal(size=8)
            writer.add_frame(
                Frame(frame_id=f"{prefix}{i:05d}", session_id=session, camera_id="cam",
                      timestamp_ns=t0 + i * 10**8, t_world_cam=t, q_world_cam=q,
                      depth_camera_id=None if i in without_depth else "g",
                      depth_unit_m=None if i in without_depth else 0.01),
                image=encode_jpeg(rng.integers(0, 255, (96, 128, 3), dtype=np.uint8)),
                depth=None if i in without_depth
                else encode_depth_png(depth_to_counts(np.full((48, 64), 15.0))),
                descriptors={"desc": row / np.linalg.norm(row)})
    return path
