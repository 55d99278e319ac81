"""One boundary where types are checked: every manifest field and every stored array replaced
by a value of the wrong JSON / HDF5 / .npy kind is a :class:`FormatError` naming the field,
from the reader and from the validator, never another exception (issue 25).

The corpus maps are the seeds; hypothesis picks the field and the wrong value.
"""

from __future__ import annotations

import io
import json
import shutil
import zipfile
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sfmap_format import FormatError, SfmapError, open_map, validate
from sfmap_format._json import canonical_json, sha256_hex
from sfmap_format.manifest import Manifest

from .fuzz import json_paths

CORPUS = Path(__file__).resolve().parents[1] / "spec" / "conformance" / "valid"
ZIP_SEEDS = ["multi_session", "descriptor_sets", "optional_extension", "depth_sigma",
             "fisheye_camera", "local_datum", "webp_images"]
HDF5_SEEDS = ["multi_session", "descriptor_sets", "optional_extension", "depth_sigma"]
#: Free-form JSON the spec leaves to writers: any value is valid there.
FREE_FORM = ("parameters", "result", "data", "inputs")

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=False)
    | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner,
                                                                  max_size=3),
    max_leaves=6)


def _manifest(seed: str) -> dict[str, Any]:
    with zipfile.ZipFile(CORPUS / f"{seed}.sfmap.zip") as archive:
        return json.loads(archive.read("manifest.json"))


def _touch_everything(path: Path) -> None:
    """Every read a tool makes: frames, blobs, depth, descriptors, extensions, the index."""
    with open_map(path) as sfmap:
        for i in range(len(sfmap)):
            sfmap.frame(i)
            sfmap.image(i)
            sfmap.depth(i)
            sfmap.depth_sigma(i)
        for name in sfmap.descriptor_sets:
            np.asarray(sfmap.descriptors(name)[:])
            sfmap.descriptor_rows(name, np.arange(len(sfmap)))
            sfmap.descriptor_params(name)
        for name in sfmap.extensions:
            sfmap.extension_arrays(name)
        if sfmap.spatial_index is not None:
            sfmap.spatial_index.within_box(np.full(3, -np.inf), np.full(3, np.inf))


def _names_a_field(exc: SfmapError, keys: list[str]) -> bool:
    text = str(exc)
    return any(key in text for key in keys)


@settings(max_examples=300, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.sampled_from(ZIP_SEEDS), pick=st.integers(0, 10**6), value=json_values)
def test_every_manifest_field_of_a_wrong_kind_is_a_format_error(seed: str, pick: int,
                                                                 value: Any) -> None:
    manifest = _manifest(seed)
    paths = [p for p in json_paths(manifest) if not any(k in FREE_FORM for k in p[:-1])]
    path = paths[pick % len(paths)]
    node = manifest
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    try:
        Manifest.from_json(json.dumps(manifest).encode())
    except FormatError as exc:
        keys = [k for k in path if isinstance(k, str)] or ["manifest"]
        assert _names_a_field(exc, keys[-2:] + ["manifest"]), (path, str(exc))


#: Wrong kinds of stored array: (name, maker of the replacement from the original).
WRONG_KINDS = {
    "scalar": lambda a: np.asarray(a.reshape(-1)[:1]).reshape(()) if a.size else np.float64(1),
    "empty": lambda a: np.zeros((0,) + a.shape[1:], a.dtype),
    "one_more_axis": lambda a: a[..., None],
    "flattened": lambda a: a.reshape(-1),
    "float_for_int": lambda a: a.astype(np.float64) if a.dtype.kind in "iub" else a.astype(
        np.int32) if a.dtype.kind == "f" else np.zeros(a.shape, np.float32),
    "bool": lambda a: np.zeros(a.shape, bool),
    "strings": lambda a: np.full(a.shape or (1,), "x"),
    "complex": lambda a: np.zeros(a.shape, np.complex64),
    "big_endian": lambda a: a.astype(a.dtype.newbyteorder(">")) if a.dtype.kind in "iuf"
    else a,
    "truncated_rows": lambda a: a[:-1] if a.ndim and len(a) else a,
}


def _zip_members(path: Path) -> dict[str, tuple[bytes, int]]:
    with zipfile.ZipFile(path) as archive:
        return {i.filename: (archive.read(i), i.compress_type) for i in archive.infolist()}


def _save_zip(members: dict[str, tuple[bytes, int]], target: Path) -> None:
    with zipfile.ZipFile(target, "w") as archive:
        for name, (data, compression) in members.items():
            archive.writestr(name, data, compress_type=compression)


def _check(path: Path, location: str) -> None:
    """Reader and validator both end in a FormatError naming the array (or read fine)."""
    report = validate(path)
    assert report.exit_code in (0, 1, 2)
    try:
        _touch_everything(path)
    except (FormatError, KeyError, IndexError) as exc:
        if isinstance(exc, FormatError):
            leaf = location.rsplit("/", 1)[-1]
            assert leaf in str(exc) or "frames[" in str(exc) or "INT-" in str(exc) or \
                "CORE-" in str(exc), (location, str(exc))
        else:
            raise AssertionError(f"{location}: {type(exc).__name__}: {exc}") from None


@settings(max_examples=120, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(seed=st.sampled_from(ZIP_SEEDS), pick=st.integers(0, 10**6),
       kind=st.sampled_from(sorted(WRONG_KINDS)))
def test_every_npy_member_of_a_wrong_kind_is_a_format_error(tmp_path: Path, seed: str,
                                                            pick: int, kind: str) -> None:
    members = _zip_members(CORPUS / f"{seed}.sfmap.zip")
    arrays = sorted(n for n in members if n.endswith(".npy"))
    name = arrays[pick % len(arrays)]
    original = np.load(io.BytesIO(members[name][0]), allow_pickle=False)
    replacement = WRONG_KINDS[kind](original)
    buffer = io.BytesIO()
    np.save(buffer, replacement, allow_pickle=False)
    members[name] = (buffer.getvalue(), members[name][1])
    target = tmp_path / f"case-{seed}-{kind}.sfmap.zip"
    _save_zip(members, target)
    _check(target, name[:-4])


def _hdf5_datasets(path: Path) -> list[str]:
    found: list[str] = []
    with h5py.File(path, "r") as handle:
        handle.visititems(lambda n, o: found.append(n) if isinstance(o, h5py.Dataset) else None)
    return sorted(found)


#: Wrong HDF5 kinds beyond the numeric ones: variable-length strings, vlen of another type,
#: a compound, and a scalar string.
HDF5_KINDS = sorted(WRONG_KINDS) + ["vlen_strings", "vlen_float", "compound", "scalar_string"]


def _hdf5_replacement(handle: h5py.File, name: str, kind: str) -> None:
    original = handle[name][()]
    del handle[name]
    if kind == "vlen_strings":
        handle.create_dataset(name, data=np.array(["ab"] * max(1, np.size(original)),
                                                  dtype=object),
                              dtype=h5py.string_dtype("utf-8"))
    elif kind == "vlen_float":
        data = np.empty(max(1, len(original) if np.ndim(original) else 1), dtype=object)
        data[:] = [np.zeros(2, np.float32)] * len(data)
        handle.create_dataset(name, data=data, dtype=h5py.vlen_dtype(np.float32))
    elif kind == "compound":
        handle.create_dataset(name, data=np.zeros(3, [("a", "<i4"), ("b", "<f8")]))
    elif kind == "scalar_string":
        handle.create_dataset(name, data="text", dtype=h5py.string_dtype("utf-8"))
    else:
        array = np.asarray(original)
        if array.dtype == object:  # blobs: a plain byte array of their first element
            array = np.asarray(array.reshape(-1)[0] if array.size else np.zeros(1, np.uint8))
        if array.dtype.kind == "O" or array.dtype.kind == "S":
            array = np.zeros(3, np.uint8)
        replacement = WRONG_KINDS[kind](array)
        if replacement.dtype.kind == "U":
            handle.create_dataset(name, data=replacement.astype(object),
                                  dtype=h5py.string_dtype("utf-8"))
        else:
            handle.create_dataset(name, data=replacement)


@settings(max_examples=120, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(seed=st.sampled_from(HDF5_SEEDS), pick=st.integers(0, 10**6),
       kind=st.sampled_from(HDF5_KINDS))
def test_every_hdf5_dataset_of_a_wrong_kind_is_a_format_error(tmp_path: Path, seed: str,
                                                              pick: int, kind: str) -> None:
    source = CORPUS / f"{seed}.sfmap.h5"
    datasets = [n for n in _hdf5_datasets(source) if n != "manifest"]
    name = datasets[pick % len(datasets)]
    target = tmp_path / f"case-{seed}-{kind}.sfmap.h5"
    shutil.copy(source, target)
    with h5py.File(target, "r+") as handle:
        _hdf5_replacement(handle, name, kind)
    _check(target, name)


@pytest.mark.parametrize("seed", ["multi_session"])
def test_the_three_replayed_causes(tmp_path: Path, seed: str) -> None:
    """The crashes of issue 25's corpus: a scalar and a string image dataset (HDF5), and
    duplicate integers in score_names."""
    for kind in ("scalar", "vlen_strings"):
        target = tmp_path / f"{kind}.sfmap.h5"
        shutil.copy(CORPUS / f"{seed}.sfmap.h5", target)
        with h5py.File(target, "r+") as handle:
            _hdf5_replacement(handle, "frames/image", kind)
        report = validate(target)
        assert report.exit_code == 1 and "CORE-3" in report.requirements_broken
        with pytest.raises(FormatError, match="frames/image"):
            _touch_everything(target)
    members = _zip_members(CORPUS / f"{seed}.sfmap.zip")
    manifest = json.loads(members["manifest.json"][0])
    manifest["score_names"] = [7, 7]
    payload = canonical_json(manifest)
    members["manifest.json"] = (payload, zipfile.ZIP_DEFLATED)
    members["manifest.sha256"] = (sha256_hex(payload).encode(), zipfile.ZIP_STORED)
    target = tmp_path / "scores.sfmap.zip"
    _save_zip(members, target)
    report = validate(target)
    assert report.exit_code == 1
    assert any("score_names" in f.location for f in report.errors)
    with pytest.raises(FormatError, match="score_names"):
        open_map(target)
