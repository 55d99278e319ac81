"""sfmap describe: a VLAD descriptor set fitted on the map and stored with its parameters."""

import hashlib
import json

import numpy as np
from typer.testing import CliRunner

from sfmap_format import open_map, validate
from sfmap_tools.cli.app import app
from sfmap_tools.describe.vlad import PARAMS, VladModel

from .conftest import write_test_map

runner = CliRunner()


def _textured_map(path, frames=8, textures=None):
    """Frames whose images are distinct textures (SIFT needs structure, not flat noise), or
    cycle through ``textures`` of them (near-duplicate maps: a parked car, a stop light)."""
    import cv2

    from sfmap_format import Camera, Datum, Frame, MapWriter, Session
    from sfmap_format.codecs import encode_jpeg

    rng = np.random.default_rng(3)
    camera = Camera.pinhole("cam", 160, 120, 100.0, 100.0, 79.5, 59.5)
    with MapWriter(path, datum=Datum(origin_lat_deg=1.0, origin_lon_deg=2.0,
                                     origin_height_m=3.0), cameras=[camera],
                   sessions=[Session(session_id="s")]) as writer:
        for i in range(frames):
            if textures is not None:
                rng = np.random.default_rng(i % textures)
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


def test_whitening_is_finite_and_float16_safe_on_rank_deficient_data():
    """Near-duplicate fit images: eigenvalues down to 1e-30 used to become 1e15 weights,
    float16 inf, then NaN descriptors."""
    from sfmap_tools.describe.vlad import whitening

    rng = np.random.default_rng(0)
    basis = rng.normal(size=(3, 512))
    raw = (rng.normal(size=(40, 3)) @ basis + 1e-9 * rng.normal(size=(40, 512))).astype(
        np.float32)
    mean, components = whitening(raw, dim=128)
    assert components.shape == (3, 512)  # the data's rank, not N - 1 = 39
    stored = components.astype(np.float16)
    assert np.all(np.isfinite(stored)) and float(np.abs(stored).max()) <= 1.0
    projected = (raw - mean) @ stored.astype(np.float32).T
    assert np.all(np.isfinite(projected)) and np.all(np.linalg.norm(projected, axis=1) > 0)
    scales = np.linalg.norm(components, axis=1)
    assert scales.max() == 1.0 and scales.min() > 0.2  # shrinkage bounds the weight ratio


def test_describe_on_near_duplicate_frames_writes_finite_unit_rows(tmp_path):
    source = _textured_map(tmp_path / "dup.sfmap.h5", frames=12, textures=3)
    out = tmp_path / "d.sfmap.h5"
    result = runner.invoke(app, ["describe", str(source), "-o", str(out), "--clusters", "8",
                                 "--json"])
    assert result.exit_code == 0, result.output
    assert validate(out).valid
    with open_map(out) as m:
        rows = np.asarray(m.descriptors("vlad-rootsift"), np.float32)
        params = m.descriptor_params("vlad-rootsift")
    assert np.all(np.isfinite(rows)) and np.all(np.isfinite(params["pca_scale"]))
    np.testing.assert_allclose(np.linalg.norm(rows, axis=1), 1.0, atol=2e-3)
    assert rows.shape[1] == 2  # three distinct images span two dimensions, not eleven
    assert all(int(np.argmax(rows @ rows[i])) % 3 == i % 3 for i in range(12))
    assert "span 2 dimensions" in json.loads(result.output)["warnings"][0]


def test_int8_projection_is_close_and_version_1_sets_still_load():
    from sfmap_format import DescriptorSetInfo
    from sfmap_tools.describe.vlad import (
        PARAMS_V1,
        VladModel,
        VladSettings,
        dequantise_rows,
        quantise_rows,
    )

    rng = np.random.default_rng(3)
    components = rng.normal(size=(32, 512)).astype(np.float32)
    rows, scale = quantise_rows(components)
    assert rows.dtype == np.int8 and rows.nbytes == components.nbytes // 4
    error = np.abs(dequantise_rows(rows, scale) - components).max(axis=1)
    assert np.all(error <= np.abs(components).max(axis=1) / 254 + 1e-7)  # half a step
    model = VladModel(rng.normal(size=(4, 128)).astype(np.float32),
                      rng.normal(size=512).astype(np.float32),
                      dequantise_rows(rows, scale), VladSettings(local="dense"))
    info = model.descriptor_set()
    assert info.card.version == "2" and set(info.params) == set(model.params())
    again = VladModel.from_params(info, model.params())
    np.testing.assert_array_equal(again.pca_components, model.pca_components)
    old = {"codebook": model.codebook, "pca_mean": model.pca_mean,  # a version 1 set
           "pca_components": model.pca_components.astype(np.float16)}
    v1 = DescriptorSetInfo(name="vlad-rootsift", card=info.card, params=PARAMS_V1)
    loaded = VladModel.from_params(v1, old)
    raw = rng.normal(size=512).astype(np.float32)
    assert float(loaded.project(raw) @ model.project(raw)) > 0.9999


def test_describe_on_identical_frames_is_a_clear_error(tmp_path):
    source = _textured_map(tmp_path / "same.sfmap.h5", frames=6, textures=1)
    result = runner.invoke(app, ["describe", str(source), "-o", str(tmp_path / "d.sfmap.h5"),
                                 "--clusters", "8"])
    assert result.exit_code == 1 and "VLADs are all identical" in result.output
    assert not (tmp_path / "d.sfmap.h5").exists()
