"""Meshroom / AliceVision ``cameras.sfm`` (issue 28): the real capture imports with its
camera-to-world rotations (the cameras converge on the sculpture they circle), its intrinsic
in sfmap's pixel convention, and every view it could not use counted by reason."""

from __future__ import annotations

import numpy as np
import pytest

from sfmap_format import Datum, open_map
from sfmap_tools.build import build
from sfmap_tools.importers import detect_format
from sfmap_tools.importers.meshroom import sfmap_camera

from .conftest import SHARED_DATA

SAMPLE = SHARED_DATA / "formats" / "meshroom_sfm" / "reconstruction"


@pytest.mark.skipif(not SAMPLE.is_dir(), reason=f"{SAMPLE}: the real sample is absent")
def test_the_real_capture_imports_looking_at_its_sculpture(tmp_path):
    assert detect_format(SAMPLE) == "meshroom"
    summary = build(SAMPLE, tmp_path / "m.sfmap.h5", datum=Datum.local())
    # 160 views: 25 not reconstructed, 110 of the posed ones without their image here
    assert (summary.frames_read, summary.frames_written) == (160, 25)
    assert summary.dropped == {"not reconstructed (no pose)": 25,
                               "image not found (by file name, under the source)": 110}
    with open_map(tmp_path / "m.sfmap.h5") as sfmap:
        camera = sfmap.cameras[str(sfmap.frames.camera_id[0])]
        assert camera.model == "FULL_OPENCV" and camera.params[2:4] == (959.5, 539.5)
        T = sfmap.frames.T_world_cam
        target = np.array([-0.45, 0.06, 2.17])  # where the sample's README finds them meet
        towards = target - T[:, :3, 3]
        towards /= np.linalg.norm(towards, axis=1, keepdims=True)
        assert np.median(np.sum(T[:, :3, 2] * towards, axis=1)) > 0.95
        assert not sfmap.datum.is_metric


def test_principal_points_are_absolute_before_version_1_2_and_offsets_after():
    intrinsic = {"intrinsicId": "1", "width": "640", "height": "480", "type": "pinhole",
                 "pxFocalLength": "500", "principalPoint": ["330", "250"]}
    old = sfmap_camera(intrinsic, (1, 0, 0), "a")
    assert old.params[2:] == (329.5, 249.5)
    offset = sfmap_camera({**intrinsic, "principalPoint": ["10", "-5"]}, (1, 2, 0), "b")
    assert offset.params[2:] == (329.5, 234.5)
    refused = {**intrinsic, "type": "equidistant_r3"}
    with pytest.raises(Exception, match="not one sfmap stores"):
        sfmap_camera(refused, (1, 0, 0), "c")
