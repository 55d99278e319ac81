"""Hostile and faulty maps: the fuzz harness (bounded, property-based) and one regression test
per class of broken promise it found (issue 12)."""

from __future__ import annotations

import importlib.util
import io
import json
import random
import subprocess
import sys
import zipfile
import zlib
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from sfmap_format import _hdf5, open_map

from . import fuzz

REPO = Path(__file__).resolve().parents[1]
VALID = REPO / "spec" / "conformance" / "valid"


def _generator():
    spec = importlib.util.spec_from_file_location("generate", REPO / "spec/conformance/generate.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _sfmap(*args: str) -> subprocess.CompletedProcess[str]:
    """The real command line (its entry point maps errors to one line and an exit code)."""
    return subprocess.run([sys.executable, "-c", "from sfmap_tools.cli.app import main; main()",
                           *args], check=False, capture_output=True, text=True, timeout=120)


@settings(max_examples=30, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(st.sampled_from(fuzz.SEEDS), st.integers(0, 2 ** 32))
# found by this test: a flipped manifest byte left frames naming an undeclared depth camera,
# and densify raised KeyError instead of naming frame and field (CORE-6)
@example(seed_file=VALID / "avif_images.sfmap.h5", seed=55658)
def test_mutated_maps_keep_every_promise(tmp_path, monkeypatch, seed_file, seed):
    monkeypatch.setattr(_hdf5, "PROBE_TIMEOUT_S", 0.5)  # corpus files probe in milliseconds
    rng = random.Random(seed)
    mutation, data = fuzz.mutate(seed_file, rng)
    target = tmp_path / f"case-{seed}{seed_file.name[seed_file.name.index('.'):]}"
    target.write_bytes(data)
    fuzz.prepare(tmp_path)
    for command in fuzz.commands(target, tmp_path):
        problem = fuzz.check(command, mutation, data, target)
        assert problem is None, str(problem)


def test_corrupt_deflate_is_one_error_line(tmp_path):
    edit = _generator().ZipEdit(VALID / "multi_session.sfmap.zip")
    payload, method = edit.members["frames/t_world_cam.npy"]
    edit.members["frames/t_world_cam.npy"] = (payload, method)
    path = tmp_path / "bad.sfmap.zip"
    edit.save(path)
    raw = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as archive:
        info = archive.getinfo("frames/t_world_cam.npy")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    raw[start:start + 8] = b"\xff" * 8  # the deflate stream, not the header
    path.write_bytes(bytes(raw))
    result = _sfmap("info", str(path))
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert result.stderr.count("error:") == 1 and "corrupt" in result.stderr


def test_not_an_sfmap_file_exits_2(tmp_path):
    plain = tmp_path / "plain.h5"
    with h5py.File(plain, "w") as handle:
        handle["x"] = np.arange(3)
    broken = tmp_path / "broken.sfmap.zip"
    broken.write_bytes(b"PK\x03\x04" + b"\0" * 100)
    for path in (plain, broken):
        result = _sfmap("info", str(path))
        assert result.returncode == 2, result.stderr
        assert "Traceback" not in result.stderr and "error:" in result.stderr


@pytest.mark.parametrize("kind", ["external_link", "soft_link", "external_storage", "virtual"])
def test_hdf5_maps_cannot_point_at_other_files(tmp_path, kind):
    path = tmp_path / "m.sfmap.h5"
    path.write_bytes((VALID / "minimal.sfmap.h5").read_bytes())
    secret = tmp_path / "secret.bin"
    secret.write_bytes(b"secret" * 100)
    with h5py.File(path, "a") as handle:
        if kind == "external_link":
            handle["extensions/leak"] = h5py.ExternalLink(str(secret), "/")
        elif kind == "soft_link":
            handle["extensions/loop"] = h5py.SoftLink("/extensions/loop")
        elif kind == "external_storage":
            handle.create_dataset("extensions/raw", shape=(600,), dtype="u1",
                                  external=[(str(secret), 0, 600)])
        else:
            layout = h5py.VirtualLayout(shape=(3,), dtype="f8")
            layout[:] = h5py.VirtualSource(str(secret), "x", shape=(3,))
            handle.create_virtual_dataset("extensions/virtual", layout)
    with pytest.raises(Exception) as caught:
        open_map(path)
    assert "not allowed" in str(caught.value) or "other file" in str(caught.value)


def test_huge_npy_header_is_refused_before_allocation(tmp_path):
    edit = _generator().ZipEdit(VALID / "minimal.sfmap.zip")
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False,
                                                  "shape": (10 ** 12, 3)})
    edit.members["frames/t_world_cam.npy"] = (b"\x93NUMPY\x01\x00" + header.getvalue()[8:],
                                              zipfile.ZIP_DEFLATED)
    path = tmp_path / "huge.sfmap.zip"
    edit.save(path)
    result = _sfmap("frames", str(path), "--json")
    assert result.returncode == 1 and "Traceback" not in result.stderr


def _declare_deflated(path: Path, names: set[str], expanded: bytes) -> None:
    """Turn the stored members ``names`` of the zip ``path`` (each holding the raw deflate
    data of ``expanded``) into deflated members: method, CRC and size patched in the local
    and central headers, so that a bomb costs one compression instead of hundreds."""
    raw = bytearray(path.read_bytes())
    patch = ((8).to_bytes(2, "little"), zlib.crc32(expanded).to_bytes(4, "little"),
             len(expanded).to_bytes(4, "little"))
    with zipfile.ZipFile(path) as archive:
        offsets = [i.header_offset for i in archive.infolist() if i.filename in names]
    for at in offsets:  # local headers: method at 8, CRC at 14, expanded size at 22
        raw[at + 8:at + 10], raw[at + 14:at + 18], raw[at + 22:at + 26] = patch
    end = raw.rindex(b"PK\x05\x06")
    at = int.from_bytes(raw[end + 16:end + 20], "little")
    while raw[at:at + 4] == b"PK\x01\x02":  # central entries: 10, 16, 24
        lengths = [int.from_bytes(raw[at + k:at + k + 2], "little") for k in (28, 30, 32)]
        if raw[at + 46:at + 46 + lengths[0]].decode() in names:
            raw[at + 10:at + 12], raw[at + 16:at + 20], raw[at + 24:at + 28] = patch
        at += 46 + sum(lengths)
    path.write_bytes(bytes(raw))


def test_many_small_members_cannot_add_up_to_a_bomb(tmp_path):
    edit = _generator().ZipEdit(VALID / "minimal.sfmap.zip")
    buffer = io.BytesIO()
    np.save(buffer, np.zeros(16 << 20, np.uint8))
    zeros = buffer.getvalue()
    packer = zlib.compressobj(6, zlib.DEFLATED, -15)
    deflated = packer.compress(zeros) + packer.flush()
    pads = {f"extensions/pad{k}.npy" for k in range(300)}
    for name in pads:  # 300 x 16 MiB of zeros, each well under the per-member limits
        edit.members[name] = (deflated, zipfile.ZIP_STORED)
    path = tmp_path / "bomb.sfmap.zip"
    edit.save(path)
    _declare_deflated(path, pads, zeros)
    with zipfile.ZipFile(path) as archive:  # a real zip of deflated members
        assert archive.getinfo("extensions/pad7.npy").compress_type == zipfile.ZIP_DEFLATED
        assert archive.read("extensions/pad7.npy") == zeros
    assert path.stat().st_size < 20 << 20
    result = _sfmap("info", str(path))
    assert result.returncode == 1 and "decompression bomb" in result.stderr


def test_hostile_strings_are_printed_as_data(tmp_path):
    edit = _generator().ZipEdit(VALID / "minimal.sfmap.zip")
    manifest = edit.manifest
    manifest["sessions"][0]["name"] = "[/]\x1b]0;owned\x07\nerror: fake [bold]x[/]"
    edit.set_manifest(manifest)
    path = tmp_path / "hostile.sfmap.zip"
    edit.save(path)
    info = _sfmap("info", str(path))
    assert info.returncode == 0, info.stderr
    assert "\x1b" not in info.stdout and "\\x1b" in info.stdout
    assert "\nerror: fake" not in info.stdout and "[/]" in info.stdout
    frames = _sfmap("frames", str(path), "--json")
    assert frames.returncode == 0
    json.loads(frames.stdout, parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    # A NaN pose is refused on open, naming the frame (it used to give invalid JSON, exit 0).
    t = edit.array("frames/t_world_cam")
    t[0, 0] = np.nan
    edit.set_array("frames/t_world_cam", t)
    edit.save(path)
    frames = _sfmap("frames", str(path), "--json")
    assert frames.returncode == 1 and "frames[s0-0000].t_world_cam" in frames.stderr
    assert "POSE-1" in frames.stderr and frames.stdout == ""


def test_csv_cells_cannot_start_a_formula():
    from sfmap_tools.cli.common import csv_cell

    assert [csv_cell(v) for v in ("=cmd|calc!A0", "+1", "-x", "@SUM(1)", "\tx", "ok")] == [
        "'=cmd|calc!A0", "'+1", "'-x", "'@SUM(1)", "'\tx", "ok"]
    assert csv_cell(-2.5) == -2.5


def test_sparse_huge_hdf5_dataset_is_refused_before_reading(tmp_path):
    path = tmp_path / "sparse.sfmap.h5"
    path.write_bytes((VALID / "minimal.sfmap.h5").read_bytes())
    with h5py.File(path, "a") as handle:  # 8 GB declared, a few kB on disk
        handle.create_dataset("extensions/huge", shape=(10 ** 9,), dtype="f8", chunks=(4096,))
    assert path.stat().st_size < 200_000
    with pytest.raises(Exception, match="declares 8000000000 bytes"):
        open_map(path)


def test_names_and_versions_are_checked_to_the_letter():
    from sfmap_format._zip import check_member_name
    from sfmap_format.manifest import _VERSION
    from sfmap_format.model import ID_PATTERN

    assert check_member_name("./images/a.jpg") and check_member_name("images//a.jpg")
    assert check_member_name("images/a.jpg") is None
    assert ID_PATTERN.match("frame-1\n") is None and ID_PATTERN.match("frame-1")
    assert _VERSION.match("\u0661.\u0660") is None and _VERSION.match("1.1")


def test_a_datum_no_reader_accepts_cannot_be_written():
    from sfmap_format import Datum, FormatError

    with pytest.raises(FormatError, match="not a 3-D geographic CRS"):
        Datum(origin_lat_deg=48.0, origin_lon_deg=11.0, origin_height_m=500.0, crs="EPSG:3857")
    assert Datum(origin_lat_deg=48.0, origin_lon_deg=11.0, crs="EPSG:4937").crs == "EPSG:4937"
