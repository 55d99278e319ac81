"""The localizer end to end on a synthetic two-session street, and its failure statuses."""

import csv
import inspect
import json
import shutil

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from sfmap_format import Datum
from sfmap_format.geodesy import rebase_enu
from sfmap_format.pose import pose_matrix, quat_xyzw_to_wxyz
from sfmap_tools.build import build
from sfmap_tools.cli.app import app
from sfmap_tools.curate.merge import sparsify_map
from sfmap_tools.describe.descriptor_sets import describe_map
from sfmap_tools.localize import (
    STATUSES,
    Localizer,
    LocalizerConfig,
    LocalizerError,
    open_localizer,
)
from sfmap_tools.localize.localizer import LocalizerWarning
from sfmap_tools.synth import SynthConfig, generate

from .conftest import write_test_map

#: Tests sharing this module's fixtures run on one pytest-xdist worker (built once).
pytestmark = pytest.mark.xdist_group("xfeat-models")

runner = CliRunner()
CONFIG = SynthConfig(length_m=80, sessions=2, width=256, height=192, rate_hz=2.0, seed=9,
                     overlap_shift=0.3, gnss_sigma_h_m=0.05, gnss_sigma_v_m=0.1,
                     gnss_outlier_rate=0.0)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """Session A (with its true poses, so that the test measures the localizer, not the
    geo-referencing) as a sparse, described map; session B as queries with odometry."""
    root = tmp_path_factory.mktemp("loc")
    described = generate(root / "scene", CONFIG)
    origin = tuple(described["datum"][k] for k in ("origin_lat_deg", "origin_lon_deg",
                                                   "origin_height_m"))
    mapping = root / "scene" / "session-a"
    shutil.copy(mapping / "groundtruth.txt", mapping / "poses.txt")
    build(mapping, root / "a.sfmap.h5", datum=Datum(origin_lat_deg=origin[0],
                                                    origin_lon_deg=origin[1],
                                                    origin_height_m=origin[2]))
    sparsify_map(root / "a.sfmap.h5", root / "sparse.sfmap.h5", xi=0.5)
    describe_map(root / "sparse.sfmap.h5", root / "map.sfmap.h5", dim=64)
    return root, origin


def _queries(root):
    folder = root / "scene" / "session-b"
    odometry = np.loadtxt(folder / "poses.txt")
    truth = np.loadtxt(folder / "groundtruth.txt")
    names = [line.split()[1] for line in (folder / "images.txt").read_text().splitlines()]
    for row, gt, name in zip(odometry, truth, names):
        image = cv2.cvtColor(cv2.imread(str(folder / name)), cv2.COLOR_BGR2RGB)
        yield image, int(row[0] * 1e9), pose_matrix(row[1:4], quat_xyzw_to_wxyz(row[4:8])), gt


def _run(root, origin, config, map_name="map.sfmap.h5", odometry=True):
    errors = []
    with Localizer.from_map(root / map_name, config) as localizer:
        for image, stamp, motion, gt in _queries(root):
            result = localizer.localize(image, stamp, motion if odometry else None)
            assert result.status in STATUSES
            truth, _ = rebase_enu(gt[None, 1:4], np.eye(3)[None], origin,
                                  localizer.map.datum.origin)
            if np.linalg.norm(localizer.index.centres - truth[0], axis=1).min() > 5:
                continue  # the query is off the map's road
            if result.T_world_cam is None:
                errors.append(np.inf)
            else:
                errors.append(np.linalg.norm(result.T_world_cam[:2, 3] - truth[0, :2]))
                assert result.lat_deg is not None and 0 <= result.heading_deg < 360
    return np.array(errors)


def test_multi_frame_localization_is_available_and_beats_single_frame(scene):
    root, origin = scene
    single = _run(root, origin, LocalizerConfig(retrieval="single", fgo_window=1))
    multi = _run(root, origin, LocalizerConfig(retrieval="sas", fgo_window=10))
    assert len(multi) >= 15
    availability_single = np.mean(single < 0.5)
    availability_multi = np.mean(multi < 0.5)
    # On this small scene (16 queries on the map's road, the first two before any history):
    # 1.0 with SAS + FGO(10) and single-frame alike (0.81 and 0.44 before lone depth cells
    # were lifted and the candidates' matches pooled, issue 26); the factor graph is more
    # accurate (median 0.037 against 0.062 m). benchmarks/loc_bench.py measures the issue's
    # target on a longer scene.
    assert availability_multi >= 0.75
    assert availability_multi >= availability_single
    assert np.median(multi[np.isfinite(multi)]) < 0.2
    assert np.median(multi[np.isfinite(multi)]) < np.median(single[np.isfinite(single)])


def test_xfeat_features_localize_as_well_as_sift(scene, xfeat_models):
    """The exported XFeat ONNX model as the localizer's local features (map frames and
    queries alike); retrieval stays SIFT VLAD, so only matching changes."""
    root, origin = scene
    config = LocalizerConfig(retrieval="sas", fgo_window=10, features="xfeat",
                             model_dir=str(xfeat_models))
    xfeat = _run(root, origin, config)
    assert len(xfeat) >= 15
    # Measured: 0.88 of the on-road queries within 0.5 m (SIFT: 0.81).
    assert np.mean(xfeat < 0.5) >= 0.75
    assert np.median(xfeat[np.isfinite(xfeat)]) < 0.2


def test_vlad_over_xfeat_describes_queries_from_the_matching_features(
        scene, xfeat_models, xfeat_small_models, monkeypatch, tmp_path):
    """describe --local xfeat: VLAD of XFeat descriptors, the model's identity in the card; the
    localizer then describes a query from the features it matches (one network pass), which
    gives exactly what describing the image anew gives."""
    root, origin = scene
    monkeypatch.setenv("SFMAP_MODEL_DIR", str(xfeat_models))
    described = tmp_path / "xfeat-vlad.sfmap.h5"
    describe_map(root / "sparse.sfmap.h5", described, dim=64, local="xfeat")
    image = next(_queries(root))[0]
    with Localizer.from_map(described, LocalizerConfig(features="xfeat")) as localizer:
        card = localizer.map.descriptor_sets["vlad-xfeat"].card
        assert card.name == "vlad-xfeat"
        assert card.preprocessing["local_model"] == localizer.extractor.identity
        assert localizer.model.shares(localizer.extractor)
        assert localizer.model.extractor is localizer.extractor   # one ONNX session, not two
        shared = localizer.model.describe_features(localizer.extractor.extract(image).descriptors)
        np.testing.assert_allclose(shared, localizer.model.describe(image), atol=1e-6)
    with Localizer.from_map(described) as sift_localizer:           # SIFT matching, VLAD XFeat
        assert not sift_localizer.model.shares(sift_localizer.extractor)
    shutil.copy(described, root / "map-xfeat.sfmap.h5")
    errors = _run(root, origin, LocalizerConfig(features="xfeat"), "map-xfeat.sfmap.h5")
    assert np.mean(errors < 0.5) >= 0.75
    # A second XFeat version (another input size) registered beside the first: a bare name is
    # ambiguous, NAME@VERSION is not, and the map's set still finds the very model it used.
    two = tmp_path / "two-versions"
    shutil.copytree(xfeat_models, two)
    for exported in xfeat_small_models.iterdir():
        shutil.copy(exported, two)
    with pytest.raises(LocalizerError, match="several versions of 'xfeat'.*xfeat@0.1.4-k2048-"):
        Localizer.from_map(described, LocalizerConfig(features="xfeat", model_dir=str(two)))
    pinned = LocalizerConfig(features="xfeat@0.1.4-k2048-256x192", model_dir=str(two))
    with Localizer.from_map(described, pinned) as localizer:
        assert localizer.model.shares(localizer.extractor)
    small = LocalizerConfig(features="xfeat@0.1.4-k2048-128x96", model_dir=str(two))
    with Localizer.from_map(described, small) as localizer:     # matching with the other one
        assert not localizer.model.shares(localizer.extractor)
    monkeypatch.setenv("SFMAP_MODEL_DIR", str(tmp_path / "no-models"))
    with pytest.raises(LocalizerError, match="vlad-xfeat.*no registered 'xfeat' is xfeat-"):
        Localizer.from_map(described)


def test_lighterglue_matcher_localizes_xfeat_queries(scene, xfeat_models):
    """XFeat features matched by the exported LighterGlue instead of mutual nearest
    neighbours; a matcher made for other features is refused by name."""
    root, origin = scene
    errors = _run(root, origin, LocalizerConfig(features="xfeat", matcher="lighterglue",
                                                max_features=512,
                                                model_dir=str(xfeat_models)))
    assert np.mean(errors < 0.5) >= 0.75
    assert np.median(errors[np.isfinite(errors)]) < 0.2
    with pytest.raises(LocalizerError, match="matches xfeat features; the localizer's "
                                             "features are sift"):
        Localizer.from_map(root / "map.sfmap.h5", LocalizerConfig(
            matcher="lighterglue", model_dir=str(xfeat_models)))


def test_a_lower_ransac_cap_keeps_the_fixes(scene):
    """ransac_iterations reaches OpenCV's RANSAC: with 200 the multi-frame fixes stay."""
    root, origin = scene
    errors = _run(root, origin, LocalizerConfig(retrieval="sas", fgo_window=10,
                                                ransac_iterations=200))
    assert np.mean(errors < 0.5) >= 0.75
    with pytest.raises(LocalizerError, match="ransac_iterations must be at least 1"):
        Localizer.from_map(root / "map.sfmap.h5", LocalizerConfig(ransac_iterations=0))


def test_a_missing_or_wrong_kind_feature_model_is_a_clear_error(scene, xfeat_models,
                                                                tmp_path):
    root, _ = scene
    with pytest.raises(LocalizerError, match="local features 'xfeat'.*no model 'xfeat'"):
        Localizer.from_map(root / "map.sfmap.h5", LocalizerConfig(
            features="xfeat", model_dir=str(tmp_path / "empty")))
    with pytest.raises(LocalizerError, match="is a global model, not local-features"):
        Localizer.from_map(root / "map.sfmap.h5", LocalizerConfig(
            features="xfeat-gem", model_dir=str(xfeat_models)))


def test_features_of_a_smaller_image_and_prefetched_map_frames_keep_the_fixes(scene):
    """feature_max_side extracts query and map features from a scaled image (keypoints back in
    full-size pixels); the prefetch thread computes map frames' features ahead and stops
    with the localizer."""
    import threading

    root, origin = scene
    full = _run(root, origin, LocalizerConfig(fgo_window=10, feature_max_side=None,
                                              feature_scale=1.0, prefetch=0))
    scaled = _run(root, origin, LocalizerConfig(fgo_window=10, feature_max_side=248,
                                                prefetch=3))
    # On this 256 px scene features of a smaller image lose fixes (0.81 -> 0.50 within 0.5 m
    # at 248 px: later frames are carried further by odometry); the localizer keeps images
    # under 384 px at full size by default, and loc_bench measures the real sizes.
    assert np.mean(full < 0.5) >= 0.75 and np.mean(scaled < 0.5) >= 0.45
    assert np.median(scaled[np.isfinite(scaled)]) < 0.25
    assert not [t for t in threading.enumerate() if t.name.startswith("sfmap-prefetch")]
    image = next(_queries(root))[0]
    with Localizer.from_map(root / "map.sfmap.h5", LocalizerConfig(feature_max_side=128)) \
            as localizer:
        features, scale = localizer._extract(image)  # scaled, in full-size pixels
        assert scale == 0.5
        assert features.keypoints[:, 0].max() > 200 and features.keypoints[:, 1].max() > 130
        assert (features.keypoints >= -0.5).all()
        assert features.keypoints[:, 0].max() < 256 and features.keypoints[:, 1].max() < 192
    # a query whose features give no pose and number fewer than weak_texture_features is
    # matched again, extracted at full size and a lower SIFT contrast, against map frames
    # extracted the same way where theirs are as few (photos try as many map frames as a
    # stream here, and take the first pose, so that only the retry differs)
    photos = {"retrieval": "single", "fgo_window": 1, "feature_max_side": 128,
              "photo_match_candidates": LocalizerConfig.match_candidates,
              "photo_pool": False}
    plain = _run(root, origin, LocalizerConfig(**photos, weak_texture_features=0),
                 odometry=False)
    retried = _run(root, origin, LocalizerConfig(**photos), odometry=False)
    assert np.mean(retried < 0.5) > np.mean(plain < 0.5) + 0.1
    # a stream (with odometry) is not retried: it propagates and keeps its time budget
    stream = _run(root, origin, LocalizerConfig(**photos))
    assert np.mean(stream < 0.5) == np.mean(plain < 0.5)
    # an image giving fewer features than weak_texture_features is extracted again at full
    # size and a lower SIFT contrast (for a query that gave no pose); one giving enough is not
    few = len(features.keypoints)
    for threshold, again in ((few + 1, True), (few, False)):
        with Localizer.from_map(root / "map.sfmap.h5", LocalizerConfig(
                feature_max_side=128, weak_texture_features=threshold)) as localizer:
            found, scale = localizer._again_if_weak(image, features, 0.5)
            assert (scale, len(found.keypoints) > few) == ((1.0, True) if again else (0.5, False))
    with pytest.raises(LocalizerError, match="feature_max_side must be at least 64"):
        Localizer.from_map(root / "map.sfmap.h5", LocalizerConfig(feature_max_side=32))
    with pytest.raises(LocalizerError, match="feature_scale must be in"):
        Localizer.from_map(root / "map.sfmap.h5", LocalizerConfig(feature_scale=0.0))


def test_pycolmap_peer_solves_the_same_correspondences(scene):
    """pycolmap's absolute pose (the accuracy benchmark's peer) on the localizer's own
    matches lands where OpenCV's PnP does."""
    pytest.importorskip("pycolmap", reason="the peer needs pycolmap (dev extra)")
    root, origin = scene
    opencv = _run(root, origin, LocalizerConfig(retrieval="sas", fgo_window=1,
                                                pnp_solver="opencv"))
    peer = _run(root, origin, LocalizerConfig(retrieval="sas", fgo_window=1,
                                              pnp_solver="pycolmap"))
    both = np.isfinite(opencv) & np.isfinite(peer)
    assert both.sum() >= 6              # single-frame PnP fixes on this small scene: 7 of 16
    assert np.median(np.abs(opencv[both] - peer[both])) < 0.05
    assert np.median(peer[both]) < 0.15
    usac = _run(root, origin, LocalizerConfig(retrieval="sas", fgo_window=1, pnp_solver="usac"))
    agree = np.isfinite(opencv) & np.isfinite(usac)
    assert agree.sum() >= 6 and np.median(np.abs(opencv[agree] - usac[agree])) < 0.05
    with pytest.raises(LocalizerError, match="pnp_solver must be one of usac, opencv, pycolmap"):
        Localizer.from_map(root / "map.sfmap.h5", LocalizerConfig(pnp_solver="epnp"))


def test_failures_are_statuses_or_clear_errors(scene, tmp_path):
    root, _ = scene
    with Localizer.from_map(root / "map.sfmap.h5") as localizer:
        wrong = localizer.localize(np.zeros((10, 10, 3), np.uint8), 0)
        assert wrong.status == "bad_image" and wrong.T_world_cam is None
        blank = localizer.localize(np.zeros((192, 256, 3), np.uint8), 1)
        assert blank.status == "too_few_matches" and blank.T_world_cam is None
    with pytest.raises(LocalizerError, match="no usable descriptor set.*sfmap describe"):
        Localizer.from_map(root / "sparse.sfmap.h5")
    other_model = write_test_map(tmp_path / "other.sfmap.h5")
    with pytest.raises(LocalizerError, match="test-desc"):
        Localizer.from_map(other_model, LocalizerConfig(descriptor_set="test"))
    no_depth = write_test_map(tmp_path / "flat.sfmap.h5", with_depth=False)
    with pytest.raises(LocalizerError, match="no frame has depth"):
        Localizer.from_map(no_depth)


def test_two_localizers_in_one_process_keep_their_own_state(scene):
    root, _ = scene
    first = Localizer.from_map(root / "map.sfmap.h5")
    second = Localizer.from_map(root / "map.sfmap.h5", LocalizerConfig(retrieval="single"))
    queries = list(_queries(root))[:3]
    for image, stamp, odometry, _ in queries:
        first.localize(image, stamp, odometry)
    image, stamp, _, _ = queries[0]
    alone = second.localize(image, stamp)  # no history of the other localizer leaks in
    assert alone.retrieval_method == "single"
    assert len(second.track.history) == 1 and len(first.track.history) >= 1
    first.close()
    second.close()


def test_cli_writes_one_row_per_query(scene, tmp_path):
    root, _ = scene
    folder = root / "scene" / "session-b"
    out = tmp_path / "results.csv"
    result = runner.invoke(app, ["localize", str(root / "map.sfmap.h5"), "--images",
                                 str(folder / "images"), "--odometry", str(folder / "poses.txt"),
                                 "-o", str(out), "--geojson", str(tmp_path / "r.geojson"),
                                 "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == summary["queries"] == len(list((folder / "images").iterdir()))
    assert {"image", "status", "lat_deg", "retrieved_frame_id", "ms_total"} <= set(rows[0])
    assert summary["statuses"].get("ok", 0) > 0
    ok = [r for r in rows if r["status"] == "ok"]
    assert all(r["lat_deg"] and r["q_w"] for r in ok)
    # the GeoJSON holds a point per row with a position, where the row puts it
    geo = json.loads((tmp_path / "r.geojson").read_text())
    placed = [r for r in rows if r["lat_deg"]]
    assert geo["type"] == "FeatureCollection" and len(geo["features"]) == len(placed) >= len(ok)
    for feature, row in zip(geo["features"], placed):
        assert feature["properties"]["image"] == row["image"]
        lon, lat, _ = feature["geometry"]["coordinates"]
        assert (lat, lon) == pytest.approx((float(row["lat_deg"]), float(row["lon_deg"])))
    missing = runner.invoke(app, ["localize", str(root / "map.sfmap.h5"), "--images",
                                  str(tmp_path / "none"), "-o", str(tmp_path / "x.csv")])
    assert missing.exit_code == 2 and not (tmp_path / "x.csv").exists()


def test_a_window_that_loses_every_visual_fix_reports_no_pose(scene):
    root, _ = scene
    queries = list(_queries(root))
    blank = np.zeros_like(queries[0][0])
    statuses = []
    with Localizer.from_map(root / "map.sfmap.h5", LocalizerConfig(fgo_window=2)) as localizer:
        for k, (image, stamp, odometry, _) in enumerate(queries[4:10]):
            result = localizer.localize(image if k == 0 else blank, stamp, odometry)
            statuses.append(result.status)
            assert (result.T_world_cam is None) == (result.status not in ("ok", "propagated"))
    assert statuses[0] == "ok" and statuses[1] == "propagated"
    assert statuses[-1] == "too_few_matches"  # odometry alone never carries the pose for long


def test_query_history_keeps_frames_two_metres_apart(scene):
    from sfmap_tools.localize.localizer import _Query

    root, _ = scene
    with Localizer.from_map(root / "map.sfmap.h5", LocalizerConfig(sas_length=10)) as loc:
        for k in range(12):
            odometry = np.eye(4)
            odometry[2, 3] = 1.6 * k  # 1.6 m steps, closer than the 2 m spacing
            loc._remember(loc.track, _Query(np.zeros(4, np.float32), odometry, None))
        positions = [q.odometry[2, 3] for q in loc.track.history]
    assert positions[-1] == pytest.approx(1.6 * 11)  # the newest query is always kept
    assert np.all(np.diff(positions[:-1]) >= 2.0)
    assert len(positions) >= 5


def test_factor_graph_recovers_poses_from_perturbed_starts():
    from sfmap_format import Camera
    from sfmap_tools.localize.fgo import WindowFrame, optimise_window

    rng = np.random.default_rng(0)
    camera = Camera.pinhole("q", 320, 240, 200.0, 200.0, 159.5, 119.5)
    truth, frames = [], []
    map_pose = np.eye(4)
    for k in range(4):
        T = np.eye(4)
        T[:3, 3] = [0.3 * k, 0.0, 1.0 * k]  # moving forward, a little sideways
        truth.append(T)
    landmarks = rng.uniform([-5, -3, 8], [5, 3, 20], (40, 3))  # world = map camera frame
    for k, T in enumerate(truth):
        cam = (landmarks - T[:3, 3]) @ T[:3, :3]
        pixels = cam[:, :2] / cam[:, 2:] * 200.0 + [159.5, 119.5]
        start = T.copy()
        start[:3, 3] += rng.normal(0, 0.05, 3)  # PnP-sized errors: the graph refines them
        frames.append(WindowFrame(start, T.copy(), camera,
                                  (pixels + rng.normal(0, 0.3, pixels.shape)).astype(np.float32),
                                  landmarks.copy(), np.repeat(map_pose[None], 40, axis=0)))
    # Exact landmarks: a tight depth prior (a loose one lets depths absorb pose errors).
    solution = optimise_window(frames, depth_sigma=0.005, max_evaluations=20)
    assert solution.converged
    before = [np.linalg.norm(f.T_world_cam[:3, 3] - T[:3, 3]) for f, T in zip(frames, truth)]
    after = [np.linalg.norm(e[:3, 3] - T[:3, 3]) for e, T in zip(solution.poses, truth)]
    assert max(after) < 0.02 and sum(after) < sum(before)
    assert np.all(np.linalg.eigvalsh(solution.covariance) > 0)


def test_query_of_another_size_scales_the_map_camera_or_refuses(scene, tmp_path):
    from sfmap_tools.localize import LocalizerWarning

    root, origin = scene
    queries = list(_queries(root))[:6]
    with Localizer.from_map(root / "map.sfmap.h5", LocalizerConfig(retrieval="single")) as loc:
        with pytest.warns(LocalizerWarning, match="264x198.*scaled to the query size"):
            results = [loc.localize(cv2.resize(image, (264, 198)), stamp)
                       for image, stamp, _, _ in queries]
        assert sum(r.status == "ok" for r in results) >= 4
        square = loc.localize(cv2.resize(queries[0][0], (256, 256)), 0)
        assert square.status == "bad_image"
        assert "256x256" in square.detail and "256x192" in square.detail
        assert "--camera" in square.detail
    folder = tmp_path / "square"
    folder.mkdir()
    for k, (image, _, _, _) in enumerate(queries[:3]):
        cv2.imwrite(str(folder / f"{k:06d}.png"), cv2.resize(image, (256, 256)))
    out = tmp_path / "new" / "folder" / "results.csv"  # a missing folder is created
    result = runner.invoke(app, ["localize", str(root / "map.sfmap.h5"), "--images",
                                 str(folder), "-o", str(out), "--retrieval", "single"])
    assert result.exit_code == 1
    assert "none of the 3 queries was localized" in result.output
    assert "--camera" in result.output and out.is_file()


def test_sas_without_odometry_says_it_runs_single_frame(scene):
    from sfmap_tools.localize import LocalizerWarning

    root, _ = scene
    image, stamp, _, _ = next(_queries(root))
    with Localizer.from_map(root / "map.sfmap.h5") as localizer:
        with pytest.warns(LocalizerWarning, match="'sas' needs odometry"):
            result = localizer.localize(image, stamp)
    assert result.retrieval_method == "single"


def test_model_input_of_another_aspect_and_a_second_extraction_are_warned(scene, xfeat_models):
    from sfmap_tools.localize import LocalizerWarning

    root, _ = scene
    config = LocalizerConfig(features="xfeat", model_dir=str(xfeat_models), retrieval="single")
    with pytest.warns(LocalizerWarning, match="two extractions per query"):
        localizer = Localizer.from_map(root / "map.sfmap.h5", config)  # a vlad-rootsift set
    with localizer:
        image = next(_queries(root))[0]
        wide = cv2.resize(image, (256, 96))
        camera = localizer.default_camera.resized(256, 96)
        with pytest.warns(LocalizerWarning, match="exported at 256x192; 256x96 queries are "
                                                  "stretched"):
            localizer.localize(wide, 0, camera=camera)


def test_malformed_query_inputs_are_statuses_or_clear_errors(scene):
    root, _ = scene
    image, stamp, odometry, _ = next(_queries(root))
    with Localizer.from_map(root / "map.sfmap.h5", LocalizerConfig(retrieval="single",
                                                                   max_pixels=256 * 192)) as loc:
        grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)[..., None]  # (H, W, 1) is grey
        assert loc.localize(grey, stamp).status in ("ok", "too_few_matches")
        for bad in (np.zeros((192, 256, 2), np.uint8), np.zeros((192, 256, 5), np.uint8),
                    np.zeros((192, 256, 3), np.float32), np.zeros((400, 600, 3), np.uint8)):
            result = loc.localize(bad, stamp)
            assert result.status == "bad_image" and result.detail
        for odo in (np.full((4, 4), np.nan), np.eye(3), np.zeros((4, 4))):
            with pytest.raises(LocalizerError, match="finite 4 x 4 rigid"):
                loc.localize(image, stamp, odo)


def test_a_tile_set_localizes_like_its_map_across_tile_borders(scene, tmp_path, monkeypatch):
    """The map split into 15 m tiles: the same statuses and poses query by query, with the
    window of open tiles handed over along the street and the history kept."""
    from sfmap_tools.localize.tiles import TiledLocalizer
    from sfmap_tools.tiles.write import tile_maps

    root, origin = scene
    manifest = tmp_path / "street.sfmap-tiles.json"
    tile_maps([root / "map.sfmap.h5"], manifest, size_m=15, halo_m=5)
    config = LocalizerConfig(retrieval="sas", fgo_window=10)
    whole, tiled, windows = [], [], []
    with Localizer.from_map(root / "map.sfmap.h5", config) as localizer:
        whole = [localizer.localize(image, stamp, odometry)
                 for image, stamp, odometry, _ in _queries(root)]
    # one call serves a map file and a tile set alike (what open_localizer returns): the same
    # parameters in the same order; a map file, searched whole, takes a prior and checks it
    assert inspect.signature(TiledLocalizer.localize) == inspect.signature(Localizer.localize)
    image, stamp, odometry, _ = next(_queries(root))
    with Localizer.from_map(root / "map.sfmap.h5", config) as localizer:
        placed = localizer.localize(image, stamp, odometry, None, 1, prior=(0.0, 0.0, 10.0))
        assert placed.status == whole[0].status
        if placed.T_world_cam is not None:
            np.testing.assert_allclose(placed.T_world_cam, whole[0].T_world_cam, atol=1e-9)
        with pytest.raises(LocalizerError, match="prior"):
            localizer.localize(image, stamp, odometry, prior=(95.0, 0.0, 10.0))
    with open_localizer(manifest, config) as localizer:
        assert isinstance(localizer, TiledLocalizer)
        localizer.window_m = 8.0  # at most 2 x 2 of the 15 m tiles: borders are crossed
        for image, stamp, odometry, _ in _queries(root):
            tiled.append(localizer.localize(image, stamp, odometry))
            windows.append(localizer.window_tiles)
            assert len(localizer.open_tiles) <= localizer.max_open_tiles
    handovers = sum(a != b for a, b in zip(windows, windows[1:]))
    assert handovers >= 3
    assert [r.status for r in tiled] == [r.status for r in whole]
    assert sum(r.status == "ok" for r in tiled) >= 5
    for a, b in zip(whole, tiled):
        if a.T_world_cam is not None:
            np.testing.assert_allclose(a.T_world_cam, b.T_world_cam, atol=1e-6)
            assert a.retrieved_frame_id == b.retrieved_frame_id
    # A prior places the first query without the coarse index; the CLI takes it.
    first = next(_queries(root))
    lat, lon = whole[2].lat_deg, whole[2].lon_deg
    with TiledLocalizer.open(manifest, config, max_open_tiles=4, window_m=5.0) as localizer:
        localizer.localize(first[0], first[1], first[2], prior=(lat, lon, 10.0))
        assert localizer._coarse is None and len(localizer.open_tiles) <= 4
        # priors that overflowed or ran for minutes (issue 25) are refused at once
        for bad in ((lat, lon, float("inf")), (lat, lon, 1e9), (95.0, lon, 10.0),
                    (lat, lon, float("nan"))):
            with pytest.raises(LocalizerError, match="prior"):
                localizer.localize(first[0], first[1], first[2], prior=bad)
        # a wide prior over the set opens its tiles up to max_open_tiles, found from the
        # tile list rather than from the grid cells around the position
        with pytest.raises(LocalizerError, match="max_open_tiles"):
            localizer.localize(first[0], first[1], first[2], prior=(lat, lon, 90_000.0))
    from sfmap_tools.localize import tiles as tiled_module

    monkeypatch.setattr(tiled_module, "MAX_COARSE_TILES", 1)  # as a 150,000-tile set would be
    with TiledLocalizer.open(manifest, config) as localizer:
        with pytest.warns(LocalizerWarning, match="needs a prior"):
            result = localizer.localize(first[0], first[1], first[2])
        assert result.status in STATUSES  # a status, not an error that ends the run
        assert localizer.open_tiles == [localizer.tileset.tiles[0].key]  # nothing else read
    folder = root / "scene" / "session-b"
    out = tmp_path / "results.csv"
    ran = runner.invoke(app, ["localize", str(manifest), "--images", str(folder / "images"),
                              "--odometry", str(folder / "poses.txt"), "-o", str(out),
                              "--prior", f"{lat},{lon},20", "--json"])
    assert ran.exit_code == 0, ran.output
    assert json.loads(ran.output)["statuses"].get("ok", 0) >= 5
    bad = runner.invoke(app, ["localize", str(root / "map.sfmap.h5"), "--images",
                              str(folder / "images"), "-o", str(tmp_path / "r2.csv"),
                              "--prior", f"{lat},{lon},20"])
    assert bad.exit_code == 2 and "tile sets" in bad.output


def test_a_remote_tile_set_is_fetched_into_a_verified_cache(scene, tmp_path):
    """Served over HTTP with byte ranges: the same fixes as the local set, tiles downloaded
    once (a warm cache fetches nothing), a dropped connection is a clear error that leaves no
    cache entry and resumes, a tile that does not match its digest is refused."""
    from sfmap_format.errors import IntegrityError
    from sfmap_format.remote import RemoteError, RemoteTiles
    from sfmap_format.tiles import TileSet
    from sfmap_tools.localize.tiles import TiledLocalizer
    from sfmap_tools.tiles.write import tile_maps

    from .http_helpers import serve

    root, _ = scene
    published = tmp_path / "www"
    manifest = published / "street.sfmap-tiles.json"
    tile_maps([root / "map.sfmap.h5"], manifest, size_m=15, halo_m=5)
    queries = list(_queries(root))[:8]
    config = LocalizerConfig(retrieval="sas", fgo_window=10)
    with open_localizer(manifest, config) as localizer:
        local = [localizer.localize(im, t, o).status for im, t, o, _ in queries]
    cache = tmp_path / "cache"
    with serve(published) as (server, base):
        url = base + manifest.name
        with TiledLocalizer.open(url, config, cache_dir=cache) as localizer:
            remote = [localizer.localize(im, t, o).status for im, t, o, _ in queries]
            cold = localizer.bytes_downloaded
        assert remote == local and cold > 0
        cached = sorted(p.name for p in cache.iterdir())
        assert cached and all(not p.endswith(".part") for p in cached)
        with TiledLocalizer.open(url, config, cache_dir=cache) as localizer:
            for im, t, o, _ in queries:
                localizer.localize(im, t, o)
            assert localizer.bytes_downloaded == 0
        tile = TileSet.read(url).tiles[0]
        fresh = RemoteTiles(url, tmp_path / "fresh", chunk_bytes=4096)
        server.drop_after = 1000
        with pytest.raises(RemoteError, match="connection lost after .* resume"):
            fresh.local_path(tile.path, tile.sha256)
        assert [p.suffix for p in (tmp_path / "fresh").iterdir()] == [".part"]
        server.drop_after = None
        path = fresh.local_path(tile.path, tile.sha256)
        assert path.read_bytes() == (published / tile.path).read_bytes()
        wrong = RemoteTiles(url, tmp_path / "wrong")
        with pytest.raises(IntegrityError, match="SHA-256"):
            wrong.local_path(tile.path, "0" * 64)
        assert list((tmp_path / "wrong").iterdir()) == []
        with pytest.raises(RemoteError, match="HTTP 404"):
            RemoteTiles(base + "missing.sfmap-tiles.json", tmp_path / "x").local_path(
                "nothing.sfmap.h5", "0" * 64)
    with pytest.raises(LocalizerError, match="cannot connect"):
        TiledLocalizer.open(url, config, cache_dir=cache)
    # the same set on an object store (fsspec's memory:// here; s3:// reads the same way)
    fsspec = pytest.importorskip("fsspec")
    store, key = fsspec.filesystem("memory"), f"/loc-{tmp_path.name}"
    for path in published.rglob("*"):
        if path.is_file():
            store.pipe_file(f"{key}/{path.relative_to(published).as_posix()}",
                            path.read_bytes())
    try:
        with TiledLocalizer.open(f"memory://{key}/{manifest.name}", config,
                                 cache_dir=tmp_path / "store-cache") as localizer:
            stored = [localizer.localize(im, t, o).status for im, t, o, _ in queries]
            assert stored == local and localizer.bytes_downloaded > 0
    finally:
        store.rm(key, recursive=True)


def test_describe_like_reuses_a_sets_parameters_so_new_drives_merge_into_a_tile_set(
        scene, tmp_path):
    from sfmap_format import open_map
    from sfmap_tools.tiles.update import update_tileset
    from sfmap_tools.tiles.write import TilingError, tile_maps

    root, _ = scene
    again = tmp_path / "again.sfmap.h5"
    describe_map(root / "sparse.sfmap.h5", again, like=root / "map.sfmap.h5")
    with open_map(root / "map.sfmap.h5") as fitted, open_map(again) as copied:
        (name, info), = fitted.descriptor_sets.items()
        assert copied.descriptor_sets[name] == info
        for key, value in fitted.descriptor_params(name).items():
            np.testing.assert_array_equal(copied.descriptor_params(name)[key], value)
        np.testing.assert_allclose(np.asarray(copied.descriptors(name), np.float32),
                                   np.asarray(fitted.descriptors(name), np.float32), atol=1e-3)
    manifest = tmp_path / "street.sfmap-tiles.json"
    tile_maps([root / "map.sfmap.h5"], manifest, size_m=40, halo_m=20)
    drive = tmp_path / "drive-b.sfmap.h5"
    build(root / "scene" / "session-b", tmp_path / "b.sfmap.h5",
          datum=Datum(origin_lat_deg=scene[1][0], origin_lon_deg=scene[1][1],
                      origin_height_m=scene[1][2]))
    with pytest.raises(TilingError, match="--like"):
        update_tileset(manifest, [tmp_path / "b.sfmap.h5"])  # not described
    ran = runner.invoke(app, ["describe", str(tmp_path / "b.sfmap.h5"), "--like",
                              str(manifest), "-o", str(drive)])
    assert ran.exit_code == 0, ran.output
    result = update_tileset(manifest, [drive], policy="freshness")
    assert result.tiles_written and result.sessions["session-b"].kept > 0
    with open_localizer(manifest) as localizer:  # every tile still has the set
        for tile in localizer.tileset.tiles:
            with open_map(manifest.parent / tile.path) as sfmap:
                assert list(sfmap.descriptor_sets) == [name]
    with pytest.warns(DeprecationWarning, match="open_localizer"):  # the old way, one version
        with Localizer.from_map(manifest) as localizer:
            assert type(localizer).__name__ == "TiledLocalizer"


def test_an_avif_map_localizes_and_an_undecodable_codec_is_refused_at_open(scene, monkeypatch):
    from PIL import features

    from sfmap_tools.common.recode import RecodeOptions, recode_map

    root, origin = scene
    recode_map(root / "map.sfmap.h5", root / "map-avif.sfmap.h5", RecodeOptions(codec="avif"),
               overwrite=True)
    errors = _run(root, origin, LocalizerConfig(retrieval="sas", fgo_window=10),
                  map_name="map-avif.sfmap.h5")
    assert np.mean(errors < 0.5) >= 0.75  # as the JPEG map (test above)
    real_check = features.check
    monkeypatch.setattr(features, "check", lambda name: name != "avif" and real_check(name))
    with pytest.raises(LocalizerError, match="AVIF, which this installation cannot decode.*"
                                             "--codec jpeg"):
        Localizer.from_map(root / "map-avif.sfmap.h5")
