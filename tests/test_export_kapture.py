"""``sfmap export --to kapture`` (issue 28): kapture's own reader reads the export, and a
real kapture capture goes kapture -> sfmap -> kapture with the same poses (1e-9), the same
intrinsics (exactly), times, and the map's image bytes."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from sfmap_format import Datum, open_map
from sfmap_tools.build import build
from sfmap_tools.cli.app import app
from sfmap_tools.exporters import export_kapture

from .conftest import SHARED_DATA
from .tiling_helpers import write_street_map

kapture_csv = pytest.importorskip("kapture.io.csv", reason="the check reads with kapture's "
                                                           "own reader (pip install -e '.[dev]')")
MAUPERTUIS = SHARED_DATA / "kapture_samples" / "maupertuis" / "kapture"
runner = CliRunner()


def _lines(path):
    return [line for line in path.read_text().splitlines() if not line.startswith("#")]


@pytest.mark.skipif(not MAUPERTUIS.is_dir(), reason=f"{MAUPERTUIS}: the real sample is absent")
def test_a_real_capture_goes_through_sfmap_and_back_unchanged(tmp_path):
    imported = tmp_path / "m.sfmap.h5"
    build(MAUPERTUIS, imported, datum=Datum.local())
    out = tmp_path / "kapture"
    report = export_kapture(imported, out)
    assert report.images == 4
    original = kapture_csv.kapture_from_dir(str(MAUPERTUIS))
    exported = kapture_csv.kapture_from_dir(str(out))
    assert exported.sensors["cam_00001"].camera_params == \
        original.sensors["cam_00001"].camera_params  # exactly
    for stamp, poses in original.trajectories.items():
        for device, pose in poses.items():
            again = exported.trajectories[stamp][device]
            assert np.abs(np.array(again.t_raw) - np.array(pose.t_raw)).max() < 1e-9
            # the sample's quaternions have 6 digits: compared as the unit quaternions
            # they stand for (what the importer makes of them)
            q0 = np.array(pose.r_raw) / np.linalg.norm(pose.r_raw)
            q1 = np.array(again.r_raw)
            assert np.abs(q1 * np.sign(q1[0]) - q0 * np.sign(q0[0])).max() < 1e-9
    with open_map(imported) as sfmap:
        stored = {f"{fid}.jpg": sfmap.image_bytes(i)
                  for i, fid in enumerate(sfmap.frames.frame_id)}
    for stamp, records in original.records_camera.items():
        for device, name in records.items():
            assert exported.records_camera[stamp][device] == name
            # the map's bytes, as stored (build re-encoded the source's, dropping its EXIF)
            assert (out / "sensors" / "records_data" / name).read_bytes() == stored[name]
    # and once more through sfmap: the same map
    again = tmp_path / "again.sfmap.h5"
    build(out, again, datum=Datum.local())
    with open_map(imported) as a, open_map(again) as b:
        assert a.cameras["cam_00001"] == b.cameras["cam_00001"]
        assert np.abs(a.frames.T_world_cam - b.frames.T_world_cam).max() < 1e-9
        assert list(a.frames.timestamp_ns) == list(b.frames.timestamp_ns)


def test_a_geo_referenced_map_carries_its_positions_as_gnss(tmp_path):
    points = np.stack([np.arange(6.0) * 2.0, np.zeros(6)], 1)
    street = write_street_map(tmp_path / "s.sfmap.h5", points, np.ones(6, int))
    out = tmp_path / "kapture"
    done = runner.invoke(app, ["export", str(street), "--to", "kapture", "-o", str(out),
                               "--json"])
    assert done.exit_code == 0, done.output
    report = json.loads(done.stdout)
    assert report["gnss_records"] == 6 and report["not_carried"]["descriptor sets"] == 1
    dataset = kapture_csv.kapture_from_dir(str(out))
    assert len(list(dataset.records_gnss.key_pairs())) == 6
    with open_map(street) as sfmap:
        datum = sfmap.datum
        first = sfmap.frame(0)
    record = dataset.records_gnss[int(first.timestamp_ns)]["gnss"]
    from sfmap_format.geodesy import geodetic2enu

    east, north, up = geodetic2enu(record.y, record.x, record.z, *datum.origin)
    assert np.allclose([east, north, up], first.T_world_cam[:3, 3], atol=1e-6)
    assert json.loads((out / "datum.json").read_text())["origin_lat_deg"] == \
        datum.origin_lat_deg
    # the GNSS records are fixes again on import: georef recovers the frame
    rebuilt = tmp_path / "r.sfmap.h5"
    build(out, rebuilt, datum=datum)
    with open_map(rebuilt) as back, open_map(street) as sfmap:
        assert np.abs(back.frames.T_world_cam - sfmap.frames.T_world_cam).max() < 1e-9


def test_depth_grids_travel_as_kapture_depth_maps_and_come_back(tmp_path):
    from .conftest import write_test_map

    source = write_test_map(tmp_path / "d.sfmap.h5", frames=5)
    out = tmp_path / "kapture"
    report = export_kapture(source, out)
    assert report.depth_maps == 5 and "frames with depth" not in str(report.not_carried)
    dataset = kapture_csv.kapture_from_dir(str(out))
    sensor = dataset.sensors["cam-depth"]
    assert sensor.sensor_type == "depth"
    from kapture.io.records import depth_map_from_file, get_record_fullpath

    with open_map(source) as sfmap:
        grids = [sfmap.depth(i).metres for i in range(len(sfmap))]
        stamps = [int(t) for t in sfmap.frames.timestamp_ns]
    for stamp, grid in zip(stamps, grids):
        name = dataset.records_depth[stamp]["cam-depth"]
        read = depth_map_from_file(get_record_fullpath(str(out), name), (8, 6))
        np.testing.assert_array_equal(read, np.nan_to_num(grid, nan=0.0).astype(np.float32))
    again = tmp_path / "again.sfmap.h5"  # and back: the same grids, to the centimetre unit
    summary = build(out, again, datum=Datum.local())
    assert summary.frames_with_depth == 5
    with open_map(again) as sfmap:
        for i, grid in enumerate(grids):
            back = sfmap.depth(i).metres
            assert np.array_equal(np.isnan(back), np.isnan(grid))
            assert np.nanmax(np.abs(back - grid)) <= 0.01 + 1e-6


def test_the_depth_cells_become_the_sparse_model_and_import_as_sparse_depth(tmp_path):
    """``reconstruction/points3d.txt`` holds the depth cells merged per voxel (kapture's
    reader reads it); a dataset stripped of its depth maps imports the points as depth."""
    points = np.stack([np.arange(6.0) * 2.0, np.zeros(6)], 1)
    street = write_street_map(tmp_path / "s.sfmap.h5", points, np.ones(6, int))
    out = tmp_path / "kapture"
    done = runner.invoke(app, ["export", str(street), "--to", "kapture", "-o", str(out),
                               "--voxel", "0.5", "--json"])
    assert done.exit_code == 0, done.output
    report = json.loads(done.stdout)
    cloud = np.asarray(kapture_csv.kapture_from_dir(str(out)).points3d)  # kapture's reader
    assert cloud.shape == (report["points3d"], 6) and report["points3d"] > 100
    with open_map(street) as sfmap:  # every point lies on the wall the frames see at 15 m
        T = sfmap.frames.T_world_cam[0]
    assert np.allclose(((cloud[:, :3] - T[:3, 3]) @ T[:3, :3])[:, 2], 15.0, atol=0.3)
    assert cloud[:, 3:].min() >= 0 and cloud[:, 3:].max() <= 255
    (out / "sensors" / "records_depth.txt").unlink()  # a consumer that keeps the model only
    back = tmp_path / "back.sfmap.h5"
    assert build(out, back, datum=Datum.local("metric")).frames_with_depth == 6
    with open_map(back) as sfmap:
        depth = sfmap.depth(3)
        assert depth.valid.mean() > 0.01
        assert np.allclose(depth.metres[depth.valid], 15.0, atol=0.3)
    bare = write_street_map(tmp_path / "bare.sfmap.h5", points, np.ones(6, int),
                            without_depth=frozenset(range(6)))
    assert export_kapture(bare, tmp_path / "bare").points == 0
    assert not (tmp_path / "bare" / "reconstruction").exists()


def test_running_voxel_sums_give_the_cloud_of_all_cells(tmp_path):
    """The nerfstudio and kapture exports fold cells into per-voxel sums as they go (memory
    by voxels, not frames): the same points and colours as merging every cell at once,
    however often the buffer is folded."""
    from sfmap_tools.exporters.cloud import DepthCells, VoxelSums

    points = np.stack([np.arange(6.0) * 2.0, np.zeros(6)], 1)
    street = write_street_map(tmp_path / "s.sfmap.h5", points, np.ones(6, int))
    every, running = DepthCells(), VoxelSums(0.5, buffer=500)  # 3072 cells a frame: 6 folds
    with open_map(street) as sfmap:
        for i in range(len(sfmap)):
            every.add(sfmap, i)
            running.add(sfmap, i)
    expected = every.merged(0.5)
    found_points, found_colours = running.merged()
    assert len(expected.points) > 100
    np.testing.assert_allclose(found_points, expected.points, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(found_colours, expected.colours)
