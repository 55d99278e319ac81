"""Round trips of the real capture samples (issue 28): Record3D, Stray Scanner, ORB-SLAM and
Metashape output -> sfmap -> kapture (read by kapture's own reader) -> sfmap gives the same
poses (1e-6 m, 1e-6 rad), the same intrinsics, the stored image bytes in the export and the
same depth grids (to the centimetre unit)."""

from __future__ import annotations

import numpy as np
import pytest

from sfmap_format import Datum, open_map
from sfmap_tools.build import build
from sfmap_tools.exporters import export_kapture

from . import fuzz_sources

kapture_csv = pytest.importorskip("kapture.io.csv", reason="the check reads with kapture's "
                                                           "own reader (pip install -e '.[dev]')")


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    return fuzz_sources._phone_and_slam_seeds(tmp_path_factory.mktemp("samples"))


@pytest.mark.parametrize("name", ["record3d", "stray", "orbslam", "metashape"])
def test_a_real_sample_goes_to_kapture_and_back_unchanged(samples, tmp_path, name):
    if name not in samples:
        pytest.skip(f"the {name} sample is absent from ../shared/data/formats")
    seed = samples[name]
    first = tmp_path / "first.sfmap.h5"
    build(seed.folder, first, datum=Datum.local(), format=name,
          importer_options=fuzz_sources.options_for(seed, seed.folder))
    out = tmp_path / "kapture"
    report = export_kapture(first, out)
    dataset = kapture_csv.kapture_from_dir(str(out))  # kapture's reader takes it
    assert len(list(dataset.records_camera.key_pairs())) == report.images
    again = tmp_path / "again.sfmap.h5"
    build(out, again, datum=Datum.local(), format="kapture")
    with open_map(first) as a, open_map(again) as b:
        assert len(a) == len(b) >= 3
        for i in range(len(a)):
            j = int(np.flatnonzero(b.frames.timestamp_ns == a.frames.timestamp_ns[i])[0])
            Ta, Tb = a.frames.T_world_cam[i], b.frames.T_world_cam[j]
            assert np.abs(Ta[:3, 3] - Tb[:3, 3]).max() < 1e-6
            angle = np.arccos(np.clip((np.trace(Ta[:3, :3].T @ Tb[:3, :3]) - 1) / 2, -1, 1))
            assert angle < 1e-6
            camera_a = a.cameras[str(a.frames.camera_id[i])]
            camera_b = b.cameras[str(b.frames.camera_id[j])]
            assert camera_a.model == camera_b.model
            assert np.allclose(camera_a.params, camera_b.params, rtol=0, atol=1e-9)
            stored = f"{a.frames.frame_id[i]}.jpg"
            assert (out / "sensors" / "records_data" / stored).read_bytes() == a.image_bytes(i)
            if a.frames.has_depth[i]:
                depth_a, depth_b = a.depth(i).metres, b.depth(j).metres
                assert np.array_equal(np.isnan(depth_a), np.isnan(depth_b))
                assert np.nanmax(np.abs(depth_a - depth_b)) <= a.depth(i).unit_m + 1e-6
