"""Dense depth for posed frames: the plane sweep, its consistency filter, ``build --depth
posed``, ``sfmap densify`` on a COLMAP import (both encodings) and the depth-sigma format."""

import hashlib
import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from sfmap_format import Camera, Datum, open_map, validate
from sfmap_tools.build import build
from sfmap_tools.cli.app import app
from sfmap_tools.depth.densify import DenseDepth, DensifySettings, FramePoses, densify_map
from sfmap_tools.depth.fill import FillSettings
from sfmap_tools.depth.planesweep import View, plane_sweep
from sfmap_tools.localize.geometry import lift
from sfmap_tools.synth import SynthConfig, generate
from sfmap_tools.synth.colmap import write_colmap_model

#: No xdist group: the street fixture takes 2 s to build, the tests on it 60-100 s, so each
#: worker builds its own and xdist spreads the tests over both.

runner = CliRunner()
CAMERA = Camera.pinhole("cam", 256, 192, 200.0, 200.0, 127.5, 95.5)
BACKGROUND_Z, OBJECT_Z = 12.0, 5.0
OBJECT_X, OBJECT_Y = (1.0, 3.0), (-1.0, 1.0)  # the object's extent at time 0, metres


def _texture(seed: int, size: int = 768) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = sum(cv2.resize(rng.random((size // s, size // s)).astype(np.float32), (size, size),
                           interpolation=cv2.INTER_CUBIC) * s for s in (2, 8, 32))
    return cv2.normalize(noise, None, 20, 235, cv2.NORM_MINMAX).astype(np.float32)


def _render(t: int, speed: float, background: np.ndarray, thing: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """Frame t of a camera driving forward (0.8 m, 0.1 m sideways per frame) past a
    textured wall 12 m ahead and a textured board 5 m ahead, right of the direction of travel,
    moving ``speed`` m per frame upwards, across the epipolar lines (motion along them, such
    as a car ahead driving the same way, looks like static structure to any multi-view
    method): the image (float32) and its true depth."""
    centre = np.array([0.1 * t, 0.0, 0.8 * t])
    u, v = np.meshgrid(np.arange(CAMERA.width, dtype=np.float64),
                       np.arange(CAMERA.height, dtype=np.float64))
    dx, dy = (u - 127.5) / 200.0, (v - 95.5) / 200.0
    image = np.zeros(u.shape, np.float32)
    depth = np.zeros(u.shape)
    for z, texture, extent_x, extent_y, shift in (
            (BACKGROUND_Z, background, (-16, 16), (-12, 12), 0.0),
            (OBJECT_Z, thing, OBJECT_X, OBJECT_Y, speed * t)):
        s = z - centre[2]
        x, y = centre[0] + s * dx, centre[1] + s * dy + shift
        inside = (x >= extent_x[0]) & (x <= extent_x[1]) & (y >= extent_y[0]) & (y <= extent_y[1])
        size = texture.shape[0] - 1
        map_x = ((x - extent_x[0]) / (extent_x[1] - extent_x[0]) * size).astype(np.float32)
        map_y = ((y - extent_y[0]) / (extent_y[1] - extent_y[0]) * size).astype(np.float32)
        sampled = cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR)
        image = np.where(inside, sampled, image)
        depth = np.where(inside, s, depth)
    return image, depth


def _views(speed: float) -> tuple[View, list[View], np.ndarray]:
    background, thing = _texture(1), _texture(2, 256)
    views, truth = [], None
    for t in (0, -2, -1, 1, 2):
        image, depth = _render(t, speed, background, thing)
        T = np.eye(4)
        T[:3, 3] = [0.1 * t, 0.0, 0.8 * t]
        views.append(View(image=image, support=np.ones(image.shape, np.uint8), K=CAMERA.K,
                          T_world_cam=T))
        truth = depth if t == 0 else truth
    return views[0], views[1:], truth


def _object_core(truth: np.ndarray) -> np.ndarray:
    """The board's pixels in the reference frame, 4 pixels in from its edges."""
    board = np.isclose(truth, OBJECT_Z).astype(np.uint8)
    return cv2.erode(board, np.ones((9, 9), np.uint8)).astype(bool)


def test_plane_sweep_recovers_static_surfaces_exactly():
    reference, neighbours, truth = _views(speed=0.0)
    result = plane_sweep(reference, neighbours, 2.0, 60.0)
    error = np.abs(result.depth - truth) / truth
    core = _object_core(truth)
    wall = cv2.erode(np.isclose(truth, BACKGROUND_Z).astype(np.uint8),
                     np.ones((15, 15), np.uint8)).astype(bool)
    assert np.isfinite(result.depth[wall]).mean() > 0.6
    assert np.nanmedian(error[wall]) < 0.01
    assert np.isfinite(result.depth[core]).mean() > 0.6  # the board, standing still
    assert np.nanmedian(error[core]) < 0.01
    # each kept pixel says how uncertain it is, and the claims are not wildly optimistic
    assert np.isfinite(result.sigma[np.isfinite(result.depth)]).all()
    assert np.nanpercentile(error, 90) < 4 * np.nanmedian(result.sigma)


def _dense_depth_of_frame_zero(speed: float) -> tuple[np.ndarray, np.ndarray]:
    """Frame 0's depth image from :class:`DenseDepth` over frames -4..4, and the truth."""
    background, thing = _texture(1), _texture(2, 256)
    times = list(range(-4, 5))
    rendered = [_render(t, speed, background, thing) for t in times]
    T = np.tile(np.eye(4), (len(times), 1, 1))
    T[:, :3, 3] = [[0.1 * t, 0.0, 0.8 * t] for t in times]
    grid = CAMERA.scaled("grid", 64, 48)
    dense = DenseDepth(FramePoses(T, [CAMERA] * len(times)),
                       lambda i: np.clip(rendered[i][0], 0, 255).astype(np.uint8),
                       [grid] * len(times))
    samples = dense.estimate(times.index(0))
    depth = np.full((CAMERA.height, CAMERA.width), np.nan)
    x, y, z = samples.points.T
    depth[np.rint(200 * y / z + 95.5).astype(int), np.rint(200 * x / z + 127.5).astype(int)] = z
    return depth, rendered[times.index(0)][1]


def test_consistency_filter_invalidates_a_moving_object_instead_of_smearing_it():
    static, truth = _dense_depth_of_frame_zero(speed=0.0)
    core = _object_core(truth)
    assert core.sum() > 1000
    assert np.isfinite(static[core]).mean() > 0.5  # standing still, the board has depth
    moving, truth = _dense_depth_of_frame_zero(speed=0.25)
    # One sweep alone gives a third of the moving board's pixels depths from 3 to 20 m; the
    # check against the neighbours' own sweeps leaves it (nearly) without depth.
    assert np.isfinite(moving[core]).mean() < 0.05
    wall = np.isclose(truth, BACKGROUND_Z)
    error = np.abs(moving - truth) / truth
    assert np.isfinite(moving[wall]).mean() > 0.4
    assert np.nanmedian(error[wall]) < 0.01  # the static wall around it is unaffected


@pytest.fixture(scope="module")
def street(tmp_path_factory) -> Path:
    """A short synthetic street (one session, ground-truth poses as the poses)."""
    root = tmp_path_factory.mktemp("street")
    generate(root / "scene", SynthConfig(length_m=24, sessions=1, width=512, height=384,
                                         seed=5))
    session = root / "truth"
    shutil.copytree(root / "scene" / "session-a", session)
    shutil.copy(session / "groundtruth.txt", session / "poses.txt")
    build(session, root / "exact.sfmap.h5", datum=Datum.local())
    return session


def _agreement(dense: Path, exact: Path) -> tuple[float, np.ndarray]:
    """Mean valid share of ``dense``'s grids and the relative errors against ``exact``."""
    valid, errors = [], []
    with open_map(dense) as a, open_map(exact) as b:
        for i in range(len(a)):
            mine, theirs = a.depth(i), b.depth(i)  # both in time order
            valid.append(0.0 if mine is None else mine.valid.mean())
            if mine is not None:
                both = mine.valid & theirs.valid
                errors.append(np.abs(mine.metres[both] - theirs.metres[both])
                              / theirs.metres[both])
    return float(np.mean(valid)), np.concatenate(errors)


def test_build_posed_depth_on_a_synthetic_street_matches_exact_depth(street, tmp_path):
    out = tmp_path / "posed.sfmap.h5"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        summary = build(_first_frames(street, tmp_path / "first", 10), out,
                        datum=Datum.local(), depth="posed")
    # the first 10 of the street's 16 frames (the last ones see open country a few metres
    # on and get no depth)
    assert summary.frames_written == 10 and summary.frames_with_depth >= 8
    assert sum(summary.without_depth.values()) == summary.frames_written \
        - summary.frames_with_depth
    # what the depth was made with, as sfmap densify reports it: a sequence, two confirming
    # neighbours, and the cells the second pass added
    posed = summary.to_dict()["posed_depth"]
    assert posed["photo_set"] is False and posed["neighbour_angle_deg"] < 1
    assert posed["min_confirming"] == 2 and 0 < posed["grown_fraction"] < posed["filled_fraction"]
    valid, error = _agreement(out, street.parent / "exact.sfmap.h5")
    assert valid > 0.3
    assert np.median(error) < 0.03 and np.mean(error > 0.1) < 0.1
    assert validate(out, check_blobs=True).valid
    with open_map(out) as m:
        assert m.manifest.has_depth_sigma
        assert (m.frames.has_depth_sigma == m.frames.has_depth).all()
        sigma, depth = m.depth_sigma(3), m.depth(3)
        assert np.isfinite(sigma[depth.valid]).all() and np.isnan(sigma[~depth.valid]).all()
        assert 0.001 <= np.nanmedian(sigma) <= 0.08


def _agreement_at_half_size(small: Path, exact: Path) -> tuple[float, np.ndarray]:
    """:func:`_agreement` of a map stored at half the size (grids 32x24) against the exact
    map's 64x48 grids, each small cell against the median of its 2x2 exact cells."""
    valid, errors = [], []
    with open_map(small) as a, open_map(exact) as b:
        for i in range(len(a)):
            camera = a.cameras[str(a.frames.camera_id[i])]
            assert (camera.width, camera.height) == (256, 192)
            depth = a.depth(i)
            if depth is None:
                valid.append(0.0)
                continue
            # the grid is an eighth of the stored image, as sfmap densify would make it
            assert (depth.camera.width, depth.camera.height) == (32, 24)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # blocks of no truth
                truth = np.nanmedian(b.depth(i).metres.reshape(24, 2, 32, 2), axis=(1, 3))
            both = depth.valid & np.isfinite(truth)
            valid.append(depth.valid.mean())
            errors.append(np.abs(depth.metres[both] - truth[both]) / truth[both])
    return float(np.mean(valid)), np.concatenate(errors)


def test_build_posed_depth_of_smaller_stored_images_is_estimated_at_the_stored_size(
        street, tmp_path):
    first = _first_frames(street, tmp_path / "first", 8)
    out, swept_only = tmp_path / "small.sfmap.h5", tmp_path / "swept.sfmap.h5"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        summary = build(first, out, datum=Datum.local(), depth="posed", max_side=256)
        build(first, swept_only, datum=Datum.local(), depth="posed", max_side=256,
              posed_depth=DensifySettings(fill=FillSettings(views=0)))
    assert summary.frames_with_depth >= 6
    valid, error = _agreement_at_half_size(out, street.parent / "exact.sfmap.h5")
    assert valid > 0.3 and np.median(error) < 0.05
    # build runs densify's second pass too: the neighbours' cells fill some of the sweep's
    # gaps (few at this size: the fill's windows are 7x7 pixels of a 128 px working image)
    swept_valid, swept_error = _agreement_at_half_size(swept_only,
                                                       street.parent / "exact.sfmap.h5")
    assert valid > swept_valid
    assert np.mean(error > 0.1) < np.mean(swept_error > 0.1) + 0.02


def test_build_posed_depth_keeps_a_colmap_models_points_where_the_sweep_finds_none(
        street, tmp_path):
    colmap = write_colmap_model(_first_frames(street, tmp_path / "first", 6),
                                tmp_path / "colmap", points=60)
    sparse, posed = tmp_path / "sparse.sfmap.h5", tmp_path / "posed.sfmap.h5"
    build(colmap, sparse, datum=Datum.local())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        build(colmap, posed, datum=Datum.local(), depth="posed")
    with open_map(sparse) as a, open_map(posed) as b:
        assert list(a.frames.frame_id) == list(b.frames.frame_id)
        for i in range(len(a)):
            points, dense = a.depth(i), b.depth(i)
            assert points.valid.any() and dense.valid.sum() > 5 * points.valid.sum()
            assert not (points.valid & ~dense.valid).any()  # every point's cell has a depth


@pytest.mark.parametrize("suffix", [".sfmap.h5", ".sfmap.zip"])
def test_densify_a_colmap_import_fills_the_grid(street, tmp_path, suffix):
    # the first 10 frames of the street; the zip (through the command line) the first 8
    session = _first_frames(street, tmp_path / "first", 10 if suffix == ".sfmap.h5" else 8)
    colmap = write_colmap_model(session, tmp_path / "colmap", points=60)
    imported = tmp_path / f"imported{suffix}"
    build(colmap, imported, datum=Datum.local())
    before = hashlib.sha256(imported.read_bytes()).hexdigest()
    out = tmp_path / f"dense{suffix}"
    if suffix == ".sfmap.h5":
        summary = densify_map(imported, out).to_dict()
    else:  # its report; one confirming neighbour, a plane step the street never needs and
        # no second pass (nor its growth)
        ok = runner.invoke(app, ["densify", str(imported), "-o", str(out), "--json",
                                 "--confirming", "1", "--max-plane-step", "3",
                                 "--fill-views", "0", "--grow-rounds", "0"])
        assert ok.exit_code == 0, ok.output
        summary = json.loads(ok.stdout)
    assert hashlib.sha256(imported.read_bytes()).hexdigest() == before  # input untouched
    assert summary["frames_densified"] == summary["frames"] > 0
    assert summary["valid_fraction_before"] < 0.05 < 0.3 < summary["valid_fraction_after"]
    if suffix == ".sfmap.h5":  # the neighbours fill a share of the cells the sweep left,
        # and the frames' own cells grow into some more
        assert 0.01 < summary["filled_fraction"] < summary["valid_fraction_after"]
        assert 0 < summary["grown_fraction"] < summary["filled_fraction"]
    else:
        assert summary["filled_fraction"] == summary["grown_fraction"] == 0
    valid, error = _agreement(out, street.parent / "exact.sfmap.h5")
    assert valid == pytest.approx(summary["valid_fraction_after"])
    assert np.median(error) < 0.05
    assert validate(out, check_blobs=True).valid
    with open_map(imported) as a, open_map(out) as b:
        assert list(a.frames.frame_id) == list(b.frames.frame_id)
        assert all(a.image_bytes(i) == b.image_bytes(i) for i in range(len(a)))
        assert b.provenance[-1].operation == "densify"
        confirming = b.provenance[-1].parameters["min_confirming"]
        assert confirming == (1 if suffix == ".sfmap.zip" else 2)  # a sequence: two
        assert not b.provenance[-1].result["photo_set"]
        assert b.provenance[-1].result["neighbour_angle_deg"] < 1
        step = b.provenance[-1].parameters["max_plane_step_px"]
        assert step == (3.0 if suffix == ".sfmap.zip" else 2.0)
        fill = b.provenance[-1].parameters["fill"]
        assert (fill["views"], fill["grow_rounds"]) == ((0, 0) if suffix == ".sfmap.zip"
                                                        else (16, 4))
        assert b.frames.has_depth_sigma.all()


def test_densify_cli_refuses_clobbering(street, tmp_path):
    """(Its --json report: test_densify_a_colmap_import_fills_the_grid[.sfmap.zip].)"""
    colmap = write_colmap_model(street, tmp_path / "colmap", points=60)
    imported = tmp_path / "imported.sfmap.h5"
    build(colmap, imported, datum=Datum.local())
    out = tmp_path / "dense.sfmap.zip"
    out.write_bytes(b"an earlier output")
    again = runner.invoke(app, ["densify", str(imported), "-o", str(out)])
    assert again.exit_code == 2 and "exists" in again.output
    same = runner.invoke(app, ["densify", str(imported), "-o", str(imported), "--overwrite"])
    assert same.exit_code == 2 and "same file" in same.output
    (tmp_path / "junk.sfmap.h5").write_bytes(b"not a map")
    junk = subprocess.run([sys.executable, "-m", "sfmap_tools.cli.app", "densify",
                           str(tmp_path / "junk.sfmap.h5"), "-o", str(tmp_path / "x.sfmap.h5")],
                          capture_output=True, text=True)
    assert junk.returncode == 2 and "not an sfmap file" in junk.stderr
    assert "Traceback" not in junk.stderr and not (tmp_path / "x.sfmap.h5").exists()
    assert out.read_bytes() == b"an earlier output"


def test_densify_without_usable_neighbours_keeps_the_old_depth(street, tmp_path):
    colmap = write_colmap_model(street, tmp_path / "colmap", points=60)
    imported = tmp_path / "imported.sfmap.h5"
    build(colmap, imported, datum=Datum.local())
    # No neighbour is within 0.1 degrees of triangulation angle: every frame keeps its depth
    # (and, without the second pass, gets no cell carried over from the others').
    summary = densify_map(imported, tmp_path / "same.sfmap.h5",
                          settings=DensifySettings(max_angle_deg=0.1, min_angle_deg=0.05,
                                                   fill=FillSettings(views=0)))
    assert summary.frames_densified == 0
    assert sum(summary.without_depth.values()) == summary.frames
    with open_map(imported) as a, open_map(tmp_path / "same.sfmap.h5") as b:
        assert all(a.depth_bytes(i) == b.depth_bytes(i) for i in range(len(a)))
        assert not b.manifest.has_depth_sigma


def test_lift_reports_the_largest_sigma_of_the_cells_it_interpolates():
    grid = CAMERA.scaled("grid", 32, 24)
    depth = np.full((24, 32), 10.0)
    sigma = np.full((24, 32), 0.01)
    sigma[:, 16:] = 0.2
    pixels = np.array([[40.0, 96.0], [131.0, 96.0], [200.0, 96.0]], np.float32)
    _, valid, spread = lift(pixels, CAMERA, depth, grid, sigma=sigma)
    assert valid.all()
    np.testing.assert_allclose(spread, [0.01, 0.2, 0.2])
    _, _, unknown = lift(pixels, CAMERA, depth, grid)
    assert np.isnan(unknown).all()


def _first_frames(session: Path, out: Path, frames: int) -> Path:
    """A copy of the synthetic session folder with only its first ``frames`` (hard links)."""
    shutil.copytree(session, out, ignore=shutil.ignore_patterns("images", "depth"))
    listed = (session / "images.txt").read_text().splitlines()[:frames]
    (out / "images.txt").write_text("\n".join(listed) + "\n")
    for folder, suffix in (("images", ".jpg"), ("depth", ".png")):
        (out / folder).mkdir()
        for line in listed:
            name = Path(line.split()[1]).stem + suffix
            os.link(session / folder / name, out / folder / name)
    return out


def _as_fisheye(session: Path, out: Path) -> Path:
    """The synthetic session seen through an OPENCV_FISHEYE camera: every image and exact
    depth resampled through the fisheye's rays (same camera centre and axes)."""
    fisheye = Camera(camera_id="fish", model="OPENCV_FISHEYE", width=512, height=384,
                     params=(300.0, 300.0, 255.5, 191.5, 0.08, -0.02, 0.004, 0.0))
    shutil.copytree(session, out, ignore=shutil.ignore_patterns("images", "depth"))
    (out / "images").mkdir()
    (out / "depth").mkdir()
    u, v = np.meshgrid(np.arange(512, dtype=np.float64), np.arange(384, dtype=np.float64))
    rays = fisheye.normalised_rays(np.column_stack([u.ravel(), v.ravel()]))
    f, cx, cy = 0.7 * 512, 255.5, 191.5  # the synthetic pinhole (SynthConfig.camera)
    map_x = (rays[:, 0] * f + cx).reshape(384, 512).astype(np.float32)
    map_y = (rays[:, 1] * f + cy).reshape(384, 512).astype(np.float32)
    for image in sorted((session / "images").iterdir()):
        pixels = cv2.imread(str(image))
        cv2.imwrite(str(out / "images" / image.name),
                    cv2.remap(pixels, map_x, map_y, cv2.INTER_LINEAR),
                    [cv2.IMWRITE_JPEG_QUALITY, 92])
        depth = cv2.imread(str(session / "depth" / f"{image.stem}.png"), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(out / "depth" / f"{image.stem}.png"),
                    cv2.remap(depth, map_x, map_y, cv2.INTER_NEAREST))
    camera = {"camera_id": "fish", "model": "OPENCV_FISHEYE", "width": 512, "height": 384,
              "params": list(fisheye.params)}
    (out / "camera.json").write_text(json.dumps(camera))
    return out


def test_build_posed_depth_through_a_fisheye_camera(street, tmp_path):
    fisheye = _as_fisheye(_first_frames(street, tmp_path / "first", 10), tmp_path / "fisheye")
    exact, posed = tmp_path / "exact.sfmap.zip", tmp_path / "posed.sfmap.zip"
    build(fisheye, exact, datum=Datum.local())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        summary = build(fisheye, posed, datum=Datum.local(), depth="posed")
    assert summary.frames_with_depth >= 0.8 * summary.frames_written
    valid, error = _agreement(posed, exact)
    exact_valid, _ = _agreement(exact, exact)  # part of the fisheye view has no source pixels
    assert valid > 0.4 * exact_valid
    assert np.median(error) < 0.03
    with open_map(posed) as m:
        assert m.cameras["fish"].model == "OPENCV_FISHEYE"


def test_depth_sigma_survives_convert_merge_and_subset(tmp_path):
    from sfmap_format.convert import convert
    from sfmap_tools.curate.merge import sparsify_map
    from sfmap_tools.query.frames import FrameQuery, subset

    source = Path(__file__).resolve().parents[1] / "spec" / "conformance" / "valid" \
        / "depth_sigma.sfmap.zip"
    h5 = convert(source, tmp_path / "s.sfmap.h5")
    kept = sparsify_map(h5, tmp_path / "k.sfmap.zip", xi=0.99)
    part = subset(h5, tmp_path / "p.sfmap.h5", FrameQuery(sessions=("s0",), limit=2))
    with open_map(source) as a:
        for path in (h5, tmp_path / "k.sfmap.zip", tmp_path / "p.sfmap.h5"):
            with open_map(path) as b:
                assert b.manifest.has_depth_sigma, path
                for i in range(len(b)):
                    frame = b.frame(i).frame_id
                    assert b.depth_sigma_bytes(i) == a.depth_sigma_bytes(frame), (path, frame)
            assert validate(path, check_blobs=True).valid
    assert kept.frames_out >= 1 and part.frames_out == 2
