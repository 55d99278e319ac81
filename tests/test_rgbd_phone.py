"""Phone RGB-D captures (issue 28): Record3D's EXR + JPG export and Stray Scanner's folder build
metric maps whose poses and LiDAR depth agree between frames (the pose conventions are right),
with ARKit's gravity as the map's up; the EXR reader decodes what the apps write and refuses the
rest by name."""

from __future__ import annotations

import json
import shutil
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from sfmap_format import Datum, open_map
from sfmap_tools.build import build
from sfmap_tools.cli.app import app
from sfmap_tools.common.exr import ExrError, read_exr_channel
from sfmap_tools.importers import detect_format

from .conftest import SHARED_DATA

PHONE = SHARED_DATA / "formats" / "rgbd_phone_capture"
RECORD3D = PHONE / "record3d_exr_rgbd" / "EXR_RGBD"
STRAY = PHONE / "stray_scanner" / "demo2_dataset"


def _rle(data: bytes) -> bytes:
    """OpenEXR's run-length code: a run of n + 1 equal bytes is (n, byte); n literal bytes
    are (-n, bytes)."""
    out, i = bytearray(), 0
    while i < len(data):
        run = 1
        while i + run < len(data) and data[i + run] == data[i] and run < 128:
            run += 1
        if run >= 3:
            out += struct.pack("<b", run - 1) + data[i:i + 1]
            i += run
            continue
        start = i
        while i < len(data) and i - start < 127 and not (
                i + 2 < len(data) and data[i] == data[i + 1] == data[i + 2]):
            i += 1
        out += struct.pack("<b", -(i - start)) + data[start:i]
    return bytes(out)


def _exr(depth: np.ndarray, compression: int, pixel_type: int = 2) -> bytes:
    """A one-channel scan-line EXR file (what the apps write: channel R, FLOAT, ZIP)."""
    height, width = depth.shape
    dtype = {1: "<f2", 2: "<f4"}[pixel_type]

    def attribute(name: str, kind: str, value: bytes) -> bytes:
        return name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(value)) \
            + value

    channels = b"R\0" + struct.pack("<iBxxxii", pixel_type, 0, 1, 1) + b"\0"
    window = struct.pack("<iiii", 0, 0, width - 1, height - 1)
    header = struct.pack("<ii", 20000630, 2) + attribute("channels", "chlist", channels) \
        + attribute("compression", "compression", bytes([compression])) \
        + attribute("dataWindow", "box2i", window) \
        + attribute("displayWindow", "box2i", window) \
        + attribute("lineOrder", "lineOrder", b"\0") + b"\0"
    lines = 16 if compression == 3 else 1
    chunks = []
    for first in range(0, height, lines):
        raw = np.ascontiguousarray(depth[first:first + lines].astype(dtype)).tobytes()
        if compression in (1, 2, 3):  # split even / odd bytes, then the byte-delta predictor
            split = np.frombuffer(raw[0::2] + raw[1::2], np.uint8).astype(np.int64)
            deltas = split.copy()
            deltas[1:] = (split[1:] - split[:-1] + 128) & 0xFF
            packed = deltas.astype(np.uint8).tobytes()
            raw = _rle(packed) if compression == 1 else zlib.compress(packed)
        chunks.append(struct.pack("<ii", first, len(raw)) + raw)
    offsets, position = [], len(header) + 8 * len(chunks)
    for chunk in chunks:
        offsets.append(position)
        position += len(chunk)
    return header + struct.pack(f"<{len(offsets)}Q", *offsets) + b"".join(chunks)


@pytest.mark.parametrize(("compression", "pixel_type"),
                         [(0, 2), (1, 2), (1, 1), (2, 2), (3, 2), (3, 1)])
def test_exr_reader_decodes_what_it_was_given(tmp_path, compression, pixel_type):
    depth = np.random.default_rng(1).uniform(0.1, 5.0, (37, 21)).astype(np.float32)
    depth[5:9] = 2.5  # runs, which RLE codes as runs
    path = tmp_path / "d.exr"
    path.write_bytes(_exr(depth, compression, pixel_type))
    expected = depth.astype("<f2").astype(np.float32) if pixel_type == 1 else depth
    np.testing.assert_array_equal(read_exr_channel(path), expected)


def test_exr_reader_refuses_what_it_cannot_read_by_name(tmp_path):
    depth = np.ones((4, 4), np.float32)
    good = _exr(depth, 0)
    piz = bytearray(good)
    piz[piz.index(b"compression\0compression\0") + 28] = 4
    corrupt = bytearray(_exr(depth, 3))
    corrupt[-6:-2] = b"\xff\xff\xff\xff"
    for name, data, message in [("text.exr", b"not an exr", "not an OpenEXR file"),
                                ("piz.exr", bytes(piz), "PIZ compression is not read"),
                                ("cut.exr", good[:len(good) - 20], "past the (end of the )?file"),
                                ("zip.exr", bytes(corrupt), "ZIP chunk")]:
        (tmp_path / name).write_bytes(data)
        with pytest.raises(ExrError, match=message):
            read_exr_channel(tmp_path / name)


def _depth_disagreement(path: Path, a: int, b: int, other_axes: bool = False) -> float:
    """Median |z| difference (m) between frame b's depth and frame a's depth moved into b;
    ``other_axes`` reads the poses with the other camera axes (OpenGL for OpenCV and back)."""
    flip = np.diag([1.0, -1.0, -1.0, 1.0]) if other_axes else np.eye(4)
    with open_map(path) as sfmap:
        frames = sfmap.frames
        grids = [sfmap.depth(i) for i in (a, b)]
        T_a, T_b = frames.T_world_cam[a] @ flip, frames.T_world_cam[b] @ flip
    grid_a, grid_b = grids
    v, u = np.nonzero(grid_a.valid)
    rays = grid_a.camera.normalised_rays(np.stack([u, v], 1).astype(float))
    z = grid_a.metres[v, u]
    points = np.column_stack([rays * z[:, None], z])
    moved = (points @ T_a[:3, :3].T + T_a[:3, 3] - T_b[:3, 3]) @ T_b[:3, :3]
    pixels, ok = grid_b.camera.project(moved)
    pixels = np.round(pixels[ok]).astype(int)
    inside = (pixels[:, 0] >= 0) & (pixels[:, 0] < grid_b.camera.width) & \
        (pixels[:, 1] >= 0) & (pixels[:, 1] < grid_b.camera.height)
    seen = grid_b.metres[pixels[inside, 1], pixels[inside, 0]]
    expected = moved[ok][inside, 2]
    keep = np.isfinite(seen)
    assert keep.sum() > 500
    return float(np.median(np.abs(seen[keep] - expected[keep])))


@pytest.mark.skipif(not RECORD3D.is_dir(), reason=f"{RECORD3D}: the real sample is absent")
def test_record3d_export_builds_a_metric_map_whose_depth_agrees(tmp_path):
    assert detect_format(RECORD3D) == "record3d"
    summary = build(RECORD3D, tmp_path / "r.sfmap.h5", datum=Datum.local())
    # 345 poses, the 29 frames whose colour image the sample keeps
    assert (summary.frames_read, summary.frames_written, summary.frames_with_depth) == \
        (345, 29, 29)
    assert summary.dropped == {"no colour image in rgb/ (<frame>.jpg)": 316}
    assert summary.up["up"] == [0.0, 1.0, 0.0] and "ARKit" in summary.up["source"]
    with open_map(tmp_path / "r.sfmap.h5") as sfmap:
        assert sfmap.datum.is_metric
        camera = sfmap.cameras["cam0"]
        assert (camera.width, camera.height) == (1440, 1920)
        assert camera.params == pytest.approx((1404.303, 1404.303, 724.646, 963.784), abs=1e-3)
        # frame 12 at 60 fps, its own time from frameTimestamps
        assert abs(int(sfmap.frames.timestamp_ns[1]) - 200_000_000) < 1_000_000
        T = sfmap.frames.T_world_cam
        # an upright phone: the cameras' minus-y axes (OpenCV) point along ARKit's +Y
        assert np.median(-T[:, 1, 1]) > 0.8
    # frames 0 -> 12 and 61 -> 73: 2.0 and 2.4 mm with OpenGL axes per the sample's README,
    # 9.9 and 5.2 mm if the axes were read as OpenCV's (2.1 and 4.4 mm through the grids)
    with open_map(tmp_path / "r.sfmap.h5") as sfmap:
        names = {int(n): k for k, n in enumerate(sfmap.frames.frame_id)}
    for a, b in ((0, 12), (61, 73)):
        right = _depth_disagreement(tmp_path / "r.sfmap.h5", names[a], names[b])
        assert right < 0.005
        assert right < 0.8 * _depth_disagreement(tmp_path / "r.sfmap.h5", names[a], names[b],
                                                 other_axes=True)


def _stray_with_video(out: Path, frames: int) -> Path:
    """The real Stray sample (poses, depth, confidence) with the rgb.mp4 it lacks: ``frames``
    generated frames of the video's 1920x1440 size, scaled down to 480x360 (same aspect)."""
    shutil.copytree(STRAY, out)
    writer = cv2.VideoWriter(str(out / "rgb.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 60,
                             (480, 360))
    rng = np.random.default_rng(0)
    texture = rng.integers(0, 255, (360, 480, 3), np.uint8)
    for k in range(frames):
        writer.write(np.roll(texture, 3 * k, axis=1))
    writer.release()
    return out


@pytest.mark.skipif(not STRAY.is_dir(), reason=f"{STRAY}: the real sample is absent")
def test_stray_scanner_folder_builds_from_its_video_with_confident_depth(tmp_path):
    source = _stray_with_video(tmp_path / "stray", 65)
    assert detect_format(source) == "stray"
    summary = build(source, tmp_path / "s.sfmap.zip", datum=Datum.local())
    assert summary.frames_written == 65
    assert summary.dropped == {"rgb.mp4 has 65 frames, none for this row": 942 - 65}
    # depth files exist for frames 0, 32 and 64 only
    assert summary.frames_with_depth == 3
    assert summary.without_depth == {"source has no depth": 62}
    with open_map(tmp_path / "s.sfmap.zip") as sfmap:
        camera = sfmap.cameras["cam0"]
        assert (camera.width, camera.height) == (480, 360)
        assert camera.params == pytest.approx((338.004, 338.004, 240.137, 180.345), abs=1e-3)
        assert sfmap.datum.is_metric
        assert sfmap.frames.frame_id[64] == "000064"
        assert sfmap.frames.timestamp_ns[0] == 258528_330141458  # 258528.330141458 s, exactly
        image = sfmap.image(5)
        assert image.shape[:2] == (360, 480)
        assert sfmap.frame(5).image_quality == 60  # re-encoded at the map's quality
    # the README: 13 mm with OpenCV axes against 47 mm with OpenGL's for 0 -> 32 at full
    # resolution; 26 and 29 mm through the 60x45 grids
    for a, b in ((0, 32), (32, 64)):
        right = _depth_disagreement(tmp_path / "s.sfmap.zip", a, b)
        assert right < 0.04
        assert right < 0.8 * _depth_disagreement(tmp_path / "s.sfmap.zip", a, b,
                                                 other_axes=True)


@pytest.mark.skipif(not STRAY.is_dir(), reason=f"{STRAY}: the real sample is absent")
def test_stray_min_confidence_removes_the_uncertain_cells(tmp_path):
    source = _stray_with_video(tmp_path / "stray", 1)
    fractions = {}
    for level in (0, 1, 2):
        out = tmp_path / f"c{level}.sfmap.h5"
        result = CliRunner().invoke(app, ["build", str(source), "-o", str(out), "--local",
                                          "--min-confidence", str(level)])
        assert result.exit_code == 0, result.output
        with open_map(out) as sfmap:
            fractions[level] = float(sfmap.depth(0).valid.mean())
    assert fractions[0] > fractions[1] > fractions[2] > 0.2


def test_stray_without_colour_frames_says_so(tmp_path):
    source = tmp_path / "stray"
    source.mkdir()
    (source / "odometry.csv").write_text("timestamp, frame, x, y, z, qx, qy, qz, qw\n"
                                         "1.0, 000000, 0, 0, 0, 0, 0, 0, 1\n")
    (source / "camera_matrix.csv").write_text("500, 0, 320\n0, 500, 240\n0, 0, 1\n")
    with pytest.raises(Exception, match="no colour frames"):
        build(source, tmp_path / "s.sfmap.h5", datum=Datum.local())
    (source / "rgb.mp4").write_bytes(b"not a video")
    with pytest.raises(Exception, match="no colour frames"):
        build(source, tmp_path / "s.sfmap.h5", datum=Datum.local())
    (source / "metadata.json").write_text(json.dumps({"poses": [], "dw": 1}))
    assert detect_format(source) == "stray"  # no rgb/ folder: not a Record3D export
