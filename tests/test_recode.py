"""``sfmap recode``: smaller images with exactly scaled intrinsics, the rest byte for byte."""

import json
from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

from sfmap_format import (
    Camera,
    Datum,
    DescriptorSetInfo,
    Frame,
    MapWriter,
    Session,
    open_map,
    validate,
)
from sfmap_format.codecs import (
    decode_jpeg,
    depth_to_counts,
    encode_depth_png,
    encode_image,
    encode_jpeg,
    encode_sigma_png,
    image_codec,
    sigma_to_counts,
)
from sfmap_tools.cli.app import app
from sfmap_tools.common.recode import DEVICE_SETTINGS, RecodeOptions, recode_map, recoded_camera

from .conftest import CARD

runner = CliRunner()
OPENCV = Camera(camera_id="cam", model="OPENCV", width=640, height=480,
                params=(500.0, 505.0, 319.2, 241.7, -0.1, 0.02, 0.001, -0.002))
GRID = Camera.pinhole("cam-depth", 80, 60, 62.5, 63.1, 39.9, 30.2)


@pytest.fixture
def source(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "src.sfmap.h5"
    with MapWriter(path, datum=Datum.local("metric"), cameras=[OPENCV, GRID],
                   sessions=[Session(session_id="s")]) as writer:
        writer.add_descriptor_set(DescriptorSetInfo(name="test", card=CARD, params=("pca",)),
                                  {"pca": np.eye(16, dtype=np.float32)})
        for i in range(4):
            pixels = (rng.random((480, 640, 3)) * 255).astype(np.uint8)
            counts = depth_to_counts(rng.uniform(0.3, 30, (60, 80)))
            row = rng.normal(size=16)
            writer.add_frame(Frame(frame_id=f"f{i}", session_id="s", camera_id="cam",
                                   timestamp_ns=i, time_system="unknown",
                                   t_world_cam=np.array([float(i), 0, 0]),
                                   q_world_cam=np.array([1.0, 0, 0, 0]), image_quality=90,
                                   depth_camera_id="cam-depth", depth_unit_m=0.01),
                             image=encode_jpeg(pixels, 90), depth=encode_depth_png(counts),
                             depth_sigma=encode_sigma_png(sigma_to_counts(
                                 np.full((60, 80), 0.02))),
                             descriptors={"test": row / np.linalg.norm(row)})
    return path


def test_resized_camera_projects_every_point_to_the_scaled_pixel():
    small = recoded_camera(OPENCV, RecodeOptions(max_side=320))
    assert (small.width, small.height) == (320, 240) and small.model == "OPENCV"
    rng = np.random.default_rng(1)
    points = np.column_stack([rng.uniform(-2, 2, (50, 2)), rng.uniform(3, 20, 50)])
    big_px, _ = OPENCV.project(points)
    small_px, _ = small.project(points)
    np.testing.assert_allclose(small_px, (big_px + 0.5) * 0.5 - 0.5, atol=1e-9)
    assert recoded_camera(OPENCV, RecodeOptions(max_side=1000)) == OPENCV  # never up
    assert recoded_camera(OPENCV, RecodeOptions(width=480)).height == 360


def test_recode_changes_only_the_images(source, tmp_path):
    out = tmp_path / "small.sfmap.zip"
    summary = recode_map(source, out, RecodeOptions(max_side=320, quality=50, grey=True))
    assert summary.images_recoded == summary.frames == 4
    assert summary.image_bytes_after < summary.image_bytes_before / 3
    assert validate(out, check_blobs=True).valid
    with open_map(source) as a, open_map(out) as b:
        assert b.cameras["cam"] == recoded_camera(OPENCV, RecodeOptions(max_side=320))
        assert b.cameras["cam-depth"] == GRID
        for i in range(4):
            image = decode_jpeg(b.image_bytes(i))
            assert image.shape == (240, 320)  # grey
            assert b.frame(i).image_quality == 50
            assert b.depth_bytes(i) == a.depth_bytes(i)
            assert b.depth_sigma_bytes(i) == a.depth_sigma_bytes(i)
            np.testing.assert_array_equal(b.descriptors("test")[i], a.descriptors("test")[i])
        np.testing.assert_array_equal(b.descriptor_params("test")["pca"],
                                      a.descriptor_params("test")["pca"])
        assert b.provenance[-1].operation == "recode"


def test_recode_without_changes_copies_every_image_byte_for_byte(source, tmp_path):
    out = tmp_path / "same.sfmap.h5"
    summary = recode_map(source, out, RecodeOptions(max_side=4000))
    assert summary.images_recoded == 0
    with open_map(source) as a, open_map(out) as b:
        assert all(a.image_bytes(i) == b.image_bytes(i) for i in range(4))
        assert b.frame(0).image_quality == 90


def test_recode_cli(source, tmp_path):
    out = tmp_path / "c.sfmap.h5"
    ok = runner.invoke(app, ["recode", str(source), "-o", str(out), "--image-width", "480",
                             "--json"])
    assert ok.exit_code == 0, ok.output
    report = json.loads(ok.stdout)
    assert report["cameras"] == {"cam": "640x480 -> 480x360"}
    for args in (["--max-side", "320", "--image-width", "300"], ["--quality", "0"]):
        bad = runner.invoke(app, ["recode", str(source), "-o", str(tmp_path / "x.sfmap.h5"),
                                  *args])
        assert bad.exit_code == 2, args
    again = runner.invoke(app, ["recode", str(source), "-o", str(out)])
    assert again.exit_code == 2 and "exists" in again.output


def test_for_devices_applies_the_curve_setting_and_yields_to_explicit_options(source, tmp_path):
    out = tmp_path / "device.sfmap.h5"
    ok = runner.invoke(app, ["recode", str(source), "--for-devices", "-o", str(out), "--json"])
    assert ok.exit_code == 0, ok.output
    assert json.loads(ok.stdout)["cameras"] == {"cam": "640x480 -> 512x384"}
    with open_map(out) as m:
        assert set(m.frames.image_quality.tolist()) == {40}
        assert decode_jpeg(m.image_bytes(0)).shape == (384, 512, 3)
    wide = tmp_path / "wide.sfmap.h5"
    ok = runner.invoke(app, ["recode", str(source), "--for-devices", "--image-width", "320",
                             "--quality", "70", "-o", str(wide), "--json"])
    assert ok.exit_code == 0, ok.output
    assert json.loads(ok.stdout)["cameras"] == {"cam": "640x480 -> 320x240"}
    with open_map(wide) as m:
        assert set(m.frames.image_quality.tolist()) == {70}
    avif = tmp_path / "avif.sfmap.h5"
    ok = runner.invoke(app, ["recode", str(source), "--for-devices", "--codec", "avif",
                             "-o", str(avif)])
    assert ok.exit_code == 0, ok.output
    side, quality = DEVICE_SETTINGS["avif"]
    with open_map(avif) as m:
        assert m.manifest.image_codecs == ("avif",) and m.cameras["cam"].width == side
        assert set(m.frames.image_quality.tolist()) == {quality}


def test_depth_unit_requantises_depth_and_clears_sigma_of_lost_cells(source, tmp_path):
    out = tmp_path / "coarse.sfmap.h5"
    summary = recode_map(source, out, RecodeOptions(depth_unit_m=0.05))
    assert summary.depth_bytes_after < summary.depth_bytes_before
    assert validate(out).valid
    with open_map(source) as before, open_map(out) as after:
        for i in range(len(before)):
            assert after.image_bytes(i) == before.image_bytes(i)
            old, new = before.depth(i), after.depth(i)
            assert new.unit_m == 0.05 and new.camera == old.camera
            assert np.nanmax(np.abs(new.metres - old.metres)) <= 0.025 + 1e-9
            np.testing.assert_array_equal(after.depth_sigma(i), before.depth_sigma(i))
    # depths under half a unit become invalid, and so do their sigmas (DEPTH-5)
    coarse = tmp_path / "coarser.sfmap.h5"
    recode_map(source, coarse, RecodeOptions(depth_unit_m=1.0))
    assert validate(coarse).valid
    with open_map(coarse) as m:
        lost = ~m.depth(0).valid
        assert lost.any() and np.isnan(m.depth_sigma(0)[lost]).all()


def test_coarser_depth_keeps_consistent_blocks_and_drops_edges():
    from sfmap_tools.common.recode import coarser_camera, coarser_depth

    counts = np.full((6, 9), 1000, np.uint16)
    counts[:, 5:] = 3000             # an edge inside the blocks of columns 4-5
    counts[0, 0] = counts[1, 1] = 0  # half of the first block invalid: still kept
    counts[4, 0] = counts[4, 1] = counts[5, 0] = 0  # three of four invalid: dropped
    counts[2, 2] = 1030              # 3 % off the median: kept
    sigma = np.full((6, 9), 0.01, np.float32)
    sigma[2, 2] = 0.04
    merged, merged_sigma = coarser_depth(counts, sigma, 2)
    assert merged.shape == (3, 4)  # the ninth column does not fill a block
    assert merged[0, 0] == 1000 and merged[1, 1] == 1000 and merged[2, 0] == 0
    assert (merged[:, 2] == 0).all() and (merged[:, 3] == 3000).all()
    assert merged_sigma[1, 1] == np.float32(0.04) and np.isnan(merged_sigma[2, 0])
    camera = Camera.pinhole("g", 9, 6, 8.0, 8.0, 4.0, 2.5)
    coarse = coarser_camera(camera, 2)
    assert (coarse.width, coarse.height) == (4, 3)
    point = np.array([[0.7, -0.2, 5.0]])
    fine, _ = camera.project(point)
    small, _ = coarse.project(point)
    np.testing.assert_allclose(small, (fine + 0.5) / 2 - 0.5)  # block centres


def test_depth_factor_in_recode_gives_a_valid_smaller_map(source, tmp_path):
    out = tmp_path / "coarse-grid.sfmap.h5"
    summary = recode_map(source, out, RecodeOptions(depth_factor=2))
    assert validate(out).valid and summary.depth_bytes_after < summary.depth_bytes_before
    with open_map(out) as m:
        assert (m.cameras["cam-depth"].width, m.cameras["cam-depth"].height) == (40, 30)
        assert m.depth(0).counts.shape == (30, 40) and m.depth_sigma(0).shape == (30, 40)


def test_build_max_side_stores_small_images_with_the_same_depth(tmp_path):
    from sfmap_tools.build import build

    from .test_build import _kitti_slice

    root = _kitti_slice(tmp_path, frames=3)
    build(root, tmp_path / "full.sfmap.h5", datum=Datum.local())
    summary = build(root, tmp_path / "small.sfmap.h5", datum=Datum.local(), max_side=640)
    assert summary.frames_written == 3
    assert validate(tmp_path / "small.sfmap.h5", check_blobs=True).valid
    with open_map(tmp_path / "full.sfmap.h5") as a, open_map(tmp_path / "small.sfmap.h5") as b:
        big, small = a.cameras["cam0"], b.cameras["cam0"]
        assert (small.width, small.height) == (640, round(big.height * 640 / big.width))
        assert small == recoded_camera(big, RecodeOptions(max_side=640))
        for i in range(3):
            assert decode_jpeg(b.image_bytes(i)).shape[:2] == (small.height, small.width)
            assert b.depth_bytes(i) == a.depth_bytes(i)  # the grid keeps its size and values
        assert b.frame(0).depth_camera_id == a.frame(0).depth_camera_id


def test_recode_to_avif_and_back_to_jpeg_keeps_everything_else(source, tmp_path):
    avif, back = tmp_path / "avif.sfmap.zip", tmp_path / "back.sfmap.h5"
    small = recode_map(source, avif, RecodeOptions(max_side=320, codec="avif"))
    assert small.images_recoded == 4 and small.image_bytes_after < small.image_bytes_before
    again = recode_map(avif, back, RecodeOptions(codec="jpeg", quality=80))
    assert again.images_recoded == 4
    for path, codec, quality in ((avif, "avif", 60), (back, "jpeg", 80)):
        assert validate(path, check_blobs=True).valid
        with open_map(source) as a, open_map(path) as b:
            assert b.manifest.image_codecs == (codec,)
            assert b.cameras["cam"] == recoded_camera(OPENCV, RecodeOptions(max_side=320))
            for i in range(4):
                assert image_codec(b.image_bytes(i)) == codec
                assert b.image(i).shape == (240, 320, 3)
                assert b.frame(i).image_quality == quality
                assert b.depth_bytes(i) == a.depth_bytes(i)
                np.testing.assert_array_equal(b.descriptors("test")[i], a.descriptors("test")[i])
    # the JPEG map is what a reader of format 1.3 decodes: JPEG only
    with open_map(back) as b:
        assert all(decode_jpeg(b.image_bytes(i)).shape == (240, 320, 3) for i in range(4))


def test_a_map_of_two_codecs_declares_both_and_reads_each(source, tmp_path):
    mixed = tmp_path / "mixed.sfmap.h5"
    with open_map(source) as sfmap, MapWriter(mixed, datum=sfmap.datum, cameras=[OPENCV],
                                              sessions=[Session(session_id="s")]) as writer:
        for i, codec in enumerate(("webp", "jpeg", "webp")):
            frame = replace(sfmap.frame(i), depth_camera_id=None, depth_unit_m=None)
            writer.add_frame(frame, image=encode_image(sfmap.image(i), codec, 70))
    assert validate(mixed, check_blobs=True).valid
    with open_map(mixed) as sfmap:
        assert sfmap.manifest.image_codecs == ("jpeg", "webp")  # registry order
        assert [sfmap.image(i).shape for i in range(3)] == [(480, 640, 3)] * 3


def test_recode_cli_codec_and_extract_names_the_file_by_codec(source, tmp_path):
    out = tmp_path / "w.sfmap.h5"
    ok = runner.invoke(app, ["recode", str(source), "-o", str(out), "--codec", "webp"])
    assert ok.exit_code == 0, ok.output
    extracted = runner.invoke(app, ["extract", str(out), "f1", "-o", str(tmp_path / "x")])
    assert extracted.exit_code == 0, extracted.output
    assert (tmp_path / "x" / "f1.webp").exists()
    bad = runner.invoke(app, ["recode", str(source), "-o", str(tmp_path / "p.sfmap.h5"),
                              "--codec", "png"])
    assert bad.exit_code == 2 and "png" in bad.output and "jpeg, webp, avif" in bad.output
    grey = runner.invoke(app, ["recode", str(source), "-o", str(tmp_path / "g.sfmap.h5"),
                               "--codec", "webp", "--grey"])
    assert grey.exit_code == 2 and "no greyscale mode" in grey.output
    assert not (tmp_path / "g.sfmap.h5").exists()


def test_build_grey_stores_grey_images_of_a_colour_source(tmp_path):
    from sfmap_tools.synth import SynthConfig, generate

    generate(tmp_path / "scene", SynthConfig(length_m=20, sessions=1, rate_hz=2, width=160,
                                             height=120, seed=3))
    out = tmp_path / "grey.sfmap.h5"
    ok = runner.invoke(app, ["build", str(tmp_path / "scene" / "session-a"), "-o", str(out),
                             "--local", "--grey"])
    assert ok.exit_code == 0, ok.output
    assert validate(out, check_blobs=True).valid
    with open_map(out) as m:
        assert all(m.image(i).shape == (120, 160) for i in range(len(m)))
        assert m.provenance[0].parameters["grey"] is True
