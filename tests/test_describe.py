"""sfmap describe: a VLAD descriptor set fitted on the map and stored with its parameters."""

import hashlib
import json

import numpy as np
from typer.testing import CliRunner

from sfmap_format import open_map, validate
from sfmap_tools.cli.app import app
from sfmap_tools.descriptors.vlad import PARAMS, VladModel

from .conftest import write_test_map

runner = CliRunner()


def _textured_map(path):
    """Frames whose images are distinct textures (SIFT needs structure, not flat noise)."""
    import cv2

    from sfmap_format import Camera, Datum, Frame, MapWriter, Session
    from sfmap_format.codecs import encode_jpeg

    rng = np.random.default_rng(3)
    camera = Camera.pinhole("cam", 160, 120, 100.0, 100.0, 79.5, 59.5)
    with MapWriter(path, datum=Datum(origin_lat_deg=1.0, origin_lon_deg=2.0,
                                     origin_height_m=3.0), cameras=[camera],
                   sessions=[Session(session_id="s")]) as writer:
        for i in range(8):
            image = np.full((120, 160, 3), 90, np.uint8)
            for _ in range(25):
                x, y = (int(v) for v in rng.integers(0, 150, 2))
                colour = tuple(int(c) for c in rng.integers(0, 255, 3))
                cv2.rectangle(image, (x, y), (x + int(rng.integers(5, 30)),
                                             y + int(rng.integers(5, 30))), colour, -1)
            writer.add_frame(Frame(frame_id=f"f{i}", session_id="s", camera_id="cam",
                                   timestamp_ns=i, t_world_cam=np.array([i * 5.0, 0, 0]),
                                   q_world_cam=np.array([1.0, 0, 0, 0])),
                             image=encode_jpeg(image))
    return path


def test_describe_adds_a_set_whose_stored_parameters_reproduce_every_row(tmp_path):
    source = _textured_map(tmp_path / "m.sfmap.h5")
    out = tmp_path / "d.sfmap.zip"
    result = runner.invoke(app, ["describe", str(source), "-o", str(out), "--clusters", "8",
                                 "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)
    assert summary["frames"] == 8 and summary["model"]["dim"] == 7  # PCA: frames - 1
    assert validate(out).valid
    with open_map(out) as m:
        info = m.descriptor_sets["vlad-rootsift"]
        params = m.descriptor_params("vlad-rootsift")
        digest = hashlib.sha256()
        for key in PARAMS:
            digest.update(np.ascontiguousarray(params[key]).tobytes())
        assert info.card.weights_sha256 == digest.hexdigest()
        model = VladModel.from_params(info, params)
        rows = np.asarray(m.descriptors("vlad-rootsift"), np.float32)
        np.testing.assert_allclose(np.linalg.norm(rows, axis=1), 1.0, atol=2e-3)
        for i in range(8):
            query = model.describe(m.image(i))  # a query is described as the map was
            np.testing.assert_allclose(query, rows[i], atol=2e-3)
            assert int(np.argmax(rows @ query)) == i
        assert m.provenance[-1].operation == "describe"


def test_describe_keeps_existing_sets_and_refuses_clashes(tmp_path):
    source = write_test_map(tmp_path / "m.sfmap.h5")
    out = tmp_path / "d.sfmap.h5"
    assert runner.invoke(app, ["describe", str(source), "-o", str(out), "--clusters", "4",
                               "--dim", "4"]).exit_code == 0
    with open_map(out) as m, open_map(source) as original:
        assert set(m.descriptor_sets) == {"test", "vlad-rootsift"}
        np.testing.assert_array_equal(m.descriptors("test"), original.descriptors("test"))
        assert m.image_bytes(3) == original.image_bytes(3)
    again = runner.invoke(app, ["describe", str(out), "-o", str(tmp_path / "x.sfmap.h5"),
                                "--clusters", "4"])
    assert again.exit_code == 1 and "already has a descriptor set" in again.output
    unknown = runner.invoke(app, ["describe", str(source), "-o", str(tmp_path / "y.sfmap.h5"),
                                  "--model", "netvlad"])
    assert unknown.exit_code == 2 and "no model 'netvlad'" in unknown.output
    assert not (tmp_path / "x.sfmap.h5").exists() and not (tmp_path / "y.sfmap.h5").exists()
