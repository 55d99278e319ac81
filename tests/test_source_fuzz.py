"""Damaged and crafted importer sources (issue 12): a bounded fuzz run through ``build``, and
one regression test per class it found (type confusion in the generic manifest, paths that
leave the source folder, FIFOs, binary YAML, COLMAP overflows, bad calibration and CRS)."""

from __future__ import annotations

import json
import os
import random
import shutil
import threading
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sfmap_format import Datum, open_map
from sfmap_tools.build import SourceError, build

from . import fuzz_sources

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="the fuzzer forks children")


@pytest.fixture(scope="module")
def seeds(tmp_path_factory) -> dict[str, fuzz_sources.Seed]:
    return fuzz_sources.make_seeds(tmp_path_factory.mktemp("seeds"))


def _copy(seed: fuzz_sources.Seed, tmp_path: Path) -> Path:
    target = tmp_path / "source"
    fuzz_sources._copy_seed(seed, target)
    return target


def _rewrite(path: Path, text: str) -> None:
    path.unlink()  # hard-linked to the seed: never write through it
    path.write_text(text)


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(st.integers(0, 2 ** 32))
def test_damaged_sources_keep_every_promise(tmp_path, seeds, seed):
    rng = random.Random(seed)
    target = tmp_path / f"case-{seed}"
    outside = next(iter(seeds.values())).folder.parents[1] / "outside.jpg"
    if not outside.exists():
        outside = tmp_path / "outside.jpg"
        outside.write_bytes(fuzz_sources.SECRET * 64)
    mutation, chosen = fuzz_sources.mutate_case(seeds, rng, target, outside)
    options = fuzz_sources.options_for(chosen, target)
    outcome = fuzz_sources.in_child(lambda: fuzz_sources.build_outcome(target, tmp_path, options))
    assert not outcome.startswith("broken"), f"{mutation}: {outcome}"


@pytest.mark.parametrize(("edit", "message"), [
    (lambda m: m["session"].update(id=7), "'session.id': must be a str, not int"),
    (lambda m: m["poses"].update(file=["poses.txt"]), "'poses.file': must be a str, not list"),
    (lambda m: m.update(poses=["poses.txt"]), "'poses' must be an object"),
    (lambda m: m["poses"].update(rate_hz=True), "'poses.rate_hz': has the wrong type"),
    (lambda m: m["depth"].update(unit_m="1"), "'depth.unit_m': must be a int or float"),
    (lambda m: m["depth"].update(unit_m=-1), "is not a unit in metres"),
    (lambda m: m.update(tolerance_s=1e300), "is not a tolerance in seconds"),
    (lambda m: m.update(camera="/etc/passwd"), "points outside the source folder"),
    (lambda m: m["poses"].update(file="../../poses.txt"), "points outside the source folder"),
    (lambda m: m.update(gnss="C:\\gnss.csv"), "points outside the source folder"),
])
def test_generic_manifest_fields_are_typed_and_contained(tmp_path, seeds, edit, message):
    source = _copy(seeds["generic"], tmp_path)
    manifest = json.loads((source / "sfmap-import.json").read_text())
    edit(manifest)
    _rewrite(source / "sfmap-import.json", json.dumps(manifest))
    with pytest.raises(SourceError, match=message):
        build(source, tmp_path / "out.sfmap.zip", datum=Datum.local())
    assert not (tmp_path / "out.sfmap.zip").exists()


def test_deeply_nested_json_is_a_clear_error(tmp_path, seeds):
    source = _copy(seeds["generic"], tmp_path)
    _rewrite(source / "camera.json", "[" * 100_000 + "]" * 100_000)
    with pytest.raises(SourceError, match="camera.json: not a camera JSON"):
        build(source, tmp_path / "out.sfmap.zip", datum=Datum.local())


def test_listed_paths_outside_the_source_are_dropped_not_read(tmp_path, seeds):
    source = _copy(seeds["tum"], tmp_path)
    secret = tmp_path / "secret.jpg"
    shutil.copy(next((source / "rgb").iterdir()), secret)  # a real image, outside the source
    lines = (source / "rgb.txt").read_text().splitlines()
    stamp = lines[0].split()[0]
    _rewrite(source / "rgb.txt", "\n".join([f"{stamp} ../secret.jpg", *lines[1:]]) + "\n")
    summary = build(source, tmp_path / "out.sfmap.zip", datum=Datum.local(),
                    importer_options={"camera_file": source / "camera.json"})
    assert summary.frames_written == len(lines) - 1
    assert any("outside the source folder" in reason for reason in summary.dropped)


def test_a_listed_name_with_a_nul_byte_drops_that_frame(tmp_path, seeds):
    """Found by the source fuzzer (``tum rgb.txt zero``): os.stat raises ValueError, not
    OSError, for a NUL in a path."""
    source = _copy(seeds["tum"], tmp_path)
    lines = (source / "rgb.txt").read_text().splitlines()
    stamp, name = lines[0].split()
    _rewrite(source / "rgb.txt", "\n".join([f"{stamp} \0{name[1:]}", *lines[1:]]) + "\n")
    summary = build(source, tmp_path / "out.sfmap.zip", datum=Datum.local(),
                    importer_options={"camera_file": source / "camera.json"})
    assert summary.frames_written == len(lines) - 1 and sum(summary.dropped.values()) == 1


@pytest.mark.parametrize("name", ["x" * 300, "a\0b.jpg"])
def test_a_listed_name_the_system_cannot_look_up_is_dropped(tmp_path, seeds, name):
    """Found by the source fuzzer (``nerfstudio_ply transforms.json json``): a name longer
    than a file name may be made ``Path.is_file`` raise OSError (ENAMETOOLONG)."""
    source = _copy(seeds["nerfstudio_ply"], tmp_path)
    transforms = json.loads((source / "transforms.json").read_text())
    transforms["frames"][0]["file_path"] = name
    _rewrite(source / "transforms.json", json.dumps(transforms))
    summary = build(source, tmp_path / "out.sfmap.zip", datum=Datum.local())
    assert summary.frames_written == len(transforms["frames"]) - 1
    transforms["ply_file_path"] = name
    _rewrite(source / "transforms.json", json.dumps(transforms))
    summary = build(source, tmp_path / "out.sfmap.zip", datum=Datum.local(), overwrite=True)
    assert summary.frames_with_depth == 0
    assert any("ply_file_path" in w and "is not a file" in w for w in summary.warnings)
    if "kapture" in seeds:  # the same name where kapture lists an image
        source = _copy(seeds["kapture"], tmp_path / "k")
        records = (source / "sensors" / "records_camera.txt").read_text().splitlines()
        stamp, sensor, _ = records[-1].split(",")
        _rewrite(source / "sensors" / "records_camera.txt",
                 "\n".join([*records[:-1], f"{stamp},{sensor}, {name}"]) + "\n")
        summary = build(source, tmp_path / "k.sfmap.zip", datum=Datum.local())
        assert summary.dropped == {"image file missing": 1}
    source = _copy(seeds["tum"], tmp_path / "t")  # and where TUM lists a depth image
    lines = (source / "depth.txt").read_text().splitlines()
    first = next(k for k, line in enumerate(lines) if not line.startswith("#"))
    lines[first] = f"{lines[first].split()[0]} {name}"
    _rewrite(source / "depth.txt", "\n".join(lines) + "\n")
    summary = build(source, tmp_path / "t.sfmap.zip", datum=Datum.local(),
                    importer_options={"camera_file": source / "camera.json"})
    assert summary.without_depth == {"depth file missing": 1}


def test_colmap_image_names_that_leave_the_folder_are_dropped(tmp_path, seeds):
    source = _copy(seeds["colmap_txt"], tmp_path)
    text = (source / "sparse" / "images.txt").read_text()
    first = text.split("\n", 1)[0].split()[-1]
    _rewrite(source / "sparse" / "images.txt", text.replace(first, f"/etc/{first}", 1))
    summary = build(source, tmp_path / "out.sfmap.zip", datum=Datum.local())
    assert any("outside the images folder" in reason for reason in summary.dropped)


def _with_watchdog(seconds: float):
    """Fail (instead of hanging the suite) if the build blocks on a FIFO."""
    timer = threading.Timer(seconds, lambda: os.kill(os.getpid(), 9))
    timer.daemon = True
    return timer


def test_a_fifo_among_the_images_is_skipped_and_a_fifo_poses_file_refused(tmp_path, seeds):
    source = _copy(seeds["generic"], tmp_path)
    image = sorted((source / "images").iterdir())[1]
    image.unlink()
    os.mkfifo(image)
    watchdog = _with_watchdog(120)
    watchdog.start()
    try:
        summary = build(source, tmp_path / "out.sfmap.zip", datum=Datum.local())
        assert summary.frames_written == len(list((source / "images").iterdir())) - 1
        (source / "poses.txt").unlink()
        os.mkfifo(source / "poses.txt")
        with pytest.raises(SourceError, match="not a regular file"):
            build(source, tmp_path / "out2.sfmap.zip", datum=Datum.local())
    finally:
        watchdog.cancel()


def test_binary_yaml_camera_is_a_clear_error(tmp_path, seeds):
    source = _copy(seeds["generic"], tmp_path)
    manifest = json.loads((source / "sfmap-import.json").read_text())
    manifest["camera"] = "camera.yaml"
    _rewrite(source / "sfmap-import.json", json.dumps(manifest))
    (source / "camera.yaml").write_bytes(b"%YAML:1.0\n" + bytes(range(256)) * 8)
    with pytest.raises(SourceError, match="camera.yaml"):
        build(source, tmp_path / "out.sfmap.zip", datum=Datum.local())


def test_colmap_point_ids_with_the_high_bit_set_still_read(tmp_path, seeds):
    source = _copy(seeds["colmap_bin"], tmp_path)
    path = source / "sparse" / "points3D.bin"
    data = bytearray(path.read_bytes())
    data[8 + 7] |= 0x80  # the first point id, as a flipped bit would leave it
    path.unlink()
    path.write_bytes(bytes(data))
    summary = build(source, tmp_path / "out.sfmap.zip", datum=Datum.local())
    assert summary.frames_written > 0


def test_a_truncated_colmap_points_line_names_file_and_line(tmp_path, seeds):
    source = _copy(seeds["colmap_txt"], tmp_path)
    path = source / "sparse" / "points3D.txt"
    lines = path.read_text().splitlines()
    lines[-1] = " ".join(lines[-1].split()[:3])  # cut inside the coordinates: ID X Y
    _rewrite(path, "\n".join(lines) + "\n")
    with pytest.raises(SourceError, match=r"points3D.txt:\d+: expected POINT3D_ID X Y Z"):
        build(source, tmp_path / "out.sfmap.zip", datum=Datum.local())


def test_kitti_calibration_without_a_baseline_is_refused(tmp_path, seeds):
    if "kitti" not in seeds:
        pytest.skip("../shared/data/kitti is not present")
    source = _copy(seeds["kitti"], tmp_path)
    lines = (source / "calib.txt").read_text().splitlines()  # unlabelled rows: P0, P1
    fields = lines[1].split()
    fields[3] = "0"  # P1[0,3] = -f * baseline
    lines[1] = " ".join(fields)
    _rewrite(source / "calib.txt", "\n".join(lines) + "\n")
    with pytest.raises(SourceError, match="calib.txt: P0/P1 give focal .* baseline -?0 m"):
        build(source, tmp_path / "out.sfmap.zip", datum=Datum.local())


def test_kapture_gnss_sensor_with_an_unknown_crs_is_refused(tmp_path, seeds):
    if "kapture" not in seeds:
        pytest.skip("../shared/data/kapture_samples is not present")
    source = _copy(seeds["kapture"], tmp_path)
    path = source / "sensors" / "sensors.txt"
    text = path.read_text()
    assert "EPSG:4326" in text
    _rewrite(path, text.replace("EPSG:4326", "EPSG:99999999"))
    with pytest.raises(SourceError, match="CRS pyproj does not know"):
        build(source, tmp_path / "out.sfmap.zip")


def test_the_seeds_themselves_build(tmp_path, seeds):
    for name, seed in seeds.items():
        out = tmp_path / f"{name}.sfmap.zip"
        build(seed.folder, out, datum=Datum.local(),
              importer_options=fuzz_sources.options_for(seed, seed.folder))
        with open_map(out) as m:
            assert len(m) >= 3, name
