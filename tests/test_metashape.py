"""Agisoft Metashape ``cameras.xml`` (issue 28): the real 94-camera rig export imports with its
camera-to-chunk transforms (every camera looks at the subject the rig surrounds), its
calibrations in sfmap's pixel convention (projection equal to Metashape's own camera model), its
photos' EXIF orientation applied, and the never-aligned export refused with its reason."""

from __future__ import annotations

from pathlib import Path
from xml.etree import ElementTree

import numpy as np
import pytest

from sfmap_format import Datum, open_map
from sfmap_tools.build import build
from sfmap_tools.importers import SourceError, detect_format
from sfmap_tools.importers.metashape import sfmap_camera

from .conftest import SHARED_DATA
from .phone_helpers import tagged_jpeg

SAMPLES = SHARED_DATA / "formats" / "metashape_xml"
RIG = SAMPLES / "aligned_camera_rig" / "cameras.xml"
UNALIGNED = SAMPLES / "unaligned_stereo_with_references" / "cameras.xml"
needs_samples = pytest.mark.skipif(not RIG.is_file(), reason=f"{SAMPLES}: the real samples are "
                                   "absent")


def _metashape_pixel(values: dict[str, float], width: int, height: int,
                     point: np.ndarray) -> np.ndarray:
    """Metashape's frame camera model as its manual writes it (appendix "Camera models")."""
    x, y = point[0] / point[2], point[1] / point[2]
    r2 = x * x + y * y
    radial = 1 + values["k1"] * r2 + values["k2"] * r2**2 + values["k3"] * r2**3
    xd = x * radial + values["p1"] * (r2 + 2 * x * x) + 2 * values["p2"] * x * y
    yd = y * radial + values["p2"] * (r2 + 2 * y * y) + 2 * values["p1"] * x * y
    u = width * 0.5 + values["cx"] + xd * (values["f"] + values["b1"]) + yd * values["b2"]
    v = height * 0.5 + values["cy"] + yd * values["f"]
    return np.array([u, v]) - 0.5  # Metashape's top-left pixel centre is (0.5, 0.5)


def test_the_calibration_projects_as_metashape_does():
    values = {"f": 1278.27, "cx": -10.21, "cy": 12.57, "b1": 0.8, "b2": 0.0, "k1": -0.1776,
              "k2": 0.1568, "k3": -0.0806, "p1": 3.97e-4, "p2": -8.5e-5}
    sensor = ElementTree.fromstring(
        '<sensor id="0" label="train_L" type="frame"><calibration type="frame">'
        '<resolution width="1384" height="1032"/>'
        + "".join(f"<{k}>{v}</{k}>" for k, v in values.items()) + "</calibration></sensor>")
    camera, skew = sfmap_camera(sensor, "train_L")
    assert camera.model == "FULL_OPENCV" and skew == 0.0
    for point in ([0.3, -0.2, 1.0], [-0.25, 0.3, 2.0], [0.0, 0.0, 1.0]):
        pixels, ok = camera.project(np.array([point]))
        assert ok[0]
        np.testing.assert_allclose(pixels[0], _metashape_pixel(values, 1384, 1032,
                                                               np.array(point)), atol=1e-9)
    spherical = ElementTree.fromstring('<sensor id="1" type="spherical"/>')
    with pytest.raises(SourceError, match="spherical sensors have no model"):
        sfmap_camera(spherical, "s")


def _photos_for(xml: Path, out: Path, labels: list[str]) -> None:
    """Photos 1/16 of the rig's 5184x3456, stored as the cameras were (landscape, tagged
    with the camera's EXIF orientation), for the cameras ``labels``."""
    orientation = {c.get("label"): int(c.findtext("orientation") or 1)
                   for c in ElementTree.parse(xml).getroot().iter("camera")}
    out.mkdir(parents=True, exist_ok=True)
    (out / "cameras.xml").write_bytes(xml.read_bytes())
    rng = np.random.default_rng(2)
    for label in labels:
        pixels = rng.integers(0, 255, (216, 324, 3), np.uint8)
        (out / f"{label}.jpg").write_bytes(tagged_jpeg(pixels, orientation[label]))


@needs_samples
def test_the_rig_imports_looking_at_its_subject(tmp_path):
    labels = [f"{k:03d}" for k in range(1, 95, 8)]  # 12 of the 94 cameras
    _photos_for(RIG, tmp_path / "rig", labels)
    assert detect_format(tmp_path / "rig") == "metashape"
    summary = build(tmp_path / "rig", tmp_path / "m.sfmap.h5", datum=Datum.local())
    assert (summary.frames_read, summary.frames_written) == (94, 12)
    assert summary.dropped == {"photo not found (by label, under the source)": 82}
    skews = [w for w in summary.warnings if "skew b2" in w]
    assert skews and "px at the top and bottom edges" in skews[0]
    assert any("turned" in w for w in summary.warnings)  # EXIF 6 and 8 photos
    with open_map(tmp_path / "m.sfmap.h5") as sfmap:
        assert not sfmap.datum.is_metric
        T = sfmap.frames.T_world_cam
        upright = [k for k, name in enumerate(sfmap.frames.frame_id) if name == "001"]
        camera = sfmap.cameras[str(sfmap.frames.camera_id[upright[0]])] if upright else None
    # where the sample's README finds the 94 optical axes meet
    towards = np.array([0.84, 0.01, -4.49]) - T[:, :3, 3]
    towards /= np.linalg.norm(towards, axis=1, keepdims=True)
    assert np.median(np.sum(T[:, :3, 2] * towards, axis=1)) > 0.97
    # camera 001 (EXIF orientation 6) is kept as displayed, portrait: its camera turned with
    # it, f and f + b1 swap places, both scaled by 1/16
    assert camera is not None and (camera.width, camera.height) == (216, 324)
    assert camera.params[:2] == pytest.approx((8397.08 / 16,
                                               (8397.08 + 0.2562) / 16), rel=1e-6)


@needs_samples
def test_the_never_aligned_export_is_refused_with_its_reason(tmp_path):
    source = tmp_path / "unaligned"
    source.mkdir()
    (source / "cameras.xml").write_bytes(UNALIGNED.read_bytes())
    with pytest.raises(SourceError, match=r"no aligned camera with a photo \(120 dropped, e.g. "
                                          r"not aligned \(no transform\)\)"):
        build(source, tmp_path / "u.sfmap.h5", datum=Datum.local())
