"""Photo sets (unordered photos, wide baselines): scene points from pose-guided feature
matches, sparse depth that the localizer lifts, and pooled PnP; end to end on a real
Meshroom capture (25 iPhone photos around a sculpture) from ../shared."""

import csv
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from sfmap_format import Camera, Datum, open_map, validate
from sfmap_format.convert import copy_frames, writer_like
from sfmap_tools.build import build
from sfmap_tools.cli.app import app
from sfmap_tools.depth.densify import DenseDepth, DensifySettings, FramePoses
from sfmap_tools.depth.fill import FillSettings, GridDepth, fill_from_neighbours
from sfmap_tools.depth.grids import DepthSamples, grid_camera
from sfmap_tools.depth.planesweep import View, sweep_travel, working_camera, working_view
from sfmap_tools.depth.tracks import matched_depth_points, sift_features
from sfmap_tools.localize import Localizer, LocalizerConfig, LocalizerError
from sfmap_tools.localize.geometry import lift

#: The tests sharing the capture fixture run on one pytest-xdist worker (built once).
pytestmark = pytest.mark.xdist_group("photo-set")

runner = CliRunner()
CAMERA = Camera.pinhole("cam", 640, 480, 500.0, 500.0, 319.5, 239.5)
WALL_Z = 5.0
BIRD = Path(__file__).resolve().parents[2] / "shared" / "data" / "formats" / "meshroom_sfm" \
    / "reconstruction"


def _poster(seed: int = 3, size: int = 800) -> np.ndarray:
    """A grey texture of random shapes at several scales (corners and blobs for SIFT)."""
    rng = np.random.default_rng(seed)
    image = np.full((size, size), 128, np.uint8)
    for _ in range(700):
        x, y = (int(v) for v in rng.integers(0, size, 2))
        r = int(rng.integers(3, 30))
        shade = int(rng.integers(0, 256))
        if rng.random() < 0.5:
            cv2.circle(image, (x, y), r, shade, -1)
        else:
            cv2.rectangle(image, (x, y), (x + r, y + int(rng.integers(3, 30))), shade, -1)
    return image


def _view_of_wall(poster: np.ndarray, T_world_cam: np.ndarray,
                  camera: Camera = CAMERA) -> np.ndarray:
    """The image of the poster on the plane z = WALL_Z (x in [-4, 4], y in [-4, 4])."""
    T_cam_world = np.linalg.inv(T_world_cam)
    R, t = T_cam_world[:3, :3], T_cam_world[:3, 3]
    size = poster.shape[0]
    to_plane = np.array([[8 / size, 0, -4], [0, 8 / size, -4], [0, 0, 1]])  # poster px -> x, y
    H = camera.K @ np.column_stack([R[:, 0], R[:, 1], R[:, 2] * WALL_Z + t]) @ to_plane
    return cv2.warpPerspective(poster, H, (camera.width, camera.height), borderValue=128)


def _turned_towards_wall(x: float, yaw_deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T[0, 3] = x
    return T


def test_matched_points_recover_a_wall_seen_from_a_wide_baseline():
    """Two photos 20 degrees apart: pose-guided matching gives the wall's depth and
    sigmas (the real photo set below is where tracking fails and matching does not)."""
    poster = _poster()
    T_a, T_b = np.eye(4), _turned_towards_wall(1.8, -20.0)
    a, b = _view_of_wall(poster, T_a), _view_of_wall(poster, T_b)
    matched = matched_depth_points(sift_features(a), T_a, [(sift_features(b), T_b, CAMERA)],
                                   CAMERA)
    assert len(matched.points) > 150
    error = np.abs(matched.points[:, 2] - WALL_Z) / WALL_Z
    assert np.median(error) < 0.005 and np.mean(error > 0.05) < 0.02
    # relative sigma of a two-view point at ~20 degrees of parallax, 0.5 px at f = 500
    assert np.all((matched.sigma > 0.0005) & (matched.sigma < 0.01))


def test_matched_points_refuse_matches_the_poses_contradict():
    """The same photos with the second one's pose pitched 3 degrees (its matches move across
    the epipolar lines): nothing triangulates."""
    poster = _poster()
    T_a, T_b = np.eye(4), _turned_towards_wall(1.8, -20.0)
    a, b = _view_of_wall(poster, T_a), _view_of_wall(poster, T_b)
    pitch = np.eye(4)
    pitch[1:3, 1:3] = [[np.cos(0.05), -np.sin(0.05)], [np.sin(0.05), np.cos(0.05)]]
    wrong = T_b @ pitch
    matched = matched_depth_points(sift_features(a), T_a, [(sift_features(b), wrong, CAMERA)],
                                   CAMERA)
    assert len(matched.points) < 10


def test_anchor_points_fill_only_the_cells_dense_points_leave_empty():
    grid = CAMERA.scaled("grid", 8, 6)
    ray = CAMERA.normalised_rays(np.array([[40.0, 40.0], [600.0, 440.0]]))
    dense = np.column_stack([ray[:1], [[1.0]]]).repeat(3, axis=0) * 4.0  # 3 points at z = 4
    anchors = np.column_stack([ray, np.ones((2, 1))]) * np.array([[7.0], [9.0]])
    samples = DepthSamples(dense, np.full(3, 0.01), min_samples=2, anchors=anchors,
                           anchor_sigma=np.array([0.03, 0.04]))
    depth, sigma = samples.to_grid(grid)
    assert np.isfinite(depth).sum() == 2
    assert depth[0, 0] == pytest.approx(4.0) and sigma[0, 0] == pytest.approx(0.01)
    assert depth[5, 7] == pytest.approx(9.0) and sigma[5, 7] == pytest.approx(0.04)


def test_lift_takes_an_isolated_valid_cell_and_refuses_a_depth_edge():
    grid = CAMERA.scaled("grid", 80, 60)
    depth = np.full((60, 80), np.nan)
    depth[10, 10] = 6.0                        # a lone triangulated point's cell
    depth[30:32, 30:32] = [[5.0, 5.0], [5.0, 9.0]]
    depth[40:42, 40:42] = [[4.0, 4.0], [4.0, np.nan]]
    pixels = np.array([[10 * 8 + 3.5, 10 * 8 + 3.5],    # inside the lone cell
                       [20 * 8 + 3.5, 20 * 8 + 3.5],    # in an empty cell
                       [31 * 8 - 0.6, 31 * 8 - 0.6],    # amid four valid cells, one far off
                       [41 * 8 - 2.5, 41 * 8 - 2.5]],   # amid three valid cells
                      np.float32)
    points, valid, _ = lift(pixels, CAMERA, depth, grid)
    assert valid.tolist() == [True, False, False, True]
    assert points[0, 2] == pytest.approx(6.0) and points[3, 2] == pytest.approx(4.0)


@pytest.fixture(scope="module")
def bird(tmp_path_factory) -> dict[str, object]:
    """The capture imported without depth (640 px), its even photos as a map, densified and
    described through the command line; the odd photos as queries with the source's poses."""
    if not BIRD.is_dir():
        pytest.skip(f"{BIRD} absent (../shared/data/formats/meshroom_sfm)")
    root = tmp_path_factory.mktemp("bird")
    photos, half = root / "photos.sfmap.h5", root / "half.sfmap.h5"
    build(BIRD, photos, datum=Datum.local(), depth="none", max_side=640)
    queries = root / "queries"
    queries.mkdir()
    with open_map(photos) as sfmap:
        order = np.argsort(sfmap.frames.timestamp_ns, kind="stable")
        with writer_like(sfmap, half, keep_identity=False) as writer:
            copy_frames(sfmap, writer, sorted(order[0::2].tolist()))
        centres = sfmap.frames.T_world_cam[:, :3, 3]
        truth = {}
        for k, i in enumerate(order[1::2]):
            name = f"{k:06d}.jpg"
            cv2.imwrite(str(queries / name), cv2.cvtColor(sfmap.image(i), cv2.COLOR_RGB2BGR))
            truth[name] = (str(sfmap.frames.frame_id[i]), sfmap.frames.T_world_cam[i])
    for command in (["densify", str(half), "-o", str(root / "dense.sfmap.h5")],
                    ["describe", str(root / "dense.sfmap.h5"), "-o", str(root / "map.sfmap.h5"),
                     "--dim", "64"]):
        done = runner.invoke(app, command)
        assert done.exit_code == 0, done.output
    return {"root": root, "queries": queries, "truth": truth,
            "extent": float(np.linalg.norm(centres.max(axis=0) - centres.min(axis=0)))}


def test_a_photo_set_gets_depth_for_every_photo(bird):
    with open_map(bird["root"] / "half.sfmap.h5") as before:
        assert not before.frames.has_depth.any()
    dense = bird["root"] / "dense.sfmap.h5"
    with open_map(dense) as sfmap:
        assert sfmap.frames.has_depth.all()  # before the matched points: 0 of 13
        valid = [float(sfmap.depth(i).valid.mean()) for i in range(len(sfmap))]
        assert min(valid) > 0.003 and np.mean(valid) > 0.02
        # photos 10-40 degrees apart are a photo set: one confirming neighbour, recorded
        densify = sfmap.provenance[-1]
        assert densify.parameters["min_confirming"] == 1
        assert densify.parameters["photo_set_confirming"] is None
        assert densify.result["photo_set"] and densify.result["neighbour_angle_deg"] > 10
    assert validate(dense, check_blobs=True).valid


def _localize_queries(bird, *options: str) -> tuple[int, int]:
    """``sfmap localize`` of the query photos against the half map: how many are right (ok
    and within 5 % of the extent) and how many of the ``ok`` poses come from the candidates'
    matches pooled."""
    out = bird["root"] / "fixes.csv"
    done = runner.invoke(app, ["localize", str(bird["root"] / "map.sfmap.h5"), "--images",
                               str(bird["queries"]), "--retrieval", "single", "--fgo", "1",
                               "-o", str(out), "--overwrite", *options])
    assert done.exit_code == 0, done.output
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == len(bird["truth"]) == 12
    right, pooled = 0, 0
    for row in rows:
        _, T = bird["truth"][Path(row["image"]).name]
        if row["status"] != "ok":
            assert "PnP inliers" in row["detail"] or "too few for PnP" in row["detail"]
            continue
        pooled += "frames pooled" in row["detail"]
        position = np.array([float(row[k]) for k in ("t_x", "t_y", "t_z")])
        close = np.linalg.norm(position - T[:3, 3]) <= 0.05 * bird["extent"]
        right += close
    return right, pooled


def test_a_photo_set_localizes_its_other_half(bird):
    right, pooled = _localize_queries(bird)
    # the first photos' Meshroom poses disagree with their images (their matches fit another
    # relative pose): those queries fail (see benchmarks/RESULTS.md, "Photo sets")
    assert right >= 8
    # a photo's pose comes from the matches of all its candidate map frames pooled
    assert pooled >= right
    # SIFT at the stored size and with a lower contrast threshold: more features, more right
    tuned, _ = _localize_queries(bird, "--feature-scale", "1", "--sift-contrast", "0.02")
    assert tuned >= max(right, 10)


def test_a_photo_pose_is_the_consensus_of_its_candidate_frames(bird):
    """A photo's pose comes from the matches of all its candidate map frames pooled
    (``photo_pool``), so a pose that one frame's few inliers give alone must agree with what
    the others see. With the first frame's pose instead, one query here is three times the
    tolerance off (17 inliers against one map frame; benchmarks/RESULTS.md)."""
    found_by: dict[bool, tuple[int, int, int]] = {}
    for pool in (False, True):
        config = LocalizerConfig(retrieval="single", fgo_window=1, photo_pool=pool)
        right = wrong = pooled = 0
        with Localizer.from_map(bird["root"] / "map.sfmap.h5", config) as localizer:
            for k, (name, (_, T)) in enumerate(sorted(bird["truth"].items())):
                image = cv2.cvtColor(cv2.imread(str(bird["queries"] / name)),
                                     cv2.COLOR_BGR2RGB)
                found = localizer.localize(image, k)
                if found.status != "ok":
                    continue
                said = re.search(r"matches of (\d+) frames pooled \((\d+|none) of them",
                                 found.detail)
                if said:
                    pooled += 1
                    assert said.group(2) == "none" or int(said.group(2)) <= int(said.group(1))
                close = np.linalg.norm(found.T_world_cam[:3, 3] - T[:3, 3]) \
                    <= 0.05 * bird["extent"]
                right, wrong = right + close, wrong + (not close)
        found_by[pool] = right, wrong, pooled
    assert found_by[False][1] >= 1  # the first frame's pose: an ok that is wrong
    right, wrong, pooled = found_by[True]
    assert wrong == 0 and right >= found_by[False][0] and pooled == right


def test_a_photo_tries_more_map_frames_than_a_stream(bird):
    """A query without odometry tries ``photo_match_candidates`` map frames before pooling
    their matches, a stream's query ``match_candidates``: each photo of a photo set sees part
    of the query's view (the fruit set: 8 of 13 right with 3, 10 with 6)."""
    tried: dict[str, list[int]] = {"photo": [], "stream": []}
    config = LocalizerConfig(retrieval="single", fgo_window=1, match_candidates=2,
                             photo_match_candidates=5, weak_texture_features=0)
    with Localizer.from_map(bird["root"] / "map.sfmap.h5", config) as localizer:
        for k, name in enumerate(sorted(bird["truth"])):
            image = cv2.cvtColor(cv2.imread(str(bird["queries"] / name)), cv2.COLOR_BGR2RGB)
            for kind, odometry in (("photo", None), ("stream", np.eye(4))):
                localizer.track.window.clear()
                found = localizer.localize(image, k, odometry)
                pooled = re.search(r"(\d+) frames pooled", found.detail)
                if pooled:
                    tried[kind].append(int(pooled.group(1)))
    assert tried["photo"] and tried["stream"]  # some queries need the pool either way
    assert set(tried["stream"]) == {2}
    # more for a photo, up to the map frames facing within 45 degrees (3 here)
    assert 2 < max(tried["photo"]) <= 5
    with pytest.raises(LocalizerError, match="photo_match_candidates must be at least 1"):
        Localizer.from_map(bird["root"] / "map.sfmap.h5",
                           LocalizerConfig(photo_match_candidates=0))


def test_large_photos_far_apart_are_swept_at_a_width_their_planes_resolve():
    """Three 1920x1440 photos of the wall, 2.4 m apart and turned towards it: at the grid's
    working width (960) the 128 planes lie 4-5 px apart and miss most window matches (2.8 %
    of the cells, measured with ``max_plane_step_px`` unbounded, at four times the time), so
    the sweep runs narrower, where the median pixel moves at most 2 px between planes."""
    camera = CAMERA.scaled("big", 1920, 1440)
    grid = grid_camera(camera, 8)
    poster = _poster(size=2400)
    poses = [_turned_towards_wall(x, yaw) for x, yaw in ((-2.4, 25.0), (0.0, 0.0),
                                                         (2.4, -25.0))]
    photos = [_view_of_wall(poster, T, camera) for T in poses]
    settings = DensifySettings()
    dense = DenseDepth(FramePoses(np.stack(poses), [camera] * 3), photos.__getitem__,
                       [grid] * 3, settings=settings)
    samples = dense.estimate(1)
    swept = dense._sweep(1)
    assert swept.result is not None and swept.sweep_range is not None
    width = swept.result.camera.width
    assert dense._width(1) == 960 and settings.min_width <= width < 960
    others = [(working_camera(camera, width), poses[j]) for j in swept.neighbours]
    step = sweep_travel(swept.result.camera, poses[1], others, swept.sweep_range.near,
                        swept.sweep_range.far) / (settings.sweep.max_planes - 1)
    assert 1.5 < step <= settings.max_plane_step_px + 0.05
    depth, _ = samples.to_grid(grid)
    assert np.isfinite(depth).mean() > 0.08
    error = np.abs(samples.points[:, 2] - WALL_Z) / WALL_Z
    assert np.median(error) < 0.005 and np.mean(error > 0.05) < 0.01


def _wall_grid(T_world_cam: np.ndarray, grid: Camera) -> np.ndarray:
    """Exact z of the wall z = WALL_Z in each cell of ``grid`` seen from ``T_world_cam``."""
    u, v = np.meshgrid(np.arange(grid.width), np.arange(grid.height))
    rays = np.stack([(u - grid.principal_point[0]) / grid.focal[0],
                     (v - grid.principal_point[1]) / grid.focal[1], np.ones(u.shape)], -1)
    R, centre = T_world_cam[:3, :3], T_world_cam[:3, 3]
    return (WALL_Z - centre[2]) / (rays @ R.T)[..., 2]


def _three_views_of_the_wall(settings: FillSettings
                             ) -> tuple[Camera, list[np.ndarray], list[View], list[np.ndarray]]:
    """Poses, working views and exact grids of three cameras turned towards the poster."""
    poster = _poster()
    poses = [_turned_towards_wall(x, yaw) for x, yaw in ((0.0, 0.0), (-1.2, 12.0),
                                                          (1.2, -12.0))]
    grid = grid_camera(CAMERA)
    views = [working_view(_view_of_wall(poster, T), CAMERA, T,
                          grid.width * settings.oversample) for T in poses]
    return grid, poses, views, [_wall_grid(T, grid) for T in poses]


def test_empty_cells_are_filled_from_neighbours_only_where_the_image_confirms_them():
    settings = FillSettings(grow_rounds=0)  # the neighbours' cells alone
    grid, poses, views, truths = _three_views_of_the_wall(settings)
    hole = np.zeros(truths[0].shape, bool)
    hole[15:45, 20:60] = True  # what the frame's own sweep left empty
    target = GridDepth(np.where(hole, np.nan, truths[0]), np.full(hole.shape, 0.01), grid,
                       poses[0])

    def neighbour(k: int, scale: float = 1.0) -> tuple[GridDepth, View]:
        return GridDepth(truths[k] * scale, np.full(hole.shape, 0.02), grid, poses[k]), views[k]

    found = fill_from_neighbours(target, views[0], [neighbour(1), neighbour(2)], settings)
    assert (found.filled & ~hole).sum() == 0  # cells with a depth are kept as they are
    assert found.filled[hole].mean() > 0.45  # half the windows lie inside a flat shape
    error = np.abs(found.depth[found.filled] - truths[0][found.filled]) / truths[0][found.filled]
    assert error.max() < 0.02
    assert np.allclose(found.sigma[found.filled], 0.02)
    # a neighbour whose cells put the wall 20 % farther agrees with itself, not with the
    # images: nothing is filled from it
    wrong = fill_from_neighbours(target, views[0], [neighbour(1, 1.2)], settings)
    assert wrong.filled.mean() < 0.01
    # without enough parallax a correlation confirms any depth: a neighbour beside the
    # frame (1 mm away) fills nothing, right or wrong
    twin = _turned_towards_wall(0.001, 0.0)
    beside = (GridDepth(_wall_grid(twin, grid), np.full(hole.shape, 0.02), grid, twin),
              working_view(_view_of_wall(_poster(), twin), CAMERA, twin,
                           grid.width * settings.oversample))
    assert not fill_from_neighbours(target, views[0], [beside], settings).filled.any()


def test_cells_grow_into_a_hole_no_neighbour_measured_where_two_images_confirm_them():
    settings = FillSettings()
    grid, poses, views, truths = _three_views_of_the_wall(settings)
    hole = np.zeros(truths[0].shape, bool)
    hole[15:45, 20:60] = True
    target = GridDepth(np.where(hole, np.nan, truths[0]), np.full(hole.shape, 0.01), grid,
                       poses[0])
    unmeasured = [(GridDepth(np.full(hole.shape, np.nan), np.full(hole.shape, np.nan), grid,
                             poses[k]), views[k]) for k in (1, 2)]
    found = fill_from_neighbours(target, views[0], unmeasured, settings)
    assert (found.filled & ~hole).sum() == 0
    # four rounds reach at most four cells in from the hole's edge (41 % of the hole)
    inner = np.zeros(hole.shape, bool)
    inner[15 + 4:45 - 4, 20 + 4:60 - 4] = True
    assert not found.filled[inner].any()
    assert found.filled[hole].mean() > 0.1  # flat shapes stop it too
    error = np.abs(found.depth[found.filled] - truths[0][found.filled]) / truths[0][found.filled]
    assert np.median(error) < 0.01 and error.max() < 0.1
    # the sigma of the cell grown from, but no less than the check's bracket allows (4 %)
    assert np.allclose(found.sigma[found.filled], FillSettings().agreement / 2)
    # one image cannot confirm a grown cell: nothing grows with a single neighbour
    alone = fill_from_neighbours(target, views[0], unmeasured[:1], settings)
    assert not alone.filled.any()
    # a frame whose cells are all 20 % too far grows them only where the images agree
    # with the wrong depth, which they hardly do
    wrong = GridDepth(np.where(hole, np.nan, truths[0] * 1.2), target.sigma, grid, poses[0])
    assert fill_from_neighbours(wrong, views[0], unmeasured, settings).filled[hole].mean() < 0.02
