"""Write a small geo-referenced map with the Python API, then read it back.

    python examples/format_tour.py OUT_DIR

The map is a 200 m drive north-east of a datum in Munich: 40 frames 5 m apart, each with a
textured JPEG, a 1/8 depth grid of a flat road seen from 1.5 m, and a random 64-D descriptor.
It shows the calls a converter needs: cameras, a session, MapWriter.add_frame, open_map.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from sfmap_format import (
    Camera,
    Datum,
    DescriptorSetInfo,
    Frame,
    MapWriter,
    ModelCard,
    ProvenanceEntry,
    Session,
    open_map,
)
from sfmap_format.codecs import depth_to_counts, encode_depth_png, encode_jpeg
from sfmap_format.geodesy import enu2geodetic
from sfmap_format.pose import matrix_to_quat_wxyz
from sfmap_format.writer import now_utc


def road_depth(camera: Camera, height_m: float = 1.5) -> np.ndarray:
    """z-depth of a flat road plane seen by a level camera ``height_m`` above it."""
    v = np.arange(camera.height)[:, None] * np.ones((1, camera.width))
    (_, fy), (_, cy) = camera.focal, camera.principal_point
    with np.errstate(divide="ignore"):
        depth = np.where(v > cy, height_m * fy / (v - cy), np.inf)  # sky is invalid
    return depth


def main(out_dir: Path) -> Path:
    camera = Camera.pinhole("front", 512, 384, 400.0, 400.0, 255.5, 191.5)
    grid = camera.scaled("front-depth", 64, 48)
    datum = Datum(origin_lat_deg=48.137154, origin_lon_deg=11.576124, origin_height_m=519.0)
    session = Session(session_id="drive", name="demo drive", sensor="front camera",
                      time_system="GPS", source="examples/format_tour.py")
    heading = np.radians(45.0)  # driving north-east
    forward = np.array([np.sin(heading), np.cos(heading), 0.0])
    right = np.array([np.cos(heading), -np.sin(heading), 0.0])
    rotation = np.column_stack([right, [0.0, 0.0, -1.0], forward])  # camera x, y, z in ENU
    card = ModelCard(name="demo-random", version="1", dim=64,
                     description="random vectors, for the tour only")
    rng = np.random.default_rng(7)
    depth_png = encode_depth_png(depth_to_counts(road_depth(grid)))
    path = out_dir / "demo.sfmap.h5"
    with MapWriter(path, datum=datum, cameras=[camera, grid], sessions=[session],
                   overwrite=True) as writer:
        writer.add_descriptor_set(DescriptorSetInfo(name="demo", card=card))
        for i in range(40):
            texture = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
            image = np.kron(texture, np.ones((8, 8, 1), np.uint8))
            descriptor = rng.normal(size=64)
            writer.add_frame(
                Frame(frame_id=f"drive-{i:07d}", session_id="drive", camera_id="front",
                      timestamp_ns=1_400_000_000 * 10**9 + i * 500_000_000, time_system="GPS",
                      t_world_cam=forward * 5.0 * i + [0.0, 0.0, 1.5],
                      q_world_cam=matrix_to_quat_wxyz(rotation), image_quality=60,
                      scores={"freshness": 1.0, "uncertainty": 0.3},
                      depth_camera_id="front-depth", depth_unit_m=0.01),
                image=encode_jpeg(image, 60), depth=depth_png,
                descriptors={"demo": descriptor / np.linalg.norm(descriptor)})
        writer.add_provenance(ProvenanceEntry(operation="import", time_utc=now_utc(),
                                              tool="examples/format_tour.py", tool_version="1"))
    with open_map(path) as sfmap:
        last = sfmap.frame(len(sfmap) - 1)
        lat, lon, h = enu2geodetic(last.t_world_cam, *sfmap.datum.origin)
        depth = sfmap.depth(last.frame_id)
        print(f"{path}: {len(sfmap)} frames; last frame at {float(lat):.6f}, {float(lon):.6f}, "
              f"{float(h):.1f} m; depth valid {depth.valid.mean():.0%}")
    return path


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "out/quickstart"))
