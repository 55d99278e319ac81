"""Phone captures (issue 26): one image-reading rule (EXIF orientation applied everywhere),
cameras and poses turned with the pixels, quarter-turned queries localized."""

from __future__ import annotations

import csv
import io
import shutil

import cv2
import numpy as np
import pytest
from PIL import Image, ImageOps
from typer.testing import CliRunner

from sfmap_format import Camera, Datum, open_map, validate
from sfmap_tools.build import build
from sfmap_tools.cli.app import app
from sfmap_tools.common.imageio import decode_image_bytes, exif_orientation, read_image
from sfmap_tools.common.orientation import display_pixels, turned_camera, turned_points
from sfmap_tools.describe.descriptor_sets import describe_map
from sfmap_tools.localize import Localizer, LocalizerConfig
from sfmap_tools.synth import SynthConfig, generate

from .phone_helpers import phone_copy, tagged_jpeg

runner = CliRunner()
#: Tests sharing this module's fixtures run on one pytest-xdist worker (built once).
pytestmark = pytest.mark.xdist_group("phone-capture")
DATUM = Datum(origin_lat_deg=30.5, origin_lon_deg=114.3, origin_height_m=20.0)


@pytest.mark.parametrize("orientation", range(1, 9))
def test_every_orientation_is_shown_as_pillow_shows_it(tmp_path, orientation):
    pixels = np.random.default_rng(orientation).integers(0, 255, (24, 40, 3), np.uint8)
    data = tagged_jpeg(pixels, orientation, quality=100)
    path = tmp_path / "photo.jpg"
    path.write_bytes(data)
    shown = np.asarray(ImageOps.exif_transpose(Image.open(io.BytesIO(data))))
    stored = np.asarray(Image.open(io.BytesIO(data)))
    assert np.array_equal(display_pixels(stored, orientation), shown)
    for flags in (cv2.IMREAD_UNCHANGED, cv2.IMREAD_COLOR, cv2.IMREAD_GRAYSCALE):
        image, reason = read_image(path, flags)
        assert reason == "" and image.shape[:2] == shown.shape[:2], flags
        assert decode_image_bytes(data, flags).shape[:2] == shown.shape[:2]
    assert exif_orientation(path) == orientation


@pytest.mark.parametrize("model,params", [
    ("PINHOLE", (300.0, 310.0, 150.2, 99.7)),
    ("SIMPLE_RADIAL", (300.0, 150.2, 99.7, -0.05)),
    ("OPENCV", (300.0, 310.0, 150.2, 99.7, -0.1, 0.02, 0.003, -0.002)),
    ("FULL_OPENCV", (300.0, 310.0, 150.2, 99.7, -0.1, 0.02, 0.003, -0.002, 0.01, 0.0, 0.0,
                     0.001)),
    ("FOV", (300.0, 310.0, 150.2, 99.7, 0.3)),
    ("OPENCV_FISHEYE", (300.0, 310.0, 150.2, 99.7, 0.05, -0.01, 0.002, 0.0)),
    ("SIMPLE_RADIAL_FISHEYE", (300.0, 150.2, 99.7, 0.05)),
    ("RADIAL_FISHEYE", (300.0, 150.2, 99.7, 0.05, -0.01)),
    ("THIN_PRISM_FISHEYE", (300.0, 310.0, 150.2, 99.7, 0.05, -0.01, 0.003, -0.002, 0.001,
                            0.0, 0.002, -0.001)),
])
@pytest.mark.parametrize("turns", [1, 2, 3])
def test_a_turned_camera_projects_where_the_turned_pixels_are(model, params, turns):
    camera = Camera(camera_id="c", model=model, width=300, height=200, params=params)
    rng = np.random.default_rng(turns)
    points = np.column_stack([rng.uniform(-2, 2, 200), rng.uniform(-1.5, 1.5, 200),
                              rng.uniform(3, 9, 200)])
    pixels, ok = camera.project(points)
    assert ok.all()
    # the same pixels after the image is turned clockwise ``turns`` times
    expected = pixels.copy()
    width, height = camera.width, camera.height
    for _ in range(turns):
        expected = np.column_stack([(height - 1) - expected[:, 1], expected[:, 0]])
        width, height = height, width
    turned = turned_camera(camera, turns)
    assert (turned.width, turned.height) == (width, height)
    projected, ok = turned.project(turned_points(points, turns))
    assert ok.all() and np.allclose(projected, expected, atol=1e-6)


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """A synthetic two-session street; session A also as a phone copy (photos stored turned,
    tagged EXIF 6, camera / poses / depth of the stored pixels); both built."""
    root = tmp_path_factory.mktemp("phone")
    generate(root / "scene", SynthConfig(length_m=60, sessions=2, width=256, height=192,
                                         rate_hz=2.0, seed=4, overlap_shift=0.3,
                                         gnss_outlier_rate=0.0))
    upright = root / "scene" / "session-a"
    shutil.copy(upright / "groundtruth.txt", upright / "poses.txt")
    phone = phone_copy(upright, root / "phone-a", orientation=6)
    maps = {}
    for name, source in (("upright", upright), ("phone", phone)):
        summary = build(source, root / f"{name}-built.sfmap.h5", datum=DATUM)
        describe_map(root / f"{name}-built.sfmap.h5", root / f"{name}.sfmap.h5", dim=64)
        maps[name] = (root / f"{name}.sfmap.h5", summary)
    return root, maps


def test_a_phone_copy_builds_the_same_map_as_its_upright_original(capture):
    _, maps = capture
    (upright_path, upright), (phone_path, phone) = maps["upright"], maps["phone"]
    assert phone.frames_written == upright.frames_written > 0
    assert phone.frames_with_depth == upright.frames_with_depth == upright.frames_written
    assert any("turned with them" in w and "by 90 degrees" in w for w in phone.warnings)
    assert validate(phone_path).valid
    with open_map(upright_path) as a, open_map(phone_path) as b:
        (camera_a,), (camera_b,) = ([m.cameras[str(c)] for c in set(m.frames.camera_id)]
                                    for m in (a, b))
        assert (camera_b.width, camera_b.height) == (camera_a.width, camera_a.height)
        assert np.allclose(camera_b.params, camera_a.params)
        assert np.allclose(a.frames.t_world_cam, b.frames.t_world_cam, atol=1e-6)
        assert np.allclose(np.abs(np.sum(a.frames.q_world_cam * b.frames.q_world_cam, 1)), 1,
                           atol=1e-6)
        for i in (0, len(a) // 2, len(a) - 1):
            assert np.abs(a.image(i).astype(float) - b.image(i).astype(float)).mean() < 3
            assert np.allclose(a.depth(i).metres, b.depth(i).metres, equal_nan=True)


def test_build_refuses_a_mirrored_photo_by_name(tmp_path, capture):
    root, _ = capture
    source = shutil.copytree(root / "phone-a", tmp_path / "mirrored")
    first = sorted((source / "images").iterdir())[0]
    stored = np.asarray(Image.open(first))
    first.write_bytes(tagged_jpeg(stored, 5))  # transpose: a mirror, not a turn
    summary = build(source, tmp_path / "m.sfmap.h5", datum=DATUM)
    (reason,) = summary.dropped
    assert "EXIF orientation 5 mirrors the photo" in reason
    assert summary.frames_written == maps_frames(capture) - 1


def maps_frames(capture) -> int:
    return capture[1]["upright"][1].frames_written


def _session_b(root):
    """Session B's frames and their true pose rows."""
    folder = root / "scene" / "session-b"
    names = [line.split()[1] for line in (folder / "images.txt").read_text().splitlines()]
    truth = np.loadtxt(folder / "groundtruth.txt")
    return [(folder / name, row) for name, row in zip(names, truth)]


def test_both_maps_localize_alike_and_turned_queries_too(capture):
    """Queries of session B against the upright and the phone map (the same frames, images
    re-encoded once more) localize alike; the same queries turned a quarter (as a phone held
    the other way shows them) give the same fix, with the camera rolled by 90 degrees,
    instead of bad_image."""
    root, maps = capture
    config = LocalizerConfig(retrieval="single", fgo_window=1)
    session = _session_b(root)
    queries = [(cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB), int(row[0] * 1e9))
               for path, row in session]
    found = {}
    for name in ("upright", "phone"):
        with Localizer.from_map(maps[name][0], config) as localizer:
            found[name] = [localizer.localize(image, stamp) for image, stamp in queries]
    ok = {name: [k for k, r in enumerate(results) if r.status == "ok"]
          for name, results in found.items()}
    assert len(ok["upright"]) >= 4 and abs(len(ok["phone"]) - len(ok["upright"])) <= 2, ok
    both = sorted(set(ok["upright"]) & set(ok["phone"]))
    assert len(both) >= 3
    # as close to the truth against either map (errors 0.02-0.32 m at 256 x 192)
    errors = {name: np.array([np.linalg.norm(found[name][k].T_world_cam[:3, 3]
                                             - session[k][1][1:4]) for k in both])
              for name in found}
    assert all(e.max() < 0.5 for e in errors.values()), errors
    assert abs(np.median(errors["phone"]) - np.median(errors["upright"])) < 0.1, errors
    failed = [found["upright"][k] for k in range(len(queries)) if k not in ok["upright"]]
    assert all(r.detail.startswith("fewer than 15 PnP inliers") and "matches" in r.detail
               for r in failed if r.status == "too_few_matches")
    with Localizer.from_map(maps["phone"][0], config) as localizer:
        for k in ok["phone"]:
            image, stamp = queries[k]
            turned = np.ascontiguousarray(np.rot90(image, k=-1))  # shown turned clockwise
            result = localizer.localize(turned, stamp, orientation=6)
            assert result.status == "ok", result.detail
            assert "turned 90 degrees" in result.detail
            expected = found["phone"][k].T_world_cam
            assert np.allclose(result.T_world_cam[:3, 3], expected[:3, 3], atol=1e-6)
            # the turned camera's x axis is the upright camera's minus y (rolled 90 degrees)
            assert np.allclose(result.T_world_cam[:3, 0], -expected[:3, 1], atol=1e-6)
            assert np.allclose(result.T_world_cam[:3, 2], expected[:3, 2], atol=1e-6)


def test_the_cli_localizes_tagged_portrait_queries(capture, tmp_path):
    """Portrait query files (sensor pixels tagged EXIF 6, shown turned) against a landscape
    map: read as displayed, turned back by their tag, localized."""
    root, maps = capture
    folder = tmp_path / "queries"
    folder.mkdir()
    lines = []
    for path, row in _session_b(root):
        upright = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
        (folder / path.name).write_bytes(tagged_jpeg(upright, 6))
        lines.append(f"{row[0]:.6f} {path.name}")
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    out = tmp_path / "results.csv"
    result = runner.invoke(app, ["localize", str(maps["upright"][0]), "--images", str(folder), "-o",
                                 str(out), "--retrieval", "single", "--fgo", "1"])
    assert result.exit_code == 0, result.output
    with out.open() as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == len(lines)
    assert all("turned 90 degrees" in r["detail"] for r in rows)
    assert sum(r["status"] == "ok" for r in rows) >= 3, [r["status"] for r in rows]


def test_images_are_read_through_the_one_rule_only():
    """No module decodes an image file or image bytes itself: they go through
    sfmap_tools.common.imageio, which applies the EXIF orientation (depth images, read
    unchanged, and the synthetic scene's own textures are the exceptions)."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "sfmap_tools"
    decoding = re.compile(r"cv2\.im(read|decode)\(")
    found = [f"{path.relative_to(root)}:{n}" for path in root.rglob("*.py")
             if path.name != "imageio.py" and "synth" not in path.parts
             for n, line in enumerate(path.read_text().splitlines(), 1)
             if decoding.search(line) and "IMREAD_UNCHANGED" not in line]
    assert found == []
