"""Regression tests for the causes of issue 25 (the second hostile-input round), one per
cause, through the command line a user runs; the corpus files they use are in
spec/conformance (their validator results are checked by test_conformance)."""

from __future__ import annotations

import json
import os
import random
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from sfmap_format import FormatError, open_map, validate
from sfmap_format.tiles import TileSet
from sfmap_tools.cli.app import app

from . import fuzz, fuzz_tiles

CORPUS = Path(__file__).resolve().parents[1] / "spec" / "conformance"
TILES = CORPUS / "tiles"
runner = CliRunner()
#: No command may take longer than this on these files (the promise is 10 s).
QUICK_S = 10.0


def _sfmap(*args: str) -> tuple[int, str]:
    started = time.monotonic()
    result = runner.invoke(app, list(args))
    assert time.monotonic() - started < QUICK_S, args
    exc = result.exception
    assert exc is None or isinstance(exc, SystemExit) or isinstance(exc, (FormatError, OSError)), (
        args, repr(exc))
    return (result.exit_code if exc is None or isinstance(exc, SystemExit) else 1,
            result.output + (str(exc) if exc is not None and not isinstance(exc, SystemExit)
                             else ""))


@pytest.fixture
def tile_folder(tmp_path: Path) -> Path:
    """A copy of the ENU corpus tile set with a file outside its folder."""
    folder = tmp_path / "set"
    folder.mkdir()
    for tile in TILES.glob("*.sfmap.zip"):
        shutil.copy(tile, folder / tile.name)
    shutil.copy(CORPUS / "valid" / "minimal.sfmap.zip", tmp_path / "outside.sfmap.zip")
    return folder


def _manifest(folder: Path, name: str, change) -> Path:  # noqa: ANN001 - a small edit function
    data = json.loads((TILES / "enu_valid.sfmap-tiles.json").read_text())
    change(data)
    path = folder / name
    path.write_text(json.dumps(data))
    return path


def _reading_commands(manifest: Path, work: Path) -> list[list[str]]:
    p = str(manifest)
    return [["validate", p], ["info", p, "--json"], ["frames", p, "--json"],
            ["query", p, "--near-enu", "0,0", "--radius", "50", "--json"],
            ["sparsify", p, "--radius", "2"],
            ["merge", p, str(CORPUS / "valid" / "multi_session.sfmap.zip"), "--radius", "2"],
            ["localize", p, "--images", str(work / "queries"), "-o", str(work / "r.csv"),
             "--prior", "48.262,11.668,20", "--overwrite"]]


@pytest.mark.parametrize("kind", ["dotdot", "link", "fifo"])
def test_a_tile_path_outside_the_folder_or_not_a_file_is_refused_by_every_command(
        tile_folder: Path, tmp_path: Path, kind: str) -> None:
    """``../`` paths were followed by frames, merge and sparsify, and info printed the size of
    the file outside; a link out of the folder and a FIFO (which hung four commands) too."""
    if kind == "link":
        (tile_folder / "link.sfmap.zip").symlink_to(tmp_path / "outside.sfmap.zip")
        path = "link.sfmap.zip"
    elif kind == "fifo":
        os.mkfifo(tile_folder / "fifo.sfmap.zip")
        path = "fifo.sfmap.zip"
    else:
        path = "../outside.sfmap.zip"
    manifest = _manifest(tile_folder, "bad.sfmap-tiles.json",
                         lambda d: d["tiles"][0].update(path=path))
    fuzz.prepare(tmp_path)
    before = {p.name: p.read_bytes() for p in tile_folder.glob("*.zip") if p.is_file()}
    outside = (tmp_path / "outside.sfmap.zip").stat().st_size
    for command in _reading_commands(manifest, tmp_path):
        code, output = _sfmap(*command)
        assert code in (1, 2), (command, output)
        assert "TILE-2" in output or "TILE-1" in output, (command, output)
        assert str(outside) not in output
    assert before == {p.name: p.read_bytes() for p in tile_folder.glob("*.zip") if p.is_file()}


def test_a_tile_with_fewer_frames_than_its_entry_is_refused_not_indexed(tile_folder: Path,
                                                                       tmp_path: Path) -> None:
    """owned_count beyond the file's frames raised IndexError in frames and localize (info
    reads the manifest and file sizes only, so it cannot tell)."""
    manifest = tile_folder / "lies.sfmap-tiles.json"
    shutil.copy(TILES / "enu_frame_count_lies.sfmap-tiles.json", manifest)
    fuzz.prepare(tmp_path)
    for command in _reading_commands(manifest, tmp_path):
        if command[0] == "info":
            continue
        code, output = _sfmap(*command)
        assert code == 1 and "TILE-4" in output, (command, output)


@pytest.mark.parametrize("name", ["nested_too_deeply", "enu_tile_size_not_a_length"])
def test_manifests_that_overflowed_are_one_error(tile_folder: Path, tmp_path: Path,
                                                 name: str) -> None:
    """Deep nesting raised RecursionError from TileSet.read and validate_tileset; a tile of
    5e-324 m overflowed the tile window."""
    manifest = tile_folder / f"{name}.sfmap-tiles.json"
    shutil.copy(TILES / manifest.name, manifest)
    fuzz.prepare(tmp_path)
    for command in _reading_commands(manifest, tmp_path):
        code, output = _sfmap(*command)
        assert code in (1, 2) and ("TILE-1" in output or "TILE-6" in output), (command, output)


def test_priors_that_overflow_or_run_for_minutes_are_usage_errors(tile_folder: Path,
                                                                  tmp_path: Path) -> None:
    manifest = tile_folder / "enu_valid.sfmap-tiles.json"
    shutil.copy(TILES / manifest.name, manifest)
    fuzz.prepare(tmp_path)
    for prior, code in (("48.262,11.668,inf", 2), ("48.262,11.668,nan", 2),
                        ("48.262,11.668,1e9", 1), ("95,11.668,10", 1)):
        got, output = _sfmap("localize", str(manifest), "--images", str(tmp_path / "queries"),
                             "-o", str(tmp_path / "r.csv"), "--prior", prior, "--overwrite")
        assert got == code, (prior, output)


def test_duplicate_tile_keys_and_paths_are_refused_at_parse(tile_folder: Path) -> None:
    """The validator's duplicate check was quadratic (40k tiles in 17 s); two tiles naming
    one file made every command read it once per entry."""
    def twice(data: dict) -> None:
        data["tiles"] += [dict(t, key=f"{k + 5}/0") for k, t in enumerate(data["tiles"] * 2000)]
    manifest = _manifest(tile_folder, "twice.sfmap-tiles.json", twice)
    with pytest.raises(FormatError, match="duplicate tile path"):
        TileSet.read(manifest)
    code, output = _sfmap("validate", str(manifest))
    assert code == 1 and "duplicate tile path" in output


@pytest.mark.parametrize(("option", "value", "count"), [
    ("--since", "9999-12-31T23:59:59Z", 0), ("--until", "9999-12-31T23:59:59Z", 9),
    ("--since", "2262-06-01T00:00:00Z", 0), ("--until", "2262-06-01T00:00:00Z", 9),
    ("--since", "1677-01-01T00:00:00Z", 9), ("--until", "1677-01-01T00:00:00Z", 0),
    ("--since", "0001-01-01T00:00:00Z", 9), ("--until", "0001-01-01T00:00:00+05:00", 0),
    ("--since", "-" + "9" * 30, 9), ("--until", "9" * 30, 9)])
def test_query_times_beyond_int64_nanoseconds_compare_as_the_ends(option: str, value: str,
                                                                  count: int) -> None:
    """Years 9999, 0001, 2262 and 1677 raised OverflowError in query._per_frame."""
    code, output = _sfmap("query", str(CORPUS / "valid" / "multi_session.sfmap.zip"),
                          option, value, "--json")
    assert code == 0, output
    assert len(json.loads(output)) == count


def test_a_bbox_query_over_unbounded_index_boxes_finds_every_frame() -> None:
    """Infinite block boxes (INDEX-3 allows them) made --bbox queries return nothing."""
    args = ["--bbox", "11.0,48.0,12.0,49.0", "--json"]
    _, plain = _sfmap("query", str(CORPUS / "valid" / "multi_session.sfmap.zip"), *args)
    code, unbounded = _sfmap("query", str(CORPUS / "valid" /
                                          "spatial_index_unbounded_boxes.sfmap.zip"), *args)
    assert code == 0 and len(json.loads(plain)) == 9
    assert [r["frame_id"] for r in json.loads(unbounded)] == \
        [r["frame_id"] for r in json.loads(plain)]


@pytest.mark.parametrize(("name", "requirement"), [
    ("spatial_index_block_is_nan", "INDEX-3"), ("spatial_index_not_a_permutation", "INDEX-2")])
def test_an_index_that_would_drop_frames_is_an_error_not_an_empty_answer(name: str,
                                                                        requirement: str) -> None:
    """NaN block boxes passed validate and made queries return nothing; a repeated entry
    silently dropped a frame."""
    path = str(CORPUS / "invalid" / f"{name}.sfmap.zip")
    code, output = _sfmap("query", path, "--near-enu", "0,0", "--radius", "100", "--json")
    assert code == 1 and requirement in output, output
    assert validate(path).exit_code == 1


@pytest.mark.parametrize("name", ["webp_canvas_larger_than_camera", "avif_declares_another_size",
                                  "image_over_the_decoder_limit"])
def test_forged_image_headers_fail_before_decoding_in_every_command(tmp_path: Path,
                                                                    name: str) -> None:
    """A 122-byte animated WebP or an AVIF with a forged size decoded to 7904 x 5928 pixels:
    validate, recode and describe hung, localize died in SIFT; an image over Pillow's own limit
    raised DecompressionBombError in recode, sparsify --codec, tile --codec and extract."""
    path = CORPUS / "invalid" / f"{name}.sfmap.zip"
    fuzz.prepare(tmp_path)
    extra = [["sparsify", str(path), "-o", str(tmp_path / "s.sfmap.zip"), "--codec", "jpeg",
              "--overwrite"],
             ["tile", str(path), "-o", str(tmp_path / "t.sfmap-tiles.json"), "--codec", "jpeg",
              "--overwrite"]]
    for command in fuzz.commands(path, tmp_path) + extra:
        started = time.monotonic()
        problem = fuzz.check(command, "forged", path.read_bytes(), path)
        assert problem is None, str(problem)
        assert time.monotonic() - started < QUICK_S, command
    code, output = _sfmap("recode", str(path), "-o", str(tmp_path / "r.sfmap.zip"),
                          "--max-side", "16", "--overwrite")
    assert code == 1 and "s0-0001" in output and "IMG-" in output
    with open_map(path) as sfmap, pytest.raises(FormatError, match="IMG-"):
        sfmap.image(1)


@pytest.mark.parametrize("case", range(6))
def test_mutated_tile_sets_and_filters_keep_every_promise(tmp_path: Path, case: int) -> None:
    """A few cases of the tile-set fuzz harness (the long run is benchmarks/fuzz_campaign.py
    --target tiles)."""
    rng = random.Random(case)
    queries = tmp_path / "q"
    fuzz.prepare(queries)
    mutation, manifest = fuzz_tiles.prepare_case(rng.choice(fuzz_tiles.SEEDS), rng,
                                                 tmp_path / "case")
    snapshot = fuzz_tiles._snapshot(manifest.parent)  # noqa: SLF001 - the harness's helper
    for command in fuzz_tiles.commands(manifest, queries, rng):
        problem = fuzz_tiles.check(command, mutation, snapshot)
        assert problem is None, str(problem)


def test_the_validator_accepts_only_the_index_layouts_the_reader_reads(tmp_path: Path) -> None:
    """Index arrays stored in Fortran order passed validate while the reader refused them;
    both now read them (a memory map in that order), and answer the same query."""
    edit = fuzz._generator().ZipEdit(CORPUS / "valid" / "multi_session.sfmap.zip")  # noqa: SLF001
    centres = edit.array("index/spatial/centres")
    edit.set_array("index/spatial/centres", np.asfortranarray(centres))
    assert edit.members["index/spatial/centres.npy"][0][:80].find(b"'fortran_order': True") > 0
    path = tmp_path / "fortran.sfmap.zip"
    edit.save(path)
    assert validate(path).valid
    args = ["--near-enu", "5,0", "--radius", "3", "--json"]
    _, plain = _sfmap("query", str(CORPUS / "valid" / "multi_session.sfmap.zip"), *args)
    code, fortran = _sfmap("query", str(path), *args)
    assert code == 0 and json.loads(fortran) == json.loads(plain) and json.loads(plain)


@pytest.mark.parametrize(("option", "value"), fuzz_tiles.FILTERS)
def test_malformed_query_and_subset_filters_on_a_map_keep_every_promise(
        tmp_path: Path, option: str, value: str) -> None:
    path = CORPUS / "valid" / "multi_session.sfmap.zip"
    near = [] if option in ("--near", "--near-enu", "--radius") else \
        ["--near", "48.262,11.668", "--radius", "50"]
    for command in (["query", str(path), option, value, *near, "--json"],
                    ["subset", str(path), option, value, *near, "-o",
                     str(tmp_path / "s.sfmap.zip"), "--overwrite", "--json"]):
        problem = fuzz.check(command, "filter", path.read_bytes(), path)
        assert problem is None, str(problem)


def test_a_subset_by_calendar_time_records_the_time_in_its_provenance(tmp_path: Path) -> None:
    """Found by the filter cases above: every subset whose calendar-time filter matched frames
    failed writing its provenance (a datetime is not JSON)."""
    out = tmp_path / "since.sfmap.zip"
    code, output = _sfmap("subset", str(CORPUS / "valid" / "multi_session.sfmap.zip"),
                          "--since", "1979-06-01T00:00:00Z", "-o", str(out))
    assert code == 0, output
    with open_map(out) as sfmap:
        assert len(sfmap) == 9
        assert sfmap.provenance[-1].parameters["since_utc"] == "1979-06-01T00:00:00+00:00"
