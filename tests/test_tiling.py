"""ENU tile sets: sfmap tile, merge and sparsify tile by tile (in process, on Dask's process
scheduler and on a distributed.LocalCluster), crash safety, and the validator's TILE rules."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from sfmap_format import open_map
from sfmap_format.tiles import EnuGrid, TileSet, file_sha256, validate_tileset
from sfmap_tools.cli.app import app
from sfmap_tools.curate.merge import sparsify_map
from sfmap_tools.tiles import update as tile_update
from sfmap_tools.tiles.update import update_tileset
from sfmap_tools.tiles.write import TilingError, tile_maps

from .tiling_helpers import street_points, write_street_map

#: Tests sharing this module's fixtures run on one pytest-xdist worker (built once).
pytestmark = pytest.mark.xdist_group("tiling-city")

runner = CliRunner()


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 240 m street grid at 2 m spacing (960 frames), one session."""
    folder = tmp_path_factory.mktemp("city")
    points, headings = street_points()
    return write_street_map(folder / "city.sfmap.h5", points, headings)


def _frames(manifest: Path) -> dict[str, list[str]]:
    tileset = TileSet.read(manifest)
    out = {}
    for tile in tileset.tiles:
        with open_map(manifest.parent / tile.path) as sfmap:
            out[tile.key] = sfmap.frames.frame_id.astype(str).tolist()
    return out


def _owned(manifest: Path) -> set[str]:
    tileset = TileSet.read(manifest)
    ids: list[str] = []
    for tile in tileset.tiles:
        with open_map(manifest.parent / tile.path) as sfmap:
            ids += sfmap.frames.frame_id[:tile.owned_count].astype(str).tolist()
    assert len(ids) == len(set(ids)), "a frame is owned by two tiles"
    return set(ids)


def test_tile_owns_every_frame_once_and_copies_halos(city, tmp_path):
    manifest = tmp_path / "c.sfmap-tiles.json"
    result = tile_maps([city], manifest, size_m=100, halo_m=25)
    assert validate_tileset(manifest).valid
    tileset = TileSet.read(manifest)
    grid = tileset.grid
    assert isinstance(grid, EnuGrid) and tileset.format_version == "1.1"
    with open_map(city) as source:
        all_ids = set(source.frames.frame_id.astype(str).tolist())
        positions = dict(zip(source.frames.frame_id.astype(str).tolist(),
                             source.frames.t_world_cam.tolist()))
    assert _owned(manifest) == all_ids and result.frames_owned == len(all_ids)
    halo_total = 0
    for tile in tileset.tiles:
        with open_map(manifest.parent / tile.path) as sfmap:
            assert sfmap.datum == grid.datum
            ids = sfmap.frames.frame_id.astype(str).tolist()
        e0, n0, e1, n1 = grid.square(tile.key)
        for n, frame_id in enumerate(ids):
            x, y, _ = positions[frame_id]
            inside = e0 <= x < e1 and n0 <= y < n1
            assert inside == (n < tile.owned_count)
            assert e0 - 25 <= x < e1 + 25 and n0 - 25 <= y < n1 + 25
        halo_total += len(ids) - tile.owned_count
    # Every frame within 25 m of another tile's square is in that tile's halo.
    expected = sum(int(grid.in_halo(t.key, np.array([p[:2] for p in positions.values()])).sum())
                   for t in tileset.tiles) - len(all_ids)
    assert halo_total == expected == result.frames_halo > 0


def test_tile_cli_info_frames_and_refusals(city, tmp_path):
    manifest = tmp_path / "c.sfmap-tiles.json"
    made = runner.invoke(app, ["tile", str(city), "-o", str(manifest), "--size", "120",
                               "--halo", "20", "--json"])
    assert made.exit_code == 0, made.output
    report = json.loads(made.output)
    assert report["tiles"] == 4 and report["frames_owned"] == 960
    info = runner.invoke(app, ["info", str(manifest), "--json"])
    summary = json.loads(info.output)
    assert summary["frames"] == 960 and summary["grid"]["size_m"] == 120
    frames = runner.invoke(app, ["frames", str(manifest), "--json"])
    rows = json.loads(frames.output)
    assert len(rows) == 960 and len({r["frame_id"] for r in rows}) == 960
    assert {r["tile"] for r in rows} == {t["key"] for t in summary["tile_list"]}
    assert runner.invoke(app, ["validate", str(manifest)]).exit_code == 0
    near = ["--near-enu", "119,67", "--radius", "15", "--json"]  # at a corner of 4 tiles
    tiled = json.loads(runner.invoke(app, ["query", str(manifest), *near]).output)
    whole = json.loads(runner.invoke(app, ["query", str(city), *near]).output)
    assert sorted(r["frame_id"] for r in tiled) == sorted(r["frame_id"] for r in whole)
    assert len({r["tile"] for r in tiled}) > 1
    again = runner.invoke(app, ["tile", str(city), "-o", str(manifest)])
    assert again.exit_code == 2 and "exists" in again.output
    redone = runner.invoke(app, ["tile", str(city), "-o", str(manifest), "--overwrite",
                               "--size", "120", "--halo", "20"])
    assert redone.exit_code == 0, redone.output  # the replaced set's files are gone
    assert len(list((tmp_path / "c.tiles").iterdir())) == len(TileSet.read(manifest).tiles)
    wide = runner.invoke(app, ["tile", str(city), "-o", str(tmp_path / "w.sfmap-tiles.json"),
                               "--size", "50", "--halo", "60"])
    assert wide.exit_code == 2 and "--halo" in wide.output
    twice = runner.invoke(app, ["tile", str(city), str(city),
                                "-o", str(tmp_path / "t.sfmap-tiles.json")])
    assert twice.exit_code == 1 and "unique across a tile set" in twice.output
    narrow = runner.invoke(app, ["sparsify", str(manifest), "--radius", "30"])
    assert narrow.exit_code == 1 and "narrower than the neighbour radius" in narrow.output
    elsewhere = runner.invoke(app, ["sparsify", str(manifest), "-o", str(tmp_path / "x.h5")])
    assert elsewhere.exit_code == 2 and "in place" in elsewhere.output


def test_local_maps_are_refused(tmp_path):
    points, headings = street_points(extent_m=20)
    local = write_street_map(tmp_path / "l.sfmap.h5", points, headings, origin=None)
    with pytest.raises(TilingError, match="not geo-referenced.*sfmap georef"):
        tile_maps([local], tmp_path / "l.sfmap-tiles.json")
    result = runner.invoke(app, ["tile", str(local), "-o", str(tmp_path / "l.sfmap-tiles.json")])
    assert result.exit_code == 1 and "georef" in result.output


def _copy(manifest: Path, to: Path) -> Path:
    shutil.copytree(manifest.parent, to)
    return to / manifest.name


def test_sparsify_and_merge_do_not_depend_on_the_scheduler(tmp_path):
    """The same tile set updated in this process, on Dask's process scheduler and on a real
    distributed.LocalCluster with two workers keeps the very same frames in every tile."""
    distributed = pytest.importorskip("distributed")
    town_points, town_headings = street_points(extent_m=70.0)  # 140 frames, four tiles
    town = write_street_map(tmp_path / "town.sfmap.h5", town_points, town_headings)
    base = tmp_path / "base" / "c.sfmap-tiles.json"
    tile_maps([town], base, size_m=50, halo_m=20)
    points, headings = street_points(spacing_m=1.7, extent_m=100)
    new = write_street_map(tmp_path / "new.sfmap.h5", points + [3.0, 1.0], headings,
                           session="s1", prefix="n", t0=2 * 10**18, seed=1)
    results = {}
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        runs = {"serial": {}, "processes": {"workers": 2},
                "cluster": {"scheduler": cluster.scheduler_address}}
        for name, how in runs.items():
            manifest = _copy(base, tmp_path / name)
            sparse = update_tileset(manifest, xi=0.4, **how)
            merged = update_tileset(manifest, [new], xi=0.4, policy="freshness", **how)
            assert validate_tileset(manifest).valid
            results[name] = (_frames(manifest), sparse.frames_owned, merged.frames_owned)
    assert results["serial"] == results["processes"] == results["cluster"]
    frames, sparse_owned, merged_owned = results["serial"]
    assert 0 < sparse_owned < len(town_points) and merged_owned > 0
    assert any(fid.startswith("n") for ids in frames.values() for fid in ids)
    # The tiled sparsify keeps a map as sparse as the single-file one (greedy chains start
    # at other frames near borders, so the frame sets differ, not the density).
    single = sparsify_map(town, tmp_path / "single.sfmap.h5", xi=0.4)
    assert abs(sparse_owned - single.frames_out) <= 0.05 * single.frames_out


def test_merge_rewrites_only_touched_tiles(city, tmp_path):
    manifest = tmp_path / "set" / "c.sfmap-tiles.json"
    tile_maps([city], manifest, size_m=100, halo_m=25)
    update_tileset(manifest, xi=0.4)
    before = {t.key: t for t in TileSet.read(manifest).tiles}
    # A new session on the first east-west street only, x 10..60 m: tile 0/0 and the halos
    # it reaches.
    points = np.stack([np.arange(10.0, 60.0, 1.0), np.full(50, 7.5)], 1)
    new = write_street_map(tmp_path / "new.sfmap.h5", points, np.zeros(50, int),
                           session="s1", prefix="n", t0=2 * 10**18, seed=2)
    result = update_tileset(manifest, [new], xi=0.4, policy="freshness")
    after = {t.key: t for t in TileSet.read(manifest).tiles}
    assert result.tiles_written == ["0/0"]
    for key, tile in after.items():
        if key != "0/0":
            assert tile == before[key]  # same file, same digest
            assert file_sha256(manifest.parent / tile.path) == tile.sha256
    assert not (manifest.parent / before["0/0"].path).exists()  # the old file is removed
    assert len(list((manifest.parent / "c.tiles").iterdir())) == len(after)
    assert validate_tileset(manifest).valid
    # A session on a street beyond the set (and its halos) makes a new tile alone.
    far = np.stack([np.arange(330.0, 370.0, 1.0), np.full(40, 7.5)], 1)
    newer = write_street_map(tmp_path / "far.sfmap.h5", far, np.zeros(40, int),
                             session="s2", prefix="m", t0=3 * 10**18, seed=3)
    grown = update_tileset(manifest, [newer], xi=0.4)
    assert grown.tiles_written == ["3/0"] and grown.tiles == len(after) + 1
    assert validate_tileset(manifest).valid


def test_a_crash_mid_update_leaves_the_previous_tile_set(city, tmp_path, monkeypatch):
    manifest = tmp_path / "set" / "c.sfmap-tiles.json"
    tile_maps([city], manifest, size_m=100, halo_m=25)
    text = manifest.read_text()
    files = {p.name for p in (manifest.parent / "c.tiles").iterdir()}
    written = []
    real = tile_update.write_tile

    def dies_on_the_third(task):
        if len(written) == 2:
            raise OSError("disk full")
        written.append(task.key)
        return real(task)

    monkeypatch.setattr(tile_update, "write_tile", dies_on_the_third)
    with pytest.raises(OSError, match="disk full"):
        update_tileset(manifest, xi=0.4)
    monkeypatch.setattr(tile_update, "write_tile", real)
    assert manifest.read_text() == text
    assert files <= {p.name for p in (manifest.parent / "c.tiles").iterdir()}
    assert validate_tileset(manifest).valid

    def no_manifest(*args, **kwargs):
        raise OSError("killed before the manifest")

    monkeypatch.setattr(tile_update, "write_tileset_manifest", no_manifest)
    with pytest.raises(OSError, match="killed"):
        update_tileset(manifest, xi=0.4)
    assert manifest.read_text() == text and validate_tileset(manifest).valid


def test_validator_finds_broken_ownership(city, tmp_path):
    manifest = tmp_path / "c.sfmap-tiles.json"
    tile_maps([city], manifest, size_m=100, halo_m=25)
    data = json.loads(manifest.read_text())
    first = data["tiles"][0]
    wrong = json.loads(json.dumps(data))
    wrong["tiles"][0]["owned_count"] = first["owned_count"] - 1  # an owned frame as halo
    (tmp_path / "owned.sfmap-tiles.json").write_text(json.dumps(wrong))
    codes = {f.requirement for f in validate_tileset(tmp_path / "owned.sfmap-tiles.json").errors}
    assert "TILE-8" in codes
    moved = json.loads(json.dumps(data))
    moved["grid"]["datum"]["origin_lat_deg"] += 0.001
    (tmp_path / "datum.sfmap-tiles.json").write_text(json.dumps(moved))
    codes = {f.requirement for f in validate_tileset(tmp_path / "datum.sfmap-tiles.json").errors}
    assert "TILE-7" in codes
    dropped = json.loads(json.dumps(data))
    dropped["tiles"] = dropped["tiles"][1:]  # its frames' halo copies have no owner left...
    (tmp_path / "dropped.sfmap-tiles.json").write_text(json.dumps(dropped))
    assert validate_tileset(tmp_path / "dropped.sfmap-tiles.json").valid  # ...which is allowed
    twice = json.loads(json.dumps(data))
    copy = Path(first["path"]).with_name("copy.sfmap.h5").as_posix()
    shutil.copy(tmp_path / first["path"], tmp_path / copy)  # one file a tile (TILE-1)
    twice["tiles"].append({**first, "key": "9/9", "path": copy})
    (tmp_path / "twice.sfmap-tiles.json").write_text(json.dumps(twice))
    codes = {f.requirement for f in validate_tileset(tmp_path / "twice.sfmap-tiles.json").errors}
    assert {"TILE-8", "TILE-9"} <= codes
    shared = json.loads(json.dumps(data))
    shared["tiles"].append({**first, "key": "9/9"})  # two tiles naming one file
    (tmp_path / "shared.sfmap-tiles.json").write_text(json.dumps(shared))
    report = validate_tileset(tmp_path / "shared.sfmap-tiles.json")
    assert report.requirements_broken == ["TILE-1"] and "duplicate tile path" in str(
        report.errors[0])


def test_a_lazy_map_serves_the_rows_it_read_without_the_whole_table(city):
    """What keeps a tile task's memory to its tile when the input is a whole city."""
    with open_map(city) as full:
        expected = [(full.frame(r), full.image_bytes(r), full.depth_bytes(r)) for r in (5, 700)]
    with open_map(city, lazy=True) as sfmap:
        sfmap.frame_table(np.array([700, 5]))
        got = [(sfmap.frame(r), sfmap.image_bytes(r), sfmap.depth_bytes(r)) for r in (5, 700)]
        assert sfmap._frames is None  # the point of the test
        assert sfmap.depth(5) is not None and sfmap._frames is None
        sfmap.image_bytes(6)  # a row it did not read loads the table
        assert sfmap._frames is not None
    for (fa, ia, da), (fb, ib, db) in zip(expected, got):
        assert fa.frame_id == fb.frame_id and ia == ib and da == db
        np.testing.assert_array_equal(fa.t_world_cam, fb.t_world_cam)


def test_tiled_sparsify_warns_of_frames_without_depth_or_drops_them(tmp_path):
    points, headings = street_points(spacing_m=2.0, extent_m=120)
    blind = frozenset(range(0, len(points), 7))  # every 7th frame has no depth
    city = write_street_map(tmp_path / "c.sfmap.h5", points, headings, without_depth=blind)
    kept = _copy_tiles(city, tmp_path / "keep")
    warned = update_tileset(kept, xi=0.4)
    assert any(f"{len(blind)} of the" in w for w in warned.warnings)
    dropped = _copy_tiles(city, tmp_path / "drop")
    result = update_tileset(dropped, xi=0.4, without_depth="drop")
    assert not result.warnings and validate_tileset(dropped).valid
    assert result.frames_owned <= warned.frames_owned - len(blind)
    tileset = TileSet.read(dropped)
    for tile in tileset.tiles:
        with open_map(dropped.parent / tile.path) as sfmap:
            assert sfmap.frames.has_depth.all()  # owned frames and halo copies
    bad = runner.invoke(app, ["sparsify", str(dropped), "--without-depth", "never"])
    assert bad.exit_code == 2


def _copy_tiles(source: Path, folder: Path) -> Path:
    manifest = folder / "c.sfmap-tiles.json"
    tile_maps([source], manifest, size_m=60, halo_m=25)
    return manifest


def test_updates_remove_what_interrupted_runs_left_and_nothing_else(city, tmp_path):
    manifest = tmp_path / "c.sfmap-tiles.json"
    tile_maps([city], manifest, size_m=100, halo_m=25)
    folder = tmp_path / "c.tiles"
    tile = next(folder.glob("*.sfmap.h5"))
    orphan = folder / "3_-1.0123456789ab.sfmap.h5"          # a tile a crash left unnamed
    orphan.write_bytes(tile.read_bytes())
    killed = folder / f".{tile.name}.tmp-999999-abcd"       # a killed writer's temporary
    killed.write_bytes(b"partial")
    notes = folder / "notes.txt"                             # the user's: never touched
    notes.write_text("keep me")
    result = update_tileset(manifest, xi=0.4)
    assert not orphan.exists() and not killed.exists() and notes.read_text() == "keep me"
    assert any("removed 2 file(s)" in w and orphan.name in w for w in result.warnings)
    assert validate_tileset(manifest).valid
    named = {(manifest.parent / t.path).name for t in TileSet.read(manifest).tiles}
    assert {p.name for p in folder.glob("*.sfmap.h5")} == named


def test_tile_stores_images_in_the_codec_asked(tmp_path):
    points, headings = street_points(spacing_m=3.0, extent_m=90)
    city = write_street_map(tmp_path / "c.sfmap.h5", points, headings)
    manifest = tmp_path / "w.sfmap-tiles.json"
    made = runner.invoke(app, ["tile", str(city), "-o", str(manifest), "--size", "60",
                               "--halo", "20", "--zip", "--codec", "webp"])
    assert made.exit_code == 0, made.output
    assert validate_tileset(manifest).valid
    for tile in TileSet.read(manifest).tiles:
        with open_map(manifest.parent / tile.path) as sfmap:
            assert sfmap.manifest.image_codecs == ("webp",) and sfmap.encoding == "zip"
