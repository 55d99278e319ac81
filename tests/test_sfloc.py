"""SF-Loc importer and the restricted unpickler.

``tests/data/sfloc`` holds pickles written by real torch 2.13 (see its make_fixtures.py) in the
reference pipeline's layouts, with the camera poses and depth they encode in expected.json.
"""

import json
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from sfmap_format import Datum, open_map, validate
from sfmap_format.geodesy import geodetic2ecef
from sfmap_tools.build import SourceError, build
from sfmap_tools.cli.app import app
from sfmap_tools.importers.safe_pickle import ForbiddenPickleError, load_pickle

runner = CliRunner()
FIXTURES = Path(__file__).parent / "data" / "sfloc"
EXPECTED = json.loads((FIXTURES / "expected.json").read_text())


def test_torch_pickles_load_as_numpy_without_torch():
    data = load_pickle(FIXTURES / "video" / "depth_video.pkl")
    assert sorted(data["stamps"]) == [0, 3, 6, 9]
    assert isinstance(data["disps"][3], np.ndarray) and data["disps"][3].dtype == np.float32
    assert data["disps"][3].shape == (6, 8)
    assert float(data["stamps"][3]) == 1000.5
    saved = load_pickle(FIXTURES / "torch_save.pt")  # torch.save's zip layout
    np.testing.assert_array_equal(saved["disps"][6], data["disps"][6])


def test_sf_map_pkl_builds_with_exact_poses_depth_datum_and_descriptors(tmp_path):
    out = tmp_path / "sf.sfmap.h5"
    summary = build(FIXTURES / "map", out)  # extrinsic: the one YAML in the folder
    assert summary.format == "sfloc" and summary.frames_written == 4
    assert validate(out).valid
    source = load_pickle(FIXTURES / "map" / "sf_map.pkl")
    with open_map(out) as m:
        ecef = geodetic2ecef(*m.datum.origin)
        np.testing.assert_allclose(ecef, EXPECTED["ecef_ref"], atol=1e-3)
        grid = m.cameras["cam0-depth"]
        assert grid.focal == (50 / 8, 51 / 8) and grid.principal_point == (31.5 / 8, 23.5 / 8)
        rows = m.descriptors("eigenplaces")
        np.testing.assert_allclose(rows, EXPECTED["descriptors"], atol=2e-3)
        assert m.descriptor_sets["eigenplaces"].card.version == "ResNet50"
        for i in range(4):
            np.testing.assert_allclose(m.frame(i).T_world_cam, EXPECTED["T_world_cam"][i],
                                       atol=1e-12)
            depth = m.depth(i)
            assert not depth.valid[0, 0] and depth.valid.sum() == 47
            np.testing.assert_allclose(depth.metres[depth.valid], EXPECTED["depth_m"][i])
            assert m.image_bytes(i) == bytes(source["image"][i])  # JPEG kept byte for byte


def test_poses_post_and_depth_video_build_through_the_cli(tmp_path):
    video = FIXTURES / "video"
    out = tmp_path / "v.sfmap.zip"
    result = runner.invoke(app, ["build", str(video), "-o", str(out), "--local",
                                 "--images", str(video / "images"),
                                 "--calib", str(video / "calib.txt"), "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["frames_with_depth"] == 4
    with open_map(out) as m:
        for i in range(4):
            np.testing.assert_allclose(m.frame(i).T_world_cam, EXPECTED["T_world_cam"][i],
                                       atol=1e-9)
            depth = m.depth(i)
            np.testing.assert_allclose(depth.metres[depth.valid], EXPECTED["depth_m"][i],
                                       atol=0.01)
    missing = runner.invoke(app, ["build", str(video), "-o", str(tmp_path / "x.sfmap.h5"),
                                  "--local", "--calib", str(video / "calib.txt")])
    assert missing.exit_code == 1 and "--images" in missing.output


class _RunsCode:
    def __reduce__(self):
        return (os.system, ("touch pwned-by-pickle",))


def test_a_pickle_with_a_forbidden_class_is_refused_and_runs_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    source = tmp_path / "evil"
    source.mkdir()
    with open(source / "sf_map.pkl", "wb") as out:
        pickle.dump({"image": [_RunsCode()]}, out)
    with pytest.raises(ForbiddenPickleError, match=r"refuses to load (posix|os)\.system"):
        load_pickle(source / "sf_map.pkl")
    result = runner.invoke(app, ["build", str(source), "-o", str(tmp_path / "e.sfmap.h5"),
                                 "--local"])
    assert result.exit_code == 1 and "refuses to load" in result.output
    assert not (tmp_path / "pwned-by-pickle").exists() and not (tmp_path / "e.sfmap.h5").exists()


def test_numpy_only_sf_map_with_n_by_7_poses(tmp_path):
    """The same structure written without torch (numpy arrays, N x 7 poses, no calib key)."""
    source = tmp_path / "np"
    source.mkdir()
    (source / "calib.yaml").write_text((FIXTURES / "map" / "calib.yaml").read_text())
    (source / "calib.txt").write_text("50 51 31.5 23.5\n")
    original = load_pickle(FIXTURES / "map" / "sf_map.pkl")
    data = {"image": original["image"], "disps": original["disps"],
            "poses": np.asarray(original["poses"]).reshape(-1, 7),
            "tstamps": np.asarray(original["tstamps"]), "descriptor": np.zeros((4, 0))}
    with open(source / "sf_map.pkl", "wb") as out:
        pickle.dump(data, out)
    with pytest.raises(SourceError, match="--calib"):
        build(source, tmp_path / "a.sfmap.h5")
    summary = build(source, tmp_path / "a.sfmap.h5", importer_options={
        "calib": source / "calib.txt"}, datum=Datum.local())
    assert summary.frames_written == 4
    with open_map(tmp_path / "a.sfmap.h5") as m:
        assert not m.descriptor_sets
        np.testing.assert_allclose(m.frame(2).T_world_cam, EXPECTED["T_world_cam"][2],
                                   atol=1e-12)


def test_bad_sfloc_inputs_name_the_problem(tmp_path):
    source = tmp_path / "bad"
    source.mkdir()
    original = load_pickle(FIXTURES / "map" / "sf_map.pkl")
    data = dict(original)
    data["tstamps"] = data["tstamps"][:3]
    with open(source / "sf_map.pkl", "wb") as out:
        pickle.dump(data, out)
    with pytest.raises(SourceError, match="extrinsic"):
        build(source, tmp_path / "a.sfmap.h5")
    (source / "calib.yaml").write_text((FIXTURES / "map" / "calib.yaml").read_text())
    with pytest.raises(SourceError, match="3 times and 4 poses"):
        build(source, tmp_path / "a.sfmap.h5")
    (source / "sf_map.pkl").write_bytes(b"\x80\x04not a pickle")
    with pytest.raises(SourceError, match="not a readable pickle"):
        build(source, tmp_path / "a.sfmap.h5")
    assert not (tmp_path / "a.sfmap.h5").exists()
