"""The stored spatial index (format 1.3) and lazy opening: queries through the index give the
full scan's answer, read only the rows they need, and maps without an index still work."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from sfmap_format import Camera, Datum, FormatError, Frame, MapWriter, Session, open_map, validate
from sfmap_format.codecs import encode_jpeg
from sfmap_format.geodesy import enu2geodetic
from sfmap_format.model import FORMAT_VERSION
from sfmap_format.spatial import BLOCKS, build_spatial_index, hilbert_keys
from sfmap_tools.cli.app import app
from sfmap_tools.query.frames import FrameQuery, query

#: Tests sharing this module's fixtures run on one pytest-xdist worker (built once).
pytestmark = pytest.mark.xdist_group("spatial-index-maps")

CORPUS = Path(__file__).resolve().parents[1] / "spec" / "conformance"
CAMERA = Camera.pinhole("cam", 16, 12, 15.0, 15.0, 7.5, 5.5)
ORIGIN = (35.6812, 139.7671, 40.0)
runner = CliRunner()


def _street_map(path: Path, frames: int = 4000, seed: int = 3) -> Path:
    """Frames along random streets of a 3 km square (many index blocks), file order by drive."""
    rng = np.random.default_rng(seed)
    image = encode_jpeg(np.full((12, 16), 90, np.uint8))
    datum = Datum(origin_lat_deg=ORIGIN[0], origin_lon_deg=ORIGIN[1], origin_height_m=ORIGIN[2])
    position = np.zeros(3)
    heading = 0.0
    with MapWriter(path, datum=datum, cameras=[CAMERA], sessions=[Session(session_id="s")],
                   overwrite=True) as writer:
        for i in range(frames):
            if i % 200 == 0:
                position = np.array([*rng.uniform(-1500, 1500, 2), rng.uniform(-20, 20)])
                heading = rng.uniform(0, 2 * np.pi)
            position = position + [4 * np.sin(heading), 4 * np.cos(heading), 0.05]
            writer.add_frame(Frame(frame_id=f"f{i:05d}", session_id="s", camera_id="cam",
                                   timestamp_ns=i * 10**8, t_world_cam=position,
                                   q_world_cam=np.array([1.0, 0, 0, 0])), image=image)
    return path


@pytest.fixture(scope="module", params=["h5", "zip"])
def streets(request, tmp_path_factory) -> Path:
    return _street_map(tmp_path_factory.mktemp("idx") / f"streets.sfmap.{request.param}")


def test_hilbert_order_visits_neighbouring_cells():
    cells = np.array([(x, y) for x in range(16) for y in range(16)], float)
    keys = hilbert_keys(cells, bits=4)
    assert sorted(keys) == list(range(256))
    walk = cells[np.argsort(keys)]
    assert np.abs(np.diff(walk, axis=0)).sum(axis=1).max() == 1  # every step to a neighbour


def test_blocks_bound_their_entries_and_order_is_a_permutation():
    centres = np.random.default_rng(0).uniform(-100, 100, (1000, 3))
    arrays = build_spatial_index(centres, block_size=64)
    order, sorted_centres, blocks = arrays.values()
    assert sorted(order) == list(range(1000))
    np.testing.assert_array_equal(sorted_centres, centres[order])
    assert blocks.shape == (16, 6)
    block = np.arange(1000) // 64
    assert np.all(sorted_centres >= blocks[block, :3])
    assert np.all(sorted_centres <= blocks[block, 3:])
    # Hilbert blocks are compact: far smaller than the whole square
    assert np.median(np.prod(blocks[:, 3:5] - blocks[:, :2], axis=1)) < 0.2 * 200 * 200


def test_index_queries_match_brute_force_and_read_only_their_rows(streets, monkeypatch):
    with open_map(streets) as eager:
        xyz = eager.frames.t_world_cam
        lat, lon, _ = enu2geodetic(xyz, *ORIGIN)
        assert validate(streets).valid
        assert len(eager.spatial_index.blocks) == 16  # 4000 frames, blocks of 256
    rng = np.random.default_rng(1)
    cases = []
    for k in range(12):
        centre = xyz[rng.integers(len(xyz))] + rng.normal(0, 30, 3)
        radius = float(rng.choice([20.0, 50.0, 300.0]))
        horizontal = np.hypot(*(xyz[:, :2] - centre[:2]).T)
        cases.append((FrameQuery(near_enu=tuple(centre[:2]), radius_m=radius),
                      horizontal <= radius))
        cases.append((FrameQuery(near_enu=tuple(centre), radius_m=radius),
                      np.linalg.norm(xyz - centre, axis=1) <= radius))
        c_lat, c_lon, _ = enu2geodetic(centre[None], *ORIGIN)
        cases.append((FrameQuery(near=(float(c_lat[0]), float(c_lon[0])), radius_m=radius),
                      horizontal <= radius))
        w, s = float(c_lon[0]) - 0.002, float(c_lat[0]) - 0.001
        cases.append((FrameQuery(bbox=(w, s, w + 0.004, s + 0.003)),
                      (lon >= w) & (lon <= w + 0.004) & (lat >= s) & (lat <= s + 0.003)))
        cases.append((FrameQuery(bbox_enu=(centre[0] - 80, centre[1] - 40, centre[0] + 80,
                                           centre[1] + 40), near_enu=tuple(centre[:2]),
                                 radius_m=60.0),
                      (np.abs(xyz[:, 0] - centre[0]) <= 80) & (np.abs(xyz[:, 1] - centre[1]) <= 40)
                      & (horizontal <= 60)))
    whole_reads = []
    with open_map(streets, lazy=True) as lazy:
        storage = lazy._storage
        read_array = storage.read_array
        monkeypatch.setattr(storage, "read_array",
                            lambda path: whole_reads.append(path) or read_array(path))
        found_any = 0
        for q, expected in cases:
            got = query(lazy, q)
            assert sorted(got.indices.tolist()) == np.flatnonzero(expected).tolist(), q
            found_any += len(got) > 0
        assert found_any > len(cases) // 2
    if streets.suffix == ".h5":
        assert whole_reads == [BLOCKS], whole_reads  # no frame column was read whole
    else:  # deflated zip columns are inflated once, when a query first needs them
        assert len(whole_reads) == len(set(whole_reads)), whole_reads


def test_lazy_rows_equal_the_loaded_table(streets):
    rows = [3999, 7, 7, 0, 1234]
    with open_map(streets) as eager, open_map(streets, lazy=True) as lazy:
        picked, loaded = lazy.frame_table(rows), eager.frames.take(np.array(rows))
        for name, column in loaded.arrays().items():
            np.testing.assert_array_equal(picked.arrays()[name], column, err_msg=name)
        assert len(lazy) == len(eager) == 4000
        np.testing.assert_array_equal(lazy.frames.t_world_cam, eager.frames.t_world_cam)


def test_lazy_open_reports_a_damaged_row_when_it_is_read(tmp_path):
    damaged = CORPUS / "invalid" / "nan_in_pose.sfmap.zip"
    with pytest.raises(FormatError, match="NaN"):
        open_map(damaged)
    with open_map(damaged, lazy=True) as sfmap:
        sfmap.frame_table([0])  # an intact row reads fine
        with pytest.raises(FormatError, match="NaN") as raised:
            sfmap.frame_table([2])
        assert raised.value.requirement == "POSE-1" and str(damaged) in str(raised.value)


def test_maps_without_an_index_answer_the_same_and_convert_adds_one(tmp_path):
    older = CORPUS / "valid" / "version_1_2_without_index.sfmap.zip"
    converted = tmp_path / "converted.sfmap.h5"
    result = runner.invoke(app, ["convert", str(older), str(converted)])
    assert result.exit_code == 0, result.output
    report = validate(converted)
    assert report.valid and not report.warnings
    assert report.format_version == "{}.{}".format(*FORMAT_VERSION)
    with open_map(older) as old, open_map(converted, lazy=True) as new:
        assert old.spatial_index is None and new.spatial_index is not None
        for q in (FrameQuery(near_enu=(5.0, 0.5), radius_m=4.0),
                  FrameQuery(bbox_enu=(0.0, 0.0, 6.0, 1.0)),
                  FrameQuery(near=(48.262, 11.668), radius_m=6.0)):
            a, b = query(old, q), query(new, q)
            assert a.indices.tolist() == b.indices.tolist() and len(a) > 0
            if a.distance_m is not None:
                np.testing.assert_allclose(a.distance_m, b.distance_m)


def test_cli_query_on_a_lazy_map_prints_nearest_first(streets):
    with open_map(streets) as sfmap:
        centre = sfmap.frames.t_world_cam[1500]
    result = runner.invoke(app, ["query", str(streets), "--near-enu",
                                 f"{centre[0]},{centre[1]}", "--radius", "30", "--json"])
    assert result.exit_code == 0, result.output
    import json

    rows = json.loads(result.stdout)
    assert rows[0]["frame_id"] == "f01500" and rows[0]["distance_m"] == pytest.approx(0, abs=1e-6)
    assert [r["distance_m"] for r in rows] == sorted(r["distance_m"] for r in rows)
    assert all(r["lat_deg"] is not None for r in rows)


@pytest.mark.parametrize("name, requirement", [
    ("spatial_index_disagrees_with_poses", "INDEX-2"),
    ("spatial_index_block_misses_a_frame", "INDEX-3")])
def test_a_damaged_index_is_an_error_not_a_wrong_answer(name, requirement):
    damaged = CORPUS / "invalid" / f"{name}.sfmap.zip"
    with open_map(damaged, lazy=True) as sfmap, pytest.raises(FormatError) as raised:
        query(sfmap, FrameQuery(near_enu=(0.0, 0.5), radius_m=30.0))
    assert raised.value.requirement == requirement
    result = subprocess.run([sys.executable, "-m", "sfmap_tools.cli.app", "query", str(damaged),
                             "--near-enu", "0,0.5", "--radius", "30"], capture_output=True,
                            text=True)
    assert result.returncode == 1 and "sfmap convert" in result.stderr
    assert "Traceback" not in result.stderr
