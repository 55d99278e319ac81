"""``sfmap query`` / ``sfmap subset`` and their API: every filter alone and combined against brute
force on generated maps, local and geodetic maps, an image query, subsets on both encodings."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from sfmap_format import (
    Camera,
    Datum,
    DescriptorSetInfo,
    Frame,
    MapWriter,
    ModelCard,
    Session,
    open_map,
    validate,
)
from sfmap_format.codecs import depth_to_counts, encode_depth_png, encode_jpeg
from sfmap_format.geodesy import enu2geodetic
from sfmap_format.pose import matrix_to_quat_wxyz
from sfmap_tools.cli.app import app
from sfmap_tools.query.frames import (
    FrameQuery,
    QueryError,
    ScoreFilter,
    headings_deg,
    parse_score,
    parse_time,
    query,
    subset,
)

#: Tests sharing this module's fixtures run on one pytest-xdist worker (built once).
pytestmark = pytest.mark.xdist_group("query-maps")

runner = CliRunner()
CAMERA = Camera.pinhole("cam", 32, 24, 30.0, 30.0, 15.5, 11.5)
GRID = CAMERA.scaled("cam-depth", 4, 3)
ORIGIN = (48.8566, 2.3522, 35.0)
CARD = ModelCard(name="query-test", version="1", dim=8, weights_sha256="0" * 64)
T0 = 1_780_300_800 * 10**9  # 2026-06-01T08:00:00Z


def _random_map(path: Path, datum: Datum, frames: int = 300, seed: int = 0,
                prefix: str = "f") -> Path:
    """Frames at random places (500 m square), heights, headings, times, sessions, scores."""
    rng = np.random.default_rng(seed)
    sessions = [Session(session_id=f"drive-{k}") for k in range(3)]
    image = encode_jpeg(np.full((24, 32, 3), 128, np.uint8))
    depth = encode_depth_png(depth_to_counts(np.full((3, 4), 5.0)))
    with MapWriter(path, datum=datum, cameras=[CAMERA, GRID], sessions=sessions,
                   overwrite=True) as writer:
        writer.add_descriptor_set(DescriptorSetInfo(name="d", card=CARD))
        for i in range(frames):
            yaw = rng.uniform(0, 2 * np.pi)  # camera z axis: (sin yaw, cos yaw, 0) in ENU
            R = np.column_stack([[np.cos(yaw), -np.sin(yaw), 0], [0, 0, -1],
                                 [np.sin(yaw), np.cos(yaw), 0]])
            row = rng.normal(size=8)
            scores = {"freshness": float(rng.integers(0, 4))}
            if i % 7:
                scores["uncertainty"] = float(rng.uniform(0, 2))
            writer.add_frame(Frame(
                frame_id=f"{prefix}{i:04d}", session_id=f"drive-{i % 3}", camera_id="cam",
                timestamp_ns=T0 + int(rng.integers(0, 86_400)) * 10**9, time_system="UTC",
                t_world_cam=np.array([*rng.uniform(-250, 250, 2), rng.uniform(-5, 5)]),
                q_world_cam=matrix_to_quat_wxyz(R), scores=scores,
                depth_camera_id="cam-depth", depth_unit_m=0.01),
                image=image, depth=depth, descriptors={"d": row / np.linalg.norm(row)})
    return path


@pytest.fixture(scope="module")
def geodetic(tmp_path_factory) -> Path:
    return _random_map(tmp_path_factory.mktemp("q") / "geo.sfmap.h5",
                       Datum(origin_lat_deg=ORIGIN[0], origin_lon_deg=ORIGIN[1],
                             origin_height_m=ORIGIN[2]))


@pytest.fixture(scope="module")
def local(tmp_path_factory) -> Path:
    return _random_map(tmp_path_factory.mktemp("q") / "local.sfmap.zip", Datum.local("metric"))


def _ids(sfmap, indices) -> list[str]:
    return [str(sfmap.frames.frame_id[i]) for i in indices]


def test_headings_follow_the_compass():
    yaws = np.radians([0.0, 90.0, 180.0, 270.0])
    T = np.tile(np.eye(4), (4, 1, 1))
    for k, yaw in enumerate(yaws):
        T[k, :3, 2] = [np.sin(yaw), np.cos(yaw), 0]
    np.testing.assert_allclose(headings_deg(T), [0, 90, 180, 270], atol=1e-9)


def test_every_filter_alone_and_combined_matches_brute_force(geodetic):
    with open_map(geodetic) as m:
        f = m.frames
        xyz = f.t_world_cam
        lat, lon, _ = enu2geodetic(xyz, *ORIGIN)
        heading = headings_deg(f.T_world_cam)
        centre = (float(lat[17]), float(lon[17]))
        horizontal = np.hypot(*(xyz[:, :2] - xyz[17, :2]).T)
        cases = {
            "near": (FrameQuery(near=centre, radius_m=80), horizontal <= 80),
            "near-enu 3-D": (FrameQuery(near_enu=tuple(xyz[5]), radius_m=60),
                             np.linalg.norm(xyz - xyz[5], axis=1) <= 60),
            "bbox": (FrameQuery(bbox=(2.350, 48.855, 2.354, 48.858)),
                     (lon >= 2.350) & (lon <= 2.354) & (lat >= 48.855) & (lat <= 48.858)),
            "bbox-enu": (FrameQuery(bbox_enu=(-100, 0, 50, 200)),
                         (xyz[:, 0] >= -100) & (xyz[:, 0] <= 50) & (xyz[:, 1] >= 0)
                         & (xyz[:, 1] <= 200)),
            "heading across north": (FrameQuery(heading_deg=350, gate_deg=30),
                                     (heading >= 320) | (heading <= 20)),
            "sessions": (FrameQuery(sessions=("drive-0", "drive-2")),
                         np.isin(f.session_id, ["drive-0", "drive-2"])),
            "time": (FrameQuery(since_ns=T0 + 3600 * 10**9, until_ns=T0 + 7200 * 10**9),
                     (f.timestamp_ns >= T0 + 3600 * 10**9) & (f.timestamp_ns <= T0 + 7200 * 10**9)),
            "score": (FrameQuery(scores=(ScoreFilter("uncertainty", "<", 0.5),)),
                      f.scores["uncertainty"] < 0.5),  # NaN (no score) never passes
        }
        for name, (q, expected) in cases.items():
            got = query(m, q)
            assert sorted(_ids(m, got.indices)) == sorted(_ids(m, np.flatnonzero(expected))), name
            assert 0 < len(got) < len(f), name  # each filter keeps some and drops some
        since, until = T0 + 3600 * 10**9, T0 + 72_000 * 10**9
        q = FrameQuery(near=centre, radius_m=200, heading_deg=350, gate_deg=90,
                       sessions=("drive-0", "drive-2"), since_ns=since, until_ns=until,
                       scores=(ScoreFilter("uncertainty", "<", 1.5),))
        combined = (horizontal <= 200) & (np.abs((heading - 350 + 180) % 360 - 180) <= 90) \
            & np.isin(f.session_id, ["drive-0", "drive-2"]) \
            & (f.timestamp_ns >= since) & (f.timestamp_ns <= until) \
            & (f.scores["uncertainty"] < 1.5)
        got = query(m, q)
        assert len(got) > 0
        assert sorted(_ids(m, got.indices)) == sorted(_ids(m, np.flatnonzero(combined)))
        # nearest first, with the distances that matched; limit keeps the nearest
        np.testing.assert_allclose(got.distance_m, horizontal[got.indices], atol=0.05)
        assert np.all(np.diff(got.distance_m) >= 0)
        first = query(m, FrameQuery(near=centre, radius_m=200, limit=3))
        assert list(first.indices) == list(query(m, FrameQuery(near=centre,
                                                               radius_m=200)).indices[:3])


def test_local_maps_answer_in_their_own_frame_and_refuse_latitudes(local):
    with open_map(local) as m:
        xyz = m.frames.t_world_cam
        got = query(m, FrameQuery(near_enu=(10.0, -20.0), radius_m=70))
        expected = np.flatnonzero(np.hypot(xyz[:, 0] - 10, xyz[:, 1] + 20) <= 70)
        assert sorted(got.indices) == sorted(expected) and len(expected) > 0
        for bad in (FrameQuery(near=(48.85, 2.35), radius_m=10),
                    FrameQuery(bbox=(2.3, 48.8, 2.4, 48.9))):
            with pytest.raises(QueryError, match="local"):
                query(m, bad)


@pytest.mark.parametrize("bad, message", [
    (FrameQuery(near_enu=(0, 0)), "radius"),
    (FrameQuery(radius_m=5), "query point"),
    (FrameQuery(sessions=("drive-9",)), "drive-9"),
    (FrameQuery(scores=(ScoreFilter("speed", ">", 1),)), "speed"),
    (FrameQuery(since_ns=10, until_ns=5), "since"),
    (FrameQuery(bbox=(3.0, 49.0, 2.0, 48.0)), "bbox"),
    (FrameQuery(near=(91.0, 2.0), radius_m=5), "latitude"),
])
def test_bad_filters_are_clear_errors(geodetic, bad, message):
    with open_map(geodetic) as m, pytest.raises(QueryError, match=message):
        query(m, bad)


def test_score_and_time_parsing():
    assert parse_score("freshness>=2") == ScoreFilter("freshness", ">=", 2.0)
    assert parse_score("uncertainty < 0.5") == ScoreFilter("uncertainty", "<", 0.5)
    for text in ("freshness", "x>>1", "Speed>1", "a>nan"):
        with pytest.raises(QueryError):
            parse_score(text)
    assert parse_time("2026-06-01T08:00:00Z") == parse_time("2026-06-01T10:00:00+02:00")
    assert parse_time("2026-06-01T08:00:00").utcoffset().total_seconds() == 0  # UTC
    assert parse_time(str(T0 + 1)) == T0 + 1  # nanoseconds exactly
    with pytest.raises(QueryError):
        parse_time("yesterday")


@pytest.mark.parametrize("suffix", [".sfmap.h5", ".sfmap.zip"])
def test_subset_is_a_valid_map_with_the_same_blobs(geodetic, tmp_path, suffix):
    q = FrameQuery(sessions=("drive-1",), bbox_enu=(-250, -250, 0, 250))
    out = tmp_path / f"sub{suffix}"
    summary = subset(geodetic, out, q)
    assert validate(out, check_blobs=True).valid
    with open_map(geodetic) as m, open_map(out) as s:
        expected = sorted(query(m, q).indices)
        assert summary.frames_out == len(s) == len(expected) > 0
        assert list(s.frames.frame_id) == _ids(m, expected)  # file order kept
        assert list(s.sessions) == ["drive-1"]  # sessions reduced to those present
        for k, i in enumerate(expected):
            assert s.image_bytes(k) == m.image_bytes(int(i))
            assert s.depth_bytes(k) == m.depth_bytes(int(i))
            np.testing.assert_array_equal(s.descriptors("d")[k], m.descriptors("d")[int(i)])
        assert s.provenance[-1].operation == "subset"
        assert s.provenance[-1].parameters["sessions"] == ["drive-1"]
    with pytest.raises(QueryError, match="no frame"):
        subset(geodetic, tmp_path / "none.sfmap.h5", FrameQuery(sessions=("drive-1",),
                                                                bbox_enu=(900, 900, 901, 901)))
    assert not (tmp_path / "none.sfmap.h5").exists()


def test_image_query_finds_the_frame_it_was_taken_from(tmp_path):
    from sfmap_tools.describe.descriptor_sets import describe_map

    rng = np.random.default_rng(3)
    camera = Camera.pinhole("cam", 160, 120, 140.0, 140.0, 79.5, 59.5)
    images = []
    with MapWriter(tmp_path / "m.sfmap.h5", datum=Datum.local("metric"), cameras=[camera],
                   sessions=[Session(session_id="s")]) as writer:
        for i in range(16):
            noise = cv2.resize(rng.random((15, 20)).astype(np.float32), (160, 120),
                               interpolation=cv2.INTER_CUBIC)
            rgb = np.repeat((noise * 255).astype(np.uint8)[..., None], 3, axis=2)
            images.append(rgb)
            writer.add_frame(Frame(frame_id=f"f{i:02d}", session_id="s", camera_id="cam",
                                   timestamp_ns=i, time_system="unknown",
                                   t_world_cam=np.array([float(i), 0, 0]),
                                   q_world_cam=np.array([1.0, 0, 0, 0])),
                             image=encode_jpeg(rgb, quality=90))
    describe_map(tmp_path / "m.sfmap.h5", tmp_path / "d.sfmap.h5", dim=8, clusters=8)
    with open_map(tmp_path / "d.sfmap.h5") as m:
        got = query(m, FrameQuery(image=images[9], top=3))
        assert len(got) == 3 and got.indices[0] == 9
        assert got.similarity[0] > got.similarity[1] >= got.similarity[2]
        restricted = query(m, FrameQuery(image=images[9], top=3, near_enu=(2.0, 0.0),
                                         radius_m=2.5))
        assert 9 not in restricted.indices and set(restricted.indices) <= {0, 1, 2, 3, 4}
    cv2.imwrite(str(tmp_path / "q.png"), cv2.cvtColor(images[9], cv2.COLOR_RGB2BGR))
    result = runner.invoke(app, ["query", str(tmp_path / "d.sfmap.h5"), "--image",
                                 str(tmp_path / "q.png"), "--top", "1", "--json"])
    assert result.exit_code == 0, result.output
    rows = json.loads(result.stdout)
    assert rows[0]["frame_id"] == "f09" and rows[0]["similarity"] > 0.5


def test_query_cli_outputs_and_exit_codes(geodetic, local, tmp_path):
    lat, lon = ORIGIN[:2]
    ok = runner.invoke(app, ["query", str(geodetic), "--near", f"{lat},{lon}", "--radius",
                             "60", "--json"])
    assert ok.exit_code == 0, ok.output
    rows = json.loads(ok.stdout)
    assert rows and all(r["distance_m"] <= 60 for r in rows)
    assert [r["distance_m"] for r in rows] == sorted(r["distance_m"] for r in rows)
    geo = runner.invoke(app, ["query", str(geodetic), "--session", "drive-0", "--geojson"])
    collection = json.loads(geo.stdout)
    assert collection["type"] == "FeatureCollection" and len(collection["features"]) == 100
    as_csv = runner.invoke(app, ["query", str(geodetic), "--score", "freshness>2", "--csv"])
    assert as_csv.exit_code == 0 and as_csv.stdout.startswith("frame_id,")
    for args in (["--near", "1,2,3,4", "--radius", "5"], ["--session", "nope"],
                 ["--score", "freshness"], ["--since", "last week"], ["--json", "--csv"]):
        bad = runner.invoke(app, ["query", str(geodetic), *args])
        assert bad.exit_code == 2, (args, bad.output)
    local_geojson = runner.invoke(app, ["query", str(local), "--geojson"])
    assert local_geojson.exit_code == 2 and "geo-referenced" in local_geojson.output
    out = tmp_path / "s.sfmap.zip"
    made = runner.invoke(app, ["subset", str(geodetic), "--session", "drive-2", "-o", str(out),
                               "--json"])
    assert made.exit_code == 0, made.output
    assert json.loads(made.stdout)["frames_out"] == 100
    again = runner.invoke(app, ["subset", str(geodetic), "--session", "drive-2", "-o", str(out)])
    assert again.exit_code == 2 and "exists" in again.output
    empty = subprocess.run([sys.executable, "-m", "sfmap_tools.cli.app", "subset", str(geodetic),
                            "--bbox-enu", "900,900,901,901", "-o", str(tmp_path / "e.sfmap.h5")],
                           capture_output=True, text=True)
    assert empty.returncode == 2 and "no frame matches" in empty.stderr
    assert "Traceback" not in empty.stderr and not (tmp_path / "e.sfmap.h5").exists()


def test_calendar_times_are_compared_in_each_frame_time_system(tmp_path):
    """The same instant stored by a UTC session and a GPS session (GPS counts from 1980-01-06
    and 18 leap seconds ahead): a calendar-time filter finds both, raw nanoseconds do not."""
    from sfmap_tools.common.timeconv import utc_to_system_ns

    moment = parse_time("2026-06-01T08:00:30Z")
    image = encode_jpeg(np.full((24, 32, 3), 128, np.uint8))
    path = tmp_path / "t.sfmap.h5"
    with MapWriter(path, datum=Datum.local(), cameras=[CAMERA],
                   sessions=[Session(session_id="u"), Session(session_id="g")]) as writer:
        for k, (session, system) in enumerate((("u", "UTC"), ("g", "GPS"))):
            writer.add_frame(Frame(frame_id=f"f{k}", session_id=session, camera_id="cam",
                                   timestamp_ns=utc_to_system_ns(moment, system),
                                   time_system=system, t_world_cam=np.zeros(3),
                                   q_world_cam=np.array([1.0, 0, 0, 0])), image=image)
    with open_map(path) as m:
        window = FrameQuery(since_utc=parse_time("2026-06-01T08:00:00Z"),
                            until_utc=parse_time("2026-06-01T08:01:00Z"))
        assert list(query(m, window).indices) == [0, 1]
        assert list(query(m, FrameQuery(since_ns=T0, until_ns=T0 + 60 * 10**9)).indices) == [0]
    assert utc_to_system_ns(moment, "GPS") == (T0 + 30 * 10**9) - 315_964_800 * 10**9 + 18 * 10**9


def test_tileset_query_matches_querying_each_tile(tmp_path):
    from sfmap_format.tiles import index_tiles
    from sfmap_tools.query.frames import query_tileset

    paths = []
    for k, lon in enumerate((2.3522, 2.5522)):
        datum = Datum(origin_lat_deg=ORIGIN[0], origin_lon_deg=lon, origin_height_m=ORIGIN[2])
        paths.append(_random_map(tmp_path / f"t{k}.sfmap.h5", datum, frames=120, seed=k))
    tiles = tmp_path / "city.sfmap-tiles.json"
    index_tiles(paths, 11, tiles)
    near = (ORIGIN[0] + 0.001, 2.3522)
    q = FrameQuery(near=near, radius_m=150)
    hits = query_tileset(tiles, q)
    with open_map(paths[0]) as m:
        expected = query(m, q)
    assert [h.index for h in hits] == list(expected.indices) and len(hits) > 0
    assert all(h.map_path.name == "t0.sfmap.h5" for h in hits)  # the far tile is not opened
    both = query_tileset(tiles, FrameQuery(sessions=("drive-1",), limit=50))
    assert [h.map_path.name for h in both] == ["t0.sfmap.h5"] * 40 + ["t1.sfmap.h5"] * 10
    everything = query_tileset(tiles, FrameQuery(sessions=("drive-1",)))
    assert len(everything) == 80 and {h.map_path.name for h in everything} == {
        "t0.sfmap.h5", "t1.sfmap.h5"}
    with pytest.raises(QueryError, match="own frame"):
        query_tileset(tiles, FrameQuery(near_enu=(0, 0), radius_m=5))
    cli = runner.invoke(app, ["query", str(tiles), "--near", f"{near[0]},{near[1]}", "--radius",
                              "150", "--json"])
    assert cli.exit_code == 0, cli.output
    rows = json.loads(cli.stdout)
    assert [r["frame_id"] for r in rows] == _ids_of(paths[0], expected.indices)
    assert all(r["tile"] == hits[0].tile for r in rows)


def test_tileset_subset_is_one_map_in_the_first_tile_datum(tmp_path):
    from sfmap_format.tiles import index_tiles
    from sfmap_tools.query.frames import subset_tileset

    paths, positions, images = [], {}, {}
    for k, lon in enumerate((2.3522, 2.5522)):
        datum = Datum(origin_lat_deg=ORIGIN[0], origin_lon_deg=lon, origin_height_m=ORIGIN[2])
        paths.append(_random_map(tmp_path / f"t{k}.sfmap.h5", datum, frames=120, seed=k,
                                 prefix=f"t{k}-"))
        with open_map(paths[-1]) as m:
            geo = np.column_stack(enu2geodetic(m.frames.t_world_cam, *m.datum.origin))
            for i, frame_id in enumerate(m.frames.frame_id.tolist()):
                positions[frame_id], images[frame_id] = geo[i], m.image_bytes(i)
    tiles = tmp_path / "city.sfmap-tiles.json"
    index_tiles(paths, 11, tiles)
    out = tmp_path / "drive-1.sfmap.zip"
    summary = subset_tileset(tiles, out, FrameQuery(sessions=("drive-1",)))
    assert summary.frames_out == 80 and summary.frames_in == 240 and len(summary.tiles) == 2
    assert validate(out).valid
    with open_map(out) as s:
        assert s.datum.origin == (ORIGIN[0], 2.3522, ORIGIN[2])  # the first tile's
        ids = s.frames.frame_id.tolist()
        assert ids[:40] == [f"t0-{i:04d}" for i in range(1, 120, 3)] and ids[40] == "t1-0001"
        geo = np.column_stack(enu2geodetic(s.frames.t_world_cam, *s.datum.origin))
        for i, frame_id in enumerate(ids):  # same place on Earth, same bytes
            np.testing.assert_allclose(geo[i, :2], positions[frame_id][:2], atol=1e-9)
            assert abs(geo[i, 2] - positions[frame_id][2]) < 1e-3
            assert s.image_bytes(i) == images[frame_id]
        assert set(s.descriptor_sets) == {"d"} and set(s.sessions) == {"drive-1"}
        assert [i["tile"] for i in s.provenance[-1].inputs] == summary.tiles
    cli = runner.invoke(app, ["subset", str(tiles), "--bbox", "2.30,48.80,2.60,48.90", "-o",
                              str(tmp_path / "all.sfmap.h5"), "--json"])
    assert cli.exit_code == 0, cli.output
    assert json.loads(cli.stdout)["frames_out"] == 240
    clash = [_random_map(tmp_path / f"c{k}.sfmap.h5", Datum(
        origin_lat_deg=ORIGIN[0], origin_lon_deg=lon, origin_height_m=ORIGIN[2]), frames=30,
        seed=k) for k, lon in enumerate((2.3522, 2.5522))]
    index_tiles(clash, 11, tmp_path / "clash.sfmap-tiles.json")
    refused = runner.invoke(app, ["subset", str(tmp_path / "clash.sfmap-tiles.json"), "-o",
                                  str(tmp_path / "c.sfmap.h5")])
    assert refused.exit_code == 2 and "more than one tile" in refused.output
    assert not (tmp_path / "c.sfmap.h5").exists()


def _ids_of(path: Path, indices) -> list[str]:
    with open_map(path) as m:
        return _ids(m, indices)
