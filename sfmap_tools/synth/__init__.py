"""``sfmap synth``: mapping output of a synthetic street, for tests, the demo and benchmarks.

One procedural street (:mod:`.scene`) is driven by several sessions along overlapping stretches
of the road, each at another time: its own lane offset, sun, exposure and a share of moved
parked cars. For each session the generator writes the generic import layout
(``spec/import-layout.md``): JPEG images, exact z-depth as 16-bit PNG, the *odometry* as the
poses (camera-to-world in the first camera's frame, with drift), noisy GNSS fixes with a few
outliers, and the ground-truth poses in ENU of the scene's datum (``groundtruth.txt``, TUM
format) for evaluation. Output is deterministic for a seed (and texture folder).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from sfmap_format import Camera, Datum, TargetExistsError
from sfmap_format.geodesy import enu2geodetic
from sfmap_format.pose import pose_parts

from .render import Lighting, render
from .scene import Quads, Road, cars_at, make_buildings, make_road
from .textures import make_atlas

__all__ = ["SynthConfig", "SynthSession", "generate"]

DEPTH_UNIT_M = 0.002
CAMERA_HEIGHT_M = 1.6
SESSION_EPOCH_NS = 1_780_300_800 * 10**9  # 2026-06-01 08:00 UTC


@dataclass(frozen=True)
class SynthConfig:
    """What to generate. Session k starts ``overlap_shift * length_m * k`` along the road."""

    length_m: float = 1000.0
    sessions: int = 2
    rate_hz: float = 5.0
    speed_mps: float = 8.0
    width: int = 512
    height: int = 384
    seed: int = 0
    overlap_shift: float = 0.35
    textures: str | None = None
    cars_per_km: float = 60.0
    moved_cars: float = 0.3
    gnss_sigma_h_m: float = 1.5
    gnss_sigma_v_m: float = 3.0
    gnss_outlier_rate: float = 0.03
    odometry_drift: float = 0.01
    datum: tuple[float, float, float] = (30.5283, 114.3556, 30.0)

    @property
    def camera(self) -> Camera:
        f = 0.7 * self.width
        return Camera.pinhole("cam0", self.width, self.height, f, f, (self.width - 1) / 2,
                              (self.height - 1) / 2)


@dataclass
class SynthSession:
    session_id: str
    start_s: float
    lane_offset_m: float
    lighting: Lighting
    time_start_ns: int
    frames: int = 0
    folder: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


def _camera_poses(road: Road, s: NDArray[np.float64], lane: float,
                  rng: np.random.Generator) -> NDArray[np.float64]:
    """Camera-to-ENU poses looking along the road, at ``lane`` metres left of the centre."""
    xy, heading = road.at(s)
    # "same" smoothing by slicing the full convolution, which also holds for fewer than 5 frames
    heading = heading + np.convolve(rng.normal(0, 0.01, len(s)), np.ones(5) / 5)[2:2 + len(s)]
    left = np.column_stack([-np.sin(heading), np.cos(heading)])
    wobble = 0.3 * np.sin(s / 37.0 + rng.uniform(0, 6.3))
    position = np.column_stack([xy + (lane + wobble)[:, None] * left,
                                np.full(len(s), CAMERA_HEIGHT_M)])
    forward = np.column_stack([np.cos(heading), np.sin(heading), np.zeros(len(s))])
    right = np.column_stack([np.sin(heading), -np.cos(heading), np.zeros(len(s))])
    down = np.tile([0.0, 0.0, -1.0], (len(s), 1))
    T = np.tile(np.eye(4), (len(s), 1, 1))
    T[:, :3, :3] = np.stack([right, down, forward], axis=2)
    T[:, :3, 3] = position
    return T


def _odometry(truth: NDArray[np.float64], drift: float,
              rng: np.random.Generator) -> NDArray[np.float64]:
    """Dead-reckoned poses from noisy relative motions, starting at identity (local frame).

    Translation noise is ``drift`` x step length per axis; rotation noise 0.02 deg per step
    plus a slowly wandering yaw bias, so the error grows with distance as VIO drift does.
    """
    rel = np.linalg.inv(truth[:-1]) @ truth[1:]
    step = np.linalg.norm(rel[:, :3, 3], axis=1)
    bias = np.cumsum(rng.normal(0, np.radians(0.002), len(rel)))
    noise = Rotation.from_rotvec(rng.normal(0, np.radians(0.02), (len(rel), 3))
                                 + np.column_stack([np.zeros((len(rel), 1)), bias,
                                                    np.zeros((len(rel), 1))]))
    rel[:, :3, :3] = noise.as_matrix() @ rel[:, :3, :3]
    rel[:, :3, 3] += rng.normal(0, 1, (len(rel), 3)) * (drift * step)[:, None]
    out = np.empty_like(truth)
    out[0] = np.eye(4)
    for i, motion in enumerate(rel):
        out[i + 1] = out[i] @ motion
    return out


def _tum_lines(times_ns: NDArray[np.int64], T: NDArray[np.float64]) -> str:
    t, q = pose_parts(T)
    return "".join(f"{ns / 1e9:.6f} {x[0]:.6f} {x[1]:.6f} {x[2]:.6f} {w[1]:.9f} {w[2]:.9f} "
                   f"{w[3]:.9f} {w[0]:.9f}\n" for ns, x, w in zip(times_ns, t, q))


def _write_gnss(path: Path, times_ns: NDArray[np.int64], truth: NDArray[np.float64],
                config: SynthConfig, rng: np.random.Generator) -> int:
    """Noisy fixes of the camera centre at every frame; returns the number of outliers."""
    n = len(times_ns)
    enu = truth[:, :3, 3] + rng.normal(0, 1, (n, 3)) * [config.gnss_sigma_h_m / np.sqrt(2),
                                                         config.gnss_sigma_h_m / np.sqrt(2),
                                                         config.gnss_sigma_v_m]
    outlier = rng.random(n) < config.gnss_outlier_rate
    direction = rng.normal(0, 1, (n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    enu[outlier] += direction[outlier] * rng.uniform(10, 30, (outlier.sum(), 1))
    lat, lon, h = enu2geodetic(enu, *config.datum)
    with open(path, "w", encoding="ascii") as out:
        out.write("time_s,lat_deg,lon_deg,height_m,sigma_h_m,sigma_v_m\n")
        out.writelines(f"{row[0] / 1e9:.6f},{row[1]:.9f},{row[2]:.9f},{row[3]:.3f},"
                      f"{config.gnss_sigma_h_m},{config.gnss_sigma_v_m}\n"
                      for row in zip(times_ns, lat, lon, h))
    return int(outlier.sum())


def _sessions(config: SynthConfig, rng: np.random.Generator) -> list[SynthSession]:
    out = []
    for k in range(config.sessions):
        azimuth, elevation = rng.uniform(0, 2 * np.pi), rng.uniform(0.3, 1.1)
        sun = (np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
               np.sin(elevation))
        lighting = Lighting(sun=tuple(float(v) for v in sun), ambient=float(rng.uniform(0.35, 0.6)),
                            gain=float(rng.uniform(0.8, 1.15)), gamma=float(rng.uniform(0.85, 1.2)),
                            tint=tuple(float(v) for v in rng.uniform(0.9, 1.1, 3)))
        out.append(SynthSession(
            session_id=f"session-{chr(ord('a') + k)}",
            start_s=5.0 + k * config.overlap_shift * config.length_m,
            lane_offset_m=-1.8 - 0.8 * (k % 2), lighting=lighting,
            time_start_ns=SESSION_EPOCH_NS + k * (3 * 86400 + 5 * 3600) * 10**9))
    return out


def _cars(road: Road, config: SynthConfig, texture: int, sessions: int,
          rng: np.random.Generator) -> list[Quads]:
    """Parked cars per session: most stay put, ``moved_cars`` of them differ per session."""
    count = max(int(config.cars_per_km * road.length / 1000), 1)
    s = rng.uniform(10, road.length - 10, count)
    side = rng.choice([-1.0, 1.0], count)
    offset = rng.uniform(0, 64, (count, 2))
    out = []
    for _ in range(sessions):
        moved = rng.random(count) < config.moved_cars
        s_k = np.where(moved, rng.uniform(10, road.length - 10, count), s)
        out.append(cars_at(road, s_k, side, texture, offset))
    return out


def _write_manifest(folder: Path, session: SynthSession, config: SynthConfig) -> None:
    manifest = {
        "layout": "sfmap-import/1",
        "session": {"id": session.session_id, "name": f"synthetic {session.session_id}",
                    "sensor": f"synthetic camera {config.width}x{config.height}",
                    "time_system": "UTC"},
        "camera": "camera.json",
        "images": "images",
        "poses": {"file": "poses.txt", "format": "tum", "convention": "camera_to_world"},
        "depth": {"folder": "depth", "encoding": "png16", "unit_m": DEPTH_UNIT_M},
        "gnss": "gnss.csv",
    }
    (folder / "sfmap-import.json").write_text(json.dumps(manifest, indent=2) + "\n")
    (folder / "camera.json").write_text(json.dumps(config.camera.to_dict(), indent=2) + "\n")


def generate(out_dir: str | os.PathLike[str], config: SynthConfig = SynthConfig(),
             overwrite: bool = False,
             progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Write every session of ``config`` under ``out_dir``; returns the scene description
    (also written as ``scene.json``).

    The scene is written into a temporary sibling folder that is renamed into place at the
    end, so an interrupted run leaves no half-written scene (and an old one intact).
    """
    target = Path(out_dir)
    if target.exists() and not overwrite:
        raise TargetExistsError("output folder exists; pass overwrite to replace it",
                                path=str(target))
    if not target.parent.is_dir():
        raise FileNotFoundError(f"{target.parent}: parent folder does not exist")
    out = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=target.parent))
    try:
        description = _generate(out, config, progress)
        for session in description["sessions"]:
            session["folder"] = str(target / session["session_id"])
        (out / "scene.json").write_text(json.dumps(description, indent=2) + "\n")
        if target.exists():
            old = target.with_name(f".{target.name}.old-{os.getpid()}")
            target.rename(old)
            out.rename(target)
            shutil.rmtree(old)
        else:
            out.rename(target)
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)
        raise
    return description


def _generate(out: Path, config: SynthConfig,
              progress: Callable[[int, int], None] | None) -> dict[str, Any]:
    rng = np.random.default_rng(config.seed)
    road = make_road(config.length_m * (1 + config.overlap_shift * (config.sessions - 1)) + 20,
                     rng)
    atlas = make_atlas(24, rng, Path(config.textures) if config.textures else None)
    buildings = make_buildings(road, atlas.facades, rng)
    cars = _cars(road, config, atlas.car, config.sessions, rng)
    sessions = _sessions(config, rng)
    camera = config.camera
    step = config.speed_mps / config.rate_hz
    counts = [int(config.length_m / step) + 1 for _ in sessions]
    total, done = sum(counts), 0
    for k, (session, count) in enumerate(zip(sessions, counts)):
        session_rng = np.random.default_rng([config.seed, k + 1])
        folder = out / session.session_id
        (folder / "images").mkdir(parents=True, exist_ok=True)
        (folder / "depth").mkdir(exist_ok=True)
        s = session.start_s + step * np.arange(count)
        truth = _camera_poses(road, s, session.lane_offset_m, session_rng)
        times = session.time_start_ns + np.rint(np.arange(count) / config.rate_hz * 1e9
                                                ).astype(np.int64)
        scene = Quads.concat([buildings, cars[k]])
        listing = []
        for i, T in enumerate(truth):
            image, depth = render(camera, T, scene, atlas, session.lighting, session_rng)
            name = f"{i:06d}"
            cv2.imwrite(str(folder / "images" / f"{name}.jpg"),
                        cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])
            counts_png = np.where((depth > 0) & (depth < 65535 * DEPTH_UNIT_M),
                                  np.rint(depth / DEPTH_UNIT_M), 0).astype(np.uint16)
            cv2.imwrite(str(folder / "depth" / f"{name}.png"), counts_png)
            listing.append(f"{times[i] / 1e9:.6f} images/{name}.jpg\n")
            done += 1
            if progress is not None:
                progress(done, total)
        (folder / "images.txt").write_text("".join(listing))
        odometry = _odometry(truth, config.odometry_drift, session_rng)
        (folder / "poses.txt").write_text(_tum_lines(times, odometry))
        (folder / "groundtruth.txt").write_text(_tum_lines(times, truth))
        outliers = _write_gnss(folder / "gnss.csv", times, truth, config, session_rng)
        _write_manifest(folder, session, config)
        session.frames, session.folder = count, str(folder)
        session.extra = {"gnss_outliers": outliers, "route_start_m": float(s[0]),
                         "route_end_m": float(s[-1])}
    description = {
        "generator": "sfmap synth", "config": asdict(config),
        "datum": Datum(origin_lat_deg=config.datum[0], origin_lon_deg=config.datum[1],
                       origin_height_m=config.datum[2]).to_dict(),
        "road_length_m": road.length, "buildings": len(buildings),
        "sessions": [{**asdict(s), "lighting": asdict(s.lighting)} for s in sessions],
    }
    return description
