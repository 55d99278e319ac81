"""Redaction (spec REDACT): faces and plates replaced before encoding, the record and the
per-frame counts in both encodings, and every command that writes images keeping them."""

import json
import uuid
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from sfmap_format import (
    Camera,
    Datum,
    FormatError,
    Frame,
    MapWriter,
    Redaction,
    RedactionDetector,
    RedactionPass,
    Session,
    open_map,
    validate,
)
from sfmap_format.codecs import decode_jpeg, encode_jpeg
from sfmap_tools.cli.app import app
from sfmap_tools.common.recode import RecodeOptions, recode_map
from sfmap_tools.redact import RedactOptions, Redactor, covered_share, replace_regions
from sfmap_tools.redact.faces import CenterFace
from sfmap_tools.redact.plates import PlateTexture

from .conftest import shared_data

runner = CliRunner()
SIZE = (320, 240)
PLATE = (180, 150, 276, 174)  # x0, y0, x1, y1 of the generated plate (88 x 16 px of text)
CAMERA = Camera.pinhole("cam", *SIZE, 250.0, 250.0, 159.5, 119.5)


def street_image(seed: int = 0, plate: bool = True) -> np.ndarray:
    """A smooth random texture (no plate-like strokes) with, optionally, a white plate with
    black characters at ``PLATE``."""
    rng = np.random.default_rng(seed)
    pixels = cv2.GaussianBlur(rng.normal(120, 30, (SIZE[1], SIZE[0], 3)).clip(0, 255)
                              .astype(np.uint8), (9, 9), 0)
    if plate:
        x0, y0, x1, y1 = PLATE
        cv2.rectangle(pixels, (x0, y0), (x1, y1), (235, 235, 235), -1)
        cv2.putText(pixels, "KA AB 123", (x0 + 4, y1 - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                    (20, 20, 20), 2)
    return pixels


def plate_map(path: Path, frames: int = 3, plates: bool = True,
              datum: Datum | None = None) -> Path:
    with MapWriter(path, datum=datum or Datum.local(), cameras=[CAMERA],
                   sessions=[Session(session_id="s")]) as writer:
        for i in range(frames):
            writer.add_frame(Frame(frame_id=f"f{i}", session_id="s", camera_id="cam",
                                   timestamp_ns=i, t_world_cam=np.array([2.0 * i, 0, 0]),
                                   q_world_cam=np.array([1.0, 0, 0, 0]), image_quality=90),
                             image=encode_jpeg(street_image(i, plates), 90))
    return path


def a_pass(classes=("faces", "plates"), method="blur") -> RedactionPass:
    detectors = tuple(RedactionDetector(redaction_class=c, name="d", version="1",
                                        weights_sha256="0" * 64, threshold=0.5)
                      for c in classes)
    return RedactionPass(classes=classes, method=method, margin=0.1, detectors=detectors,
                         time_utc="2026-12-21T00:00:00Z", tool="test", tool_version="0")


def test_generated_plate_is_found_and_only_its_pixels_change():
    pixels = street_image()
    found = PlateTexture().detect(pixels, RedactOptions().threshold("plates"))
    assert len(found) >= 1
    mask = np.zeros(pixels.shape[:2], bool)
    for x0, y0, x1, y1 in found.with_margin(0.15, *SIZE).tolist():
        mask[y0:y1, x0:x1] = True
    assert covered_share(np.asarray(PLATE, float), mask) > 0.8
    redacted, counts = Redactor(RedactOptions(classes=("plates",))).redact(pixels)
    assert counts == {"plates": len(found)}
    inside = mask[..., None].repeat(3, axis=2)
    assert np.abs(redacted.astype(int) - pixels)[inside].mean() > 20  # the characters are gone
    assert np.array_equal(redacted[~mask], pixels[~mask])
    # After encoding both at the same quality, every 16 x 16 block (a 4:2:0 JPEG's unit)
    # that no replaced region touches decodes to the same pixels.
    before, after = (decode_jpeg(encode_jpeg(p, 80)) for p in (pixels, redacted))
    touched = cv2.dilate(mask.astype(np.uint8), np.ones((33, 33), np.uint8)).astype(bool)
    assert np.array_equal(before[~touched], after[~touched])
    assert not np.array_equal(before[mask], after[mask])


@pytest.mark.parametrize("method", ["blur", "fill"])
def test_replace_regions_changes_the_boxes_alone(method):
    pixels = np.random.default_rng(1).integers(0, 255, (60, 80, 3), dtype=np.uint8)
    boxes = np.array([[10, 5, 30, 25], [50, 40, 80, 60], [70, 0, 70, 10]])  # the last is empty
    out = replace_regions(pixels, boxes, method)
    outside = np.ones((60, 80), bool)
    outside[5:25, 10:30] = outside[40:60, 50:80] = False
    assert np.array_equal(out[outside], pixels[outside])
    patch = out[5:25, 10:30].astype(float)
    assert patch.std(axis=(0, 1)).max() < (1e-9 if method == "fill" else 30)
    assert not np.array_equal(out[5:25, 10:30], pixels[5:25, 10:30])


def test_real_face_is_found_and_covered():
    image = shared_data("formats", "slam_trajectory", "orbslam3_tum_mono", "data", "dataset",
                        "rgb", "img0356.png")
    pixels = cv2.cvtColor(cv2.imread(str(image)), cv2.COLOR_BGR2RGB)
    found = CenterFace().detect(pixels, RedactOptions().threshold("faces"))
    mask = np.zeros(pixels.shape[:2], bool)
    for x0, y0, x1, y1 in found.with_margin(0.15, pixels.shape[1], pixels.shape[0]).tolist():
        mask[y0:y1, x0:x1] = True
    assert covered_share(np.array([452.0, 108, 505, 170]), mask) > 0.9  # the hand-marked face
    assert mask.mean() < 0.05


@pytest.mark.parametrize("suffix", [".sfmap.h5", ".sfmap.zip"])
def test_record_and_counts_round_trip(tmp_path, suffix):
    path = tmp_path / f"r{suffix}"
    with MapWriter(path, datum=Datum.local(), cameras=[CAMERA],
                   sessions=[Session(session_id="s")]) as writer:
        writer.add_redaction(Redaction(passes=(a_pass(("plates",)),)))
        for i in range(3):
            counts = {"plates": i} if i < 2 else {}  # frame 2: not examined
            writer.add_frame(Frame(frame_id=f"f{i}", session_id="s", camera_id="cam",
                                   timestamp_ns=i, t_world_cam=np.array([2.0 * i, 0, 0]),
                                   q_world_cam=np.array([1.0, 0, 0, 0]), redaction=counts),
                             image=encode_jpeg(street_image(i, False)))
    with open_map(path) as sfmap:
        assert sfmap.manifest.format_version == (1, 5)
        assert sfmap.manifest.redaction.classes == ("plates",)
        assert sfmap.frames.redaction["plates"].tolist() == [0, 1, -1]
        assert sfmap.frame(1).redaction == {"plates": 1} and sfmap.frame(2).redaction == {}
        assert sfmap.frames.redacted().tolist() == [True, True, False]
        assert sfmap.column("redaction/plates", np.array([2])).tolist() == [-1]
    report = validate(path)
    assert report.valid and [f.requirement for f in report.warnings] == ["REDACT-3"]


def test_writer_refuses_counts_of_an_undeclared_class(tmp_path):
    with pytest.raises(FormatError, match="REDACT-3"), \
            MapWriter(tmp_path / "m.sfmap.h5", datum=Datum.local(), cameras=[CAMERA],
                      sessions=[Session(session_id="s")]) as writer:
        writer.add_frame(Frame(frame_id="f", session_id="s", camera_id="cam", timestamp_ns=0,
                               t_world_cam=np.zeros(3), q_world_cam=np.array([1.0, 0, 0, 0]),
                               redaction={"faces": 1}), image=encode_jpeg(street_image()))
    assert not (tmp_path / "m.sfmap.h5").exists()


def test_manifest_refuses_redaction_in_a_1_4_map_and_bad_records():
    from sfmap_format.manifest import Manifest

    with pytest.raises(FormatError, match="needs at least one pass"):
        Redaction(passes=())
    with pytest.raises(FormatError, match="exactly one"):
        RedactionPass(classes=("faces", "plates"), method="blur", margin=0.1,
                      detectors=a_pass(("faces",)).detectors, time_utc="t", tool="t",
                      tool_version="0")
    with pytest.raises(FormatError, match="method"):
        a_pass(method="pixelate")
    raw = Manifest(map_id=str(uuid.uuid4()), created_utc="t", writer_name="w",
                   writer_version="0", datum=Datum.local(), frame_count=0,
                   redaction=Redaction(passes=(a_pass(),))).to_dict()
    assert Manifest.from_json(json.dumps(raw).encode()).redaction.classes == ("faces", "plates")
    raw["format_version"] = "1.4"
    with pytest.raises(FormatError, match="new in 1.5"):
        Manifest.from_json(json.dumps(raw).encode())
    raw["format_version"] = "1.5"
    raw["redaction"]["classes"] = ["faces"]
    with pytest.raises(FormatError, match="not those of the passes"):
        Manifest.from_json(json.dumps(raw).encode())


@pytest.mark.parametrize("suffix", [".sfmap.h5", ".sfmap.zip"])
def test_recode_redact_cli_info_validate_query_extract(tmp_path, suffix):
    source = plate_map(tmp_path / f"in{suffix}")
    before = source.read_bytes()
    out = tmp_path / f"out{suffix}"
    result = runner.invoke(app, ["recode", str(source), "-o", str(out), "--redact", "plates",
                                 "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)
    assert summary["regions_redacted"]["plates"] >= 3 and summary["images_recoded"] == 3
    assert source.read_bytes() == before  # the input is never modified
    with open_map(out) as sfmap:
        assert sfmap.manifest.redaction.passes[0].detectors[0].name == "plate-texture"
        assert (sfmap.frames.redaction["plates"] >= 1).all()
        assert sfmap.frames.image_quality.tolist() == [90, 90, 90]  # their own quality
        stored = sfmap.image_bytes(0)
        x0, y0, x1, y1 = PLATE
        assert np.abs(sfmap.image(0)[y0:y1, x0:x1].astype(int)
                      - street_image(0)[y0:y1, x0:x1]).mean() > 20
    info = json.loads(runner.invoke(app, ["info", str(out), "--json"]).output)
    assert info["redaction"]["frames_redacted"] == 3
    assert info["redaction"]["classes"]["plates"]["regions"] >= 3
    assert runner.invoke(app, ["info", str(out)]).output.count("redaction: 3 of 3") == 1
    checked = runner.invoke(app, ["validate", str(out)])
    assert checked.exit_code == 0 and "redaction: plates examined in 3 frames" in checked.output
    assert json.loads(runner.invoke(app, ["validate", str(out), "--json"]).output)[
        "redacted_frames"] == {"plates": 3}
    rows = json.loads(runner.invoke(app, ["query", str(out), "--redacted", "--json"]).output)
    assert len(rows) == 3
    assert json.loads(runner.invoke(app, ["query", str(out), "--not-redacted",
                                          "--json"]).output) == []
    extracted = tmp_path / "frames"
    assert runner.invoke(app, ["extract", str(out), "f0", "-o", str(extracted)]).exit_code == 0
    assert (extracted / "f0.jpg").read_bytes() == stored  # no path gives the originals back
    for target in ("colmap", "kapture", "nerfstudio"):
        folder = tmp_path / target
        result = runner.invoke(app, ["export", str(out), "--to", target, "-o", str(folder)])
        assert result.exit_code == 0, result.output
        exported = list(folder.rglob("f0.jpg"))
        assert len(exported) == 1 and exported[0].read_bytes() == stored, target


def test_unknown_class_is_a_usage_error(tmp_path):
    source = plate_map(tmp_path / "in.sfmap.h5", frames=1)
    result = runner.invoke(app, ["recode", str(source), "-o", str(tmp_path / "o.sfmap.h5"),
                                 "--redact", "faces,licence"])
    assert result.exit_code == 2 and "faces, plates" in result.output
    assert not (tmp_path / "o.sfmap.h5").exists()


def test_merge_keeps_counts_and_marks_frames_never_examined(tmp_path):
    redacted = tmp_path / "red.sfmap.h5"
    recode_map(plate_map(tmp_path / "a.sfmap.h5"), redacted,
               RecodeOptions(redact=RedactOptions(classes=("plates",))))
    plain = tmp_path / "b.sfmap.h5"
    with MapWriter(plain, datum=Datum.local(), cameras=[CAMERA],
                   sessions=[Session(session_id="t")]) as writer:
        for i in range(2):
            writer.add_frame(Frame(frame_id=f"g{i}", session_id="t", camera_id="cam",
                                   timestamp_ns=i, t_world_cam=np.array([100.0 + 50 * i, 0, 0]),
                                   q_world_cam=np.array([1.0, 0, 0, 0])),
                             image=encode_jpeg(street_image(9 + i)))
    merged = tmp_path / "m.sfmap.h5"
    result = runner.invoke(app, ["merge", str(redacted), str(plain), "-o", str(merged),
                                 "--without-depth", "keep"])
    assert result.exit_code == 0, result.output
    with open_map(merged) as sfmap:
        counts = dict(zip(sfmap.frames.frame_id.tolist(),
                          sfmap.frames.redaction["plates"].tolist()))
    assert all(counts[f"f{i}"] >= 1 for i in range(3)) and counts["g0"] == counts["g1"] == -1
    report = validate(merged)
    assert report.valid and any(f.requirement == "REDACT-3" for f in report.warnings)
    rows = json.loads(runner.invoke(app, ["query", str(merged), "--not-redacted",
                                          "--json"]).output)
    assert sorted(r["frame_id"] for r in rows) == ["g0", "g1"]
    again = tmp_path / "m2.sfmap.h5"
    result = runner.invoke(app, ["merge", str(redacted), str(plain), "-o", str(again),
                                 "--redact", "plates", "--without-depth", "keep"])
    assert result.exit_code == 0, result.output
    with open_map(again) as sfmap:
        assert (sfmap.frames.redaction["plates"] >= 0).all()
        assert len(sfmap.manifest.redaction.passes) == 2


def test_build_redact_records_counts(tmp_path):
    source = tmp_path / "src"
    (source / "images").mkdir(parents=True)
    rows = []
    for i in range(3):
        cv2.imwrite(str(source / "images" / f"{i:03d}.png"), street_image(i)[..., ::-1])
        rows.append(f"{i * 0.1:.3f} {2.0 * i} 0 0 0 0 0 1")
    (source / "poses.txt").write_text("\n".join(rows) + "\n")
    (source / "camera.json").write_text(json.dumps(
        {"model": "PINHOLE", "width": SIZE[0], "height": SIZE[1],
         "params": [250, 250, 159.5, 119.5]}))
    (source / "sfmap-import.json").write_text(json.dumps(
        {"layout": "sfmap-import/1", "camera": "camera.json", "images": "images",
         "poses": {"file": "poses.txt", "format": "tum", "convention": "camera_to_world"},
         "datum": "local", "scale": "metric"}))
    out = tmp_path / "b.sfmap.zip"
    result = runner.invoke(app, ["build", str(source), "-o", str(out), "--redact", "plates",
                                 "--redact-method", "fill", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["regions_redacted"]["plates"] >= 3
    with open_map(out) as sfmap:
        assert sfmap.manifest.redaction.passes[0].method == "fill"
        assert (sfmap.frames.redaction["plates"] >= 1).all()
        assert sfmap.provenance[-1].parameters["redact"]["classes"] == ["plates"]


def test_sparsify_and_tile_redact(tmp_path):
    source = plate_map(tmp_path / "a.sfmap.h5", datum=Datum(origin_lat_deg=49.0,
                                                             origin_lon_deg=8.4,
                                                             origin_height_m=110.0))
    sparse = tmp_path / "s.sfmap.zip"
    result = runner.invoke(app, ["sparsify", str(source), "-o", str(sparse), "--redact",
                                 "plates", "--without-depth", "keep"])
    assert result.exit_code == 0, result.output
    with open_map(sparse) as sfmap:
        assert (sfmap.frames.redaction["plates"] >= 1).all()
    tiles = tmp_path / "t.sfmap-tiles.json"
    result = runner.invoke(app, ["tile", str(source), "-o", str(tiles), "--size", "100",
                                 "--halo", "10", "--redact", "plates"])
    assert result.exit_code == 0, result.output
    tile_files = sorted(tmp_path.glob("t*/*.sfmap.h5")) or sorted(tmp_path.rglob("*tile*.h5"))
    assert tile_files
    for tile in tile_files:
        with open_map(tile) as sfmap:
            assert sfmap.manifest.redaction is not None
            assert (sfmap.frames.redaction["plates"] >= 1).all()
