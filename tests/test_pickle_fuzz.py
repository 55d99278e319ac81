"""Hostile pickles (issue 12): every crafted attack is refused before it allocates or runs
anything, wrong-typed fields name themselves, and a bounded fuzz run keeps every promise.

Each case runs in a forked child with an address-space limit (``tests/fuzz_pickle.py``): an
input that makes the loader try to take gigabytes fails the test instead of the machine."""

from __future__ import annotations

import pickle
import random
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sfmap_tools.build import SourceError, build
from sfmap_tools.importers.safe_pickle import ForbiddenPickleError, load_pickle

from . import fuzz_pickle

#: What each crafted attack's refusal says (the cause, in the user's words).
EXPECTED = {
    "dtype_state_object_flags": "changes more than the byte order",
    "dtype_object": "refuses dtype |O",
    "dtype_structured_void": "refuses dtype |V8",
    "array_state_short_data": "needs 8000000 bytes, the file has 32",
    "array_state_negative_shape": "not a size",
    "ndarray_called": "not callable",
    "build_on_ordered_dict": "refuses to set the state of a OrderedDict",
    "memo_index_2e28": "expected a dict",  # loads (cheaply) as the int 1, then is not a map
    "bytearray8_huge": "a byte array of 1099511627776 bytes in a file of 12",
    "binbytes8_huge": "not a readable pickle",
    "scalar_tensor_on_empty_storage": "needs 1 elements, its storage has 0",
    "tensor_past_storage": "needs 6 elements, its storage has 4",
    "stride0_tensor_9gb": "a tensor would take 7629 MiB",
    "storage_count_past_file": "more than the file holds",
    "nested_storage_stream": "refuses to load torch.storage._load_from_bytes",
    "torch_zip_deflated_storage": "would take 400 MiB",
    "forbidden_global": "refuses to load os.system",
    "deep_nesting": "expected a dict",
    "deep_nesting_in_a_field": "'tstamps' is a list, not numbers",
    "image_count_as_int": "'image'[0] is a int, not encoded bytes",
}


def test_every_crafted_attack_has_an_expectation():
    assert sorted(fuzz_pickle.crafted()) == sorted(EXPECTED)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_crafted_pickles_are_refused_within_the_memory_limit(tmp_path, name):
    outcome = fuzz_pickle.run_case("map", "sf_map.pkl", fuzz_pickle.crafted()[name], tmp_path)
    assert outcome.startswith("refused: "), outcome
    assert str(tmp_path / "source" / "sf_map.pkl") in outcome and EXPECTED[name] in outcome


@settings(max_examples=80, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(st.integers(0, 2 ** 32))
def test_mutated_pickles_keep_every_promise(tmp_path, seed):
    folder, name, mutation, data = fuzz_pickle.mutate(random.Random(seed))
    outcome = fuzz_pickle.run_case(folder, name, data, tmp_path)
    assert not outcome.startswith("broken"), f"{mutation} of {name}: {outcome}"


def test_numpy_pickles_of_every_protocol_load_exactly(tmp_path):
    values = {"f8": np.arange(12.0).reshape(3, 4), "be": np.arange(5, dtype=">i4"),
              "fortran": np.asfortranarray(np.arange(6.0).reshape(2, 3)),
              "bool": np.array([True, False]), "empty": np.zeros((0, 3)),
              "complex": np.array([1 + 2j]), "scalar": np.float32(2.5), "bytes": [b"", b"ab"]}
    for protocol in range(pickle.HIGHEST_PROTOCOL + 1):
        blob = pickle.dumps(values, protocol=protocol)
        (tmp_path / "x.pkl").write_bytes(blob)
        loaded, reference = load_pickle(tmp_path / "x.pkl"), pickle.loads(blob)
        for key, value in reference.items():
            if isinstance(value, np.ndarray):
                assert loaded[key].dtype == value.dtype and loaded[key].flags.f_contiguous == \
                    value.flags.f_contiguous
                np.testing.assert_array_equal(loaded[key], value)
            else:
                assert loaded[key] == value


@pytest.mark.parametrize("value", [np.array([1, "a"], dtype=object), np.array(["text"]),
                                   np.zeros(2, dtype=[("a", "f4")]), np.zeros(2, dtype="M8[s]")])
def test_arrays_that_are_not_plain_numbers_are_refused(tmp_path, value):
    (tmp_path / "x.pkl").write_bytes(pickle.dumps({"v": value}, protocol=2))
    with pytest.raises(ForbiddenPickleError, match="refuses dtype"):
        load_pickle(tmp_path / "x.pkl")


def _sf_map(tmp_path, **fields):
    source = tmp_path / "src"
    source.mkdir(exist_ok=True)
    (source / "calib.yaml").write_text((fuzz_pickle.FIXTURES / "map" / "calib.yaml").read_text())
    data = dict(load_pickle(fuzz_pickle.FIXTURES / "map" / "sf_map.pkl"))
    data.update(fields)
    data = {k: v for k, v in data.items() if v is not _DROP}
    (source / "sf_map.pkl").write_bytes(pickle.dumps(data, protocol=4))
    return source


_DROP = object()


@pytest.mark.parametrize(("fields", "message"), [
    ({"image": 10 ** 9}, "'image' is a int, expected a list"),
    ({"image": [b"x", 3, b"y", b"z"]}, r"'image'\[1\] is a int"),
    ({"poses": None}, "'poses' is a NoneType, not numbers"),
    ({"poses": ["a"] * 28}, "'poses' is a list, not numbers"),
    ({"tstamps": [1.0, float("inf"), 2.0, 3.0]}, "'tstamps' holds NaN or infinite"),
    ({"vpr_model": ["eigenplaces"]}, "'vpr_model' is a list, expected a dict"),
    ({"vpr_model": {"method": "x", "size": {"w": 1}}}, "'vpr_model' field 'size' is a dict"),
    ({"descriptor": np.ones((3, 16))}, "not a row for each of the 4 frames"),
    ({"calib": "50 51 31.5 23.5"}, "'calib' is a str, not numbers"),
    ({"xyz_ref": np.zeros(3)}, "not an ECEF point near the Earth's surface"),
    ({"image": [np.zeros(10, np.uint8)] * 4}, "image 0 is not a JPEG"),
])
def test_wrong_typed_sf_map_fields_name_the_field(tmp_path, fields, message):
    with pytest.raises(SourceError, match=message):
        build(_sf_map(tmp_path, **fields), tmp_path / "out.sfmap.h5")
    assert not (tmp_path / "out.sfmap.h5").exists()


def test_frames_sharing_one_large_image_are_refused(tmp_path):
    """N references to one big bytes object would write N copies into the map."""
    big = np.frombuffer(np.random.default_rng(0).bytes(4 << 20), np.uint8)
    with pytest.raises(SourceError, match="referenced repeatedly"):
        build(_sf_map(tmp_path, image=[big] * 4), tmp_path / "out.sfmap.h5")


@pytest.mark.parametrize(("edit", "message"), [
    (lambda d: d.update(stamps=[1.0, 2.0]), "each a dict keyed by keyframe index"),
    (lambda d: d.update(stamps={"a": 1.0}), "keyframe index 'a' is not an integer"),
    (lambda d: d["disps"].pop(3), "keyframe 3 has a time but no 'disps' entry"),
    (lambda d: d["disps"].update({3: np.zeros(5)}), r"'disps'\[3\] has shape \(5,\)"),
    (lambda d: d.update(Tic=np.eye(3)), "'Tic' has 9 values, expected 16"),
])
def test_wrong_typed_depth_video_fields_name_the_field(tmp_path, edit, message):
    source = tmp_path / "video"
    source.mkdir()
    video = fuzz_pickle.FIXTURES / "video"
    (source / "poses_post.txt").write_text((video / "poses_post.txt").read_text())
    data = load_pickle(video / "depth_video.pkl")
    data["disps"] = dict(data["disps"])
    edit(data)
    (source / "depth_video.pkl").write_bytes(pickle.dumps(data, protocol=4))
    with pytest.raises(SourceError, match=message):
        build(source, tmp_path / "out.sfmap.h5", importer_options={
            "images": video / "images", "calib": video / "calib.txt"})


def test_a_crafted_pickle_through_the_cli_is_one_error_line(tmp_path):
    source = tmp_path / "src"
    source.mkdir()
    (source / "sf_map.pkl").write_bytes(fuzz_pickle.crafted()["dtype_state_object_flags"])
    command = [sys.executable, "-c", "from sfmap_tools.cli.app import main; main()", "build",
               str(source), "-o", str(tmp_path / "o.sfmap.h5"), "--local"]
    result = subprocess.run(command, capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 1, result.stderr
    assert "Traceback" not in result.stderr + result.stdout
    lines = [line for line in (result.stderr + result.stdout).splitlines() if line.strip()]
    assert lines[0].startswith("error: ") and "byte order" in result.stderr + result.stdout
