"""The format commands through the CLI runner: exit codes, messages, JSON output."""

import csv
import io
import json
import zipfile
from pathlib import Path

import h5py
import pytest
from typer.testing import CliRunner

from sfmap_tools.cli.app import app

from .conftest import write_test_map

CORPUS = Path(__file__).resolve().parents[1] / "spec" / "conformance"
runner = CliRunner()


def test_validate_exit_codes_and_json():
    ok = runner.invoke(app, ["validate", str(CORPUS / "valid" / "multi_session.sfmap.h5")])
    assert ok.exit_code == 0 and "valid" in ok.output
    bad = runner.invoke(app, ["validate", "--json",
                              str(CORPUS / "invalid" / "non_unit_quaternion.sfmap.zip")])
    assert bad.exit_code == 1
    report = json.loads(bad.stdout)
    assert report["requirements_broken"] == ["POSE-2"]
    assert report["findings"][0]["location"] == "frames[s0-0001].q_world_cam"
    missing = runner.invoke(app, ["validate", "/nonexistent/map.sfmap.h5"])
    assert missing.exit_code == 2
    tiles = runner.invoke(app, ["validate",
                                str(CORPUS / "tiles" / "path_traversal.sfmap-tiles.json")])
    assert tiles.exit_code == 1


def test_no_traceback_for_any_invalid_corpus_file():
    for path in sorted((CORPUS / "invalid").iterdir()):
        result = runner.invoke(app, ["validate", str(path)])
        assert result.exit_code in (1, 2), path
        assert result.exception is None or isinstance(result.exception, SystemExit), path
        assert "Traceback" not in result.output


def test_info_reports_storage_and_coverage(tmp_path):
    path = write_test_map(tmp_path / "m.sfmap.h5", frames=30, sessions=1)
    result = runner.invoke(app, ["info", str(path), "--json"])
    assert result.exit_code == 0, result.output
    info = json.loads(result.stdout)
    assert info["frames"] == 30 and info["frames_with_depth"] == 30
    storage = info["storage_bytes"]
    with h5py.File(path) as raw:  # the parameters count as stored (HDF5 compresses them)
        pca = raw["descriptors/test/params/pca"].id.get_storage_size()
    assert 0 < pca <= 16 * 16 * 4 + 64
    assert storage["images"] > 30 * 1000 and storage["descriptors"] == 30 * 16 * 2 + pca
    assert storage["descriptor_rows"] == 30 * 16 * 2 and storage["descriptor_params"] == pca
    assert info["bytes_per_frame_by_part"]["descriptor_rows"] == 16 * 2
    assert info["bytes_per_frame_by_part"]["images"] == storage["images"] / 30
    assert info["image_codecs"] == ["jpeg"]
    assert abs(info["road_length_m"] - 58.0) < 0.5  # 29 steps of 2 m
    assert abs(info["mean_nn_distance_m"] - 2.0) < 1e-6
    # a 1 km map at this spacing pays the parameters once: less per km than this 58 m map
    km = info["road_length_m"] / 1000
    assert info["mb_per_km_projected"] == pytest.approx(
        ((storage["file"] - storage["descriptor_params"]) / km + storage["descriptor_params"])
        / 1e6)
    assert 0 < info["mb_per_km_projected"] < info["mb_per_km"]
    text = runner.invoke(app, ["info", str(path)])
    assert text.exit_code == 0 and "MB/km" in text.output and "descriptor params" in text.output
    packed = tmp_path / "m.sfmap.zip"
    assert runner.invoke(app, ["convert", str(path), str(packed)]).exit_code == 0
    zipped = json.loads(runner.invoke(app, ["info", str(packed), "--json"]).stdout)
    with zipfile.ZipFile(packed) as archive:
        member = archive.getinfo("descriptors/test/params/pca.npy").compress_size
    assert zipped["storage_bytes"]["descriptor_params"] == member


def test_convert_frames_extract(tmp_path):
    source = write_test_map(tmp_path / "m.sfmap.h5", frames=4)
    target = tmp_path / "m.sfmap.zip"
    assert runner.invoke(app, ["convert", str(source), str(target)]).exit_code == 0
    again = runner.invoke(app, ["convert", str(source), str(target)])
    assert again.exit_code == 2 and "--overwrite" in again.output
    table = runner.invoke(app, ["frames", str(target), "--csv"])
    rows = list(csv.DictReader(io.StringIO(table.stdout)))
    assert [r["frame_id"] for r in rows] == ["f00000", "f00001", "f00002", "f00003"]
    assert abs(float(rows[1]["lat_deg"]) - 48.137) < 1e-3
    listed = json.loads(runner.invoke(app, ["frames", str(target), "--json"]).stdout)
    assert listed[2]["tx"] == 4.0 and listed[2]["qw"] == 1.0
    out = tmp_path / "x"
    result = runner.invoke(app, ["extract", str(target), "f00002", "-o", str(out), "--json"])
    assert result.exit_code == 0, result.output
    written = json.loads(result.stdout)["written"]
    assert len(written) == 3 and Path(written[0]).read_bytes()[:2] == b"\xff\xd8"
    unknown = runner.invoke(app, ["extract", str(target), "zz"])
    assert unknown.exit_code == 2 and "no frame" in unknown.output


def _sfmap(*args: str):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "sfmap_tools.cli.app", *args],
                          capture_output=True, text=True)


def test_expected_failures_print_one_line_and_exit_code(tmp_path):
    junk = tmp_path / "junk.sfmap.h5"
    junk.write_text("hello")
    result = _sfmap("info", str(junk))
    assert result.returncode == 2
    assert "not an sfmap file" in result.stderr and "Traceback" not in result.stderr
    map_path = write_test_map(tmp_path / "m.sfmap.h5", frames=2)
    assert _sfmap("frames", str(map_path), "--csv", "-o", str(tmp_path / "f.csv")).returncode == 0
    before = (tmp_path / "f.csv").read_bytes()
    again = _sfmap("frames", str(map_path), "--json", "-o", str(tmp_path / "f.csv"))
    assert again.returncode == 2 and "--overwrite" in again.stderr
    assert (tmp_path / "f.csv").read_bytes() == before
    assert _sfmap("extract", str(map_path), "f00001", "-o", str(tmp_path / "x")).returncode == 0
    repeated = _sfmap("extract", str(map_path), "f00001", "-o", str(tmp_path / "x"))
    assert repeated.returncode == 2 and "f00001.jpg" in repeated.stderr
    assert "Traceback" not in repeated.stderr
    assert _sfmap("extract", str(map_path), "f00001", "-o", str(tmp_path / "x"),
                  "--overwrite").returncode == 0
    broken = _sfmap("info", str(CORPUS / "invalid" / "wrong_major_version.sfmap.zip"))
    assert broken.returncode == 1 and "major 2" in broken.stderr
    assert "Traceback" not in broken.stderr


def test_every_command_has_help_with_example():
    for command in ("validate", "info", "convert", "frames", "extract"):
        result = runner.invoke(app, [command, "--help"])
        assert result.exit_code == 0 and "Example" in result.output, command
