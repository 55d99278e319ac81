import numpy as np
import pytest

from sfmap_format import (
    FormatError,
    MapWriter,
    NewerMinorVersionWarning,
    TargetExistsError,
    open_map,
)
from sfmap_format.convert import convert

from .conftest import CAMERA, DATUM, DEPTH_CAMERA, write_test_map


def _logical(path):
    """Everything a map holds, blobs included, minus the encoding and the writer version."""
    with open_map(path) as m:
        manifest = m.manifest.to_dict()
        manifest.pop("writer")
        return {
            "manifest": manifest,
            "columns": {name: np.asarray(getattr(m.frames, name)).tolist()
                        for name in ("frame_id", "session_id", "timestamp_ns", "t_world_cam",
                                     "q_world_cam", "image_sha256", "depth_unit_m")},
            "scores": {k: v.tolist() for k, v in m.frames.scores.items()},
            "images": [m.image_bytes(i) for i in range(len(m))],
            "depth": [m.depth_bytes(i) for i in range(len(m))],
            "descriptors": {n: np.asarray(m.descriptors(n)).tobytes() for n in m.descriptor_sets},
            "params": {n: {k: v.tobytes() for k, v in m.descriptor_params(n).items()}
                       for n in m.descriptor_sets},
        }


def test_hdf5_zip_hdf5_round_trip_is_lossless(tmp_path):
    source = write_test_map(tmp_path / "a.sfmap.h5", frames=20)
    convert(source, tmp_path / "b.sfmap.zip")
    convert(tmp_path / "b.sfmap.zip", tmp_path / "c.sfmap.h5")
    original, zipped, back = (_logical(tmp_path / n) for n in
                              ("a.sfmap.h5", "b.sfmap.zip", "c.sfmap.h5"))
    assert original == zipped == back
    assert original["images"][3][:2] == b"\xff\xd8"


def test_reader_gives_lazy_typed_access(small_map):
    with open_map(small_map) as m:
        assert len(m) == 12 and m.encoding == "hdf5"
        frame = m.frame("f00003")
        assert frame.session_id == "s1" and np.allclose(frame.t_world_cam, [6, 0, 0])
        assert m.image(3).shape == (48, 64, 3)
        depth = m.depth(3)
        assert depth.counts.dtype == np.uint16 and depth.camera == DEPTH_CAMERA
        assert np.nanmax(depth.metres) <= 30.0
        rows = m.descriptors("test")
        assert rows.shape == (12, 16) and rows.dtype == np.float16
        assert np.allclose(np.linalg.norm(np.asarray(rows[:4], float), axis=1), 1, atol=1e-2)
        with pytest.raises(KeyError, match="no frame with id"):
            m.frame("nope")
        with pytest.raises(KeyError, match="no descriptor set"):
            m.descriptors("other")


def test_writer_refuses_bad_frames(tmp_path):
    from sfmap_format import Frame, Session
    from sfmap_format.codecs import encode_jpeg

    image = encode_jpeg(np.zeros((48, 64), np.uint8))
    with MapWriter(tmp_path / "x.sfmap.zip", datum=DATUM, cameras=[CAMERA, DEPTH_CAMERA],
                   sessions=[Session(session_id="s")]) as writer:
        good = dict(session_id="s", camera_id="cam", timestamp_ns=0, t_world_cam=[0, 0, 0],
                    q_world_cam=[1, 0, 0, 0])
        writer.add_frame(Frame(frame_id="a", **good), image=image)
        with pytest.raises(FormatError, match="duplicate frame id"):
            writer.add_frame(Frame(frame_id="a", **good), image=image)
        with pytest.raises(FormatError) as wrong_size:
            writer.add_frame(Frame(frame_id="b", **good),
                             image=encode_jpeg(np.zeros((40, 64), np.uint8)))
        assert wrong_size.value.requirement == "IMG-2"
        assert "frames[b].image" in str(wrong_size.value)
        with pytest.raises(FormatError) as bad_quat:
            Frame(frame_id="c", **{**good, "q_world_cam": [1, 0.1, 0, 0]})
        assert bad_quat.value.requirement == "POSE-2"
        with pytest.raises(FormatError):
            Frame(frame_id="d", **{**good, "t_world_cam": [np.nan, 0, 0]})
    with open_map(tmp_path / "x.sfmap.zip") as m:
        assert len(m) == 1


def test_existing_target_is_refused_and_kept(tmp_path, small_map):
    before = small_map.read_bytes()
    with pytest.raises(TargetExistsError):
        write_test_map(small_map, frames=3)
    assert small_map.read_bytes() == before
    write_test_map(small_map, frames=3, overwrite=True)
    with open_map(small_map) as m:
        assert len(m) == 3


def test_error_inside_writer_leaves_nothing(tmp_path):
    target = tmp_path / "broken.sfmap.h5"
    with pytest.raises(RuntimeError, match="boom"):
        with MapWriter(target, datum=DATUM, cameras=[CAMERA], sessions=[]):
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_newer_minor_warns_and_unknown_major_refuses():
    from pathlib import Path

    from sfmap_format import UnsupportedVersionError

    corpus = Path(__file__).resolve().parents[1] / "spec" / "conformance"
    with pytest.warns(NewerMinorVersionWarning):
        with open_map(corpus / "valid" / "newer_minor_version.sfmap.zip") as m:
            assert len(m) == 1
    with pytest.raises(UnsupportedVersionError, match="major 2"):
        open_map(corpus / "invalid" / "wrong_major_version.sfmap.zip")


def test_optional_extension_is_copied_through(tmp_path):
    from pathlib import Path

    corpus = Path(__file__).resolve().parents[1] / "spec" / "conformance"
    convert(corpus / "valid" / "optional_extension.sfmap.zip", tmp_path / "copy.sfmap.h5")
    with open_map(tmp_path / "copy.sfmap.h5") as m:
        ext = m.extensions["org.example.wheel-odometry"]
        assert ext.data == {"units": "m/s"} and not ext.must_understand
        assert np.allclose(m.extension_arrays(ext.name)["speed"], np.linspace(0, 10, 7))


def test_a_map_this_process_wrote_is_opened_without_a_probe_until_it_changes(tmp_path,
                                                                             monkeypatch):
    from sfmap_format import _hdf5

    path = write_test_map(tmp_path / "mine.sfmap.h5", frames=3)
    probed = []
    real = _hdf5._probe_in_child
    monkeypatch.setattr(_hdf5, "_probe_in_child",
                        lambda p, timeout_s: probed.append(p) or real(p, timeout_s))
    with open_map(path) as m:
        assert len(m) == 3
    assert probed == []
    copy = tmp_path / "copy.sfmap.h5"  # the same bytes, not written here: probed
    copy.write_bytes(path.read_bytes())
    with open_map(copy):
        pass
    assert probed == [copy]
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # changed after the write
    with pytest.raises(FormatError):
        open_map(path)
    assert probed == [copy, path]
