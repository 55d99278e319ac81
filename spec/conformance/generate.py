"""Regenerate the sfmap v1 conformance corpus.

    python spec/conformance/generate.py [OUT_DIR]        (default: this folder)

Valid files are written with the library's own writer, in both encodings; each invalid file
is a valid one with exactly one requirement broken, edited at the container level so that every
other requirement (checksums included) still holds. ``expected.json`` records, per file, the exit
code of ``sfmap validate`` and the requirement ids it must report; ``tests/test_conformance.py``
checks the committed corpus against it and regenerates it to prove the generator is current.
Output is deterministic: fixed ids, times, seeds and zip timestamps.
"""

from __future__ import annotations

import io
import json
import shutil
import struct
import sys
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from sfmap_format import (
    Camera,
    Datum,
    DescriptorSetInfo,
    Extension,
    Frame,
    MapWriter,
    ModelCard,
    ProvenanceEntry,
    Redaction,
    RedactionDetector,
    RedactionPass,
    Session,
    open_map,
)
from sfmap_format._json import canonical_json, sha256_hex
from sfmap_format._layout import array_digest
from sfmap_format.codecs import (
    decode_depth_png,
    decode_sigma_png,
    depth_to_counts,
    encode_depth_png,
    encode_image,
    encode_sigma_png,
    sigma_to_counts,
)
from sfmap_format.geodesy import enu2geodetic
from sfmap_format.tiles import EnuGrid, Tile, TileSet, file_sha256, index_tiles

MAP_ID = "00000000-0000-4000-8000-{:012d}"
CREATED = "2026-01-01T00:00:00.000000Z"
DATUM = Datum(origin_lat_deg=48.262, origin_lon_deg=11.668, origin_height_m=480.0)
CAMERA = Camera.pinhole("cam", 32, 24, 28.0, 28.0, 15.5, 11.5)
DEPTH_CAMERA = CAMERA.scaled("cam-depth", 8, 6)
FISHEYE_CAMERA = Camera(camera_id="cam", model="RADIAL_FISHEYE", width=32, height=24,
                        params=(12.0, 15.5, 11.5, 0.02, -0.003))
ZIP_DATE = (1980, 1, 1, 0, 0, 0)


def _image(rng: np.random.Generator, codec: str = "jpeg") -> bytes:
    base = rng.integers(0, 255, (6, 8, 3), dtype=np.uint8)
    return encode_image(np.kron(base, np.ones((4, 4, 1), np.uint8)), codec, quality=60)


def _depth(rng: np.random.Generator, valid_fraction: float = 1.0) -> bytes:
    depth = rng.uniform(2.0, 40.0, (6, 8))
    depth[rng.random((6, 8)) > valid_fraction] = 0.0
    return encode_depth_png(depth_to_counts(depth))


def _sigma(rng: np.random.Generator, depth: bytes) -> bytes:
    valid = decode_depth_png(depth) > 0
    return encode_sigma_png(np.where(valid, sigma_to_counts(rng.uniform(0.005, 0.1, valid.shape)),
                                     0).astype(np.uint8))


def _unit(rng: np.random.Generator, dim: int) -> np.ndarray:
    v = rng.normal(size=dim)
    return v / np.linalg.norm(v)


def write_map(path: Path, *, seed: int, sessions: int = 1, frames_per_session: int = 3,
              depth: float | None = 1.0, descriptor_sets: int = 0, extension: bool = False,
              datum: Datum = DATUM, covariance: bool = False, camera: Camera = CAMERA,
              sigma: bool = False, codec: str = "jpeg", redaction: bool = False) -> None:
    """One valid corpus map; ``depth`` is the valid fraction of each grid (None: no depth);
    ``sigma`` adds each depth grid's relative uncertainty (DEPTH-5, new in 1.2); ``codec`` is
    the images' codec (IMG-1, WebP and AVIF new in 1.4); ``redaction`` records a redaction
    pass and per-frame counts (REDACT, new in 1.5)."""
    rng = np.random.default_rng(seed)
    session_list = [Session(session_id=f"s{k}", name=f"drive {k}", sensor="corpus camera",
                            source="spec/conformance/generate.py", time_system="GPS",
                            time_start_ns=k * 10**12, time_end_ns=k * 10**12 + 10**9)
                    for k in range(sessions)]
    provenance = [ProvenanceEntry(operation="import", time_utc=CREATED, tool="corpus",
                                  tool_version="1", parameters={"seed": seed})]
    with MapWriter(path, datum=datum, cameras=[camera, DEPTH_CAMERA], sessions=session_list,
                   map_id=MAP_ID.format(seed), created_utc=CREATED, provenance=provenance,
                   overwrite=True) as writer:
        for k in range(descriptor_sets):
            card = ModelCard(name=f"corpus-desc-{k}", version="1", dim=16,
                             preprocessing={"input_size": [32, 24], "colour_order": "RGB"},
                             weights_sha256="0" * 64)
            params = {"codebook": rng.normal(size=(4, 8)).astype(np.float32)} if k == 0 else {}
            writer.add_descriptor_set(DescriptorSetInfo(name=f"desc{k}", card=card,
                                                        params=tuple(params)), params)
        if redaction:
            writer.add_redaction(REDACTION)
        if extension:
            writer.add_extension(Extension(name="org.example.wheel-odometry", version="2",
                                           must_understand=False, data={"units": "m/s"},
                                           arrays=("speed",)),
                                 {"speed": np.linspace(0, 10, 7)})
        for k, session in enumerate(session_list):
            for j in range(frames_per_session):
                angle = np.radians(10.0 * j)
                q = np.array([np.cos(angle / 2), 0.0, -np.sin(angle / 2), 0.0])
                cov = np.diag([0.04, 0.04, 0.09, 1e-4, 1e-4, 1e-4]) if covariance else None
                frame = Frame(frame_id=f"{session.session_id}-{j:04d}",
                              session_id=session.session_id, camera_id="cam",
                              timestamp_ns=k * 10**12 + j * 2 * 10**8, time_system="GPS",
                              t_world_cam=np.array([5.0 * j, 0.5 * k, 1.5]), q_world_cam=q,
                              pose_covariance=cov, image_quality=60,
                              scores={"freshness": float(k), "uncertainty": 0.2,
                                      "dynamic_ratio": 0.1},
                              depth_camera_id=None if depth is None else "cam-depth",
                              depth_unit_m=None if depth is None else 0.01,
                              redaction={"faces": j % 2, "plates": 1} if redaction else {})
                grid = None if depth is None else _depth(rng, depth)
                writer.add_frame(frame, image=_image(rng, codec), depth=grid,
                                 descriptors={f"desc{d}": _unit(rng, 16)
                                              for d in range(descriptor_sets)},
                                 depth_sigma=_sigma(rng, grid) if sigma and grid else None)


#: The redaction record of the ``redacted`` map (detector identities are the toolkit's).
REDACTION = Redaction(passes=(RedactionPass(
    classes=("faces", "plates"), method="blur", margin=0.15, time_utc=CREATED,
    tool="corpus", tool_version="1",
    detectors=(RedactionDetector(redaction_class="faces", name="centerface",
                                 version="deface-1.5.0", weights_sha256="0" * 64, threshold=0.2),
               RedactionDetector(redaction_class="plates", name="plate-texture", version="2",
                                 weights_sha256="1" * 64, threshold=0.1))),))

VALID: dict[str, dict[str, Any]] = {
    "minimal": dict(seed=1, frames_per_session=1, depth=None),
    "multi_session": dict(seed=2, sessions=3, covariance=True),
    "descriptor_sets": dict(seed=3, descriptor_sets=2),
    "optional_extension": dict(seed=4, extension=True),
    "sparse_depth": dict(seed=5, depth=0.15),
    "local_datum": dict(seed=6, datum=Datum.local()),
    "fisheye_camera": dict(seed=7, camera=FISHEYE_CAMERA),  # a model new in 1.1
    "depth_sigma": dict(seed=8, depth=0.6, sigma=True),  # new in 1.2
    "webp_images": dict(seed=9, codec="webp"),  # new in 1.4
    "avif_images": dict(seed=10, codec="avif"),  # new in 1.4
    "redacted": dict(seed=11, redaction=True),  # new in 1.5
}


class ZipEdit:
    """An in-memory copy of a corpus zip whose members can be replaced and re-digested."""

    def __init__(self, source: Path) -> None:
        with zipfile.ZipFile(source) as archive:
            self.members = {i.filename: (archive.read(i), i.compress_type)
                            for i in archive.infolist()}

    @property
    def manifest(self) -> dict[str, Any]:
        return json.loads(self.members["manifest.json"][0])

    def set_manifest(self, manifest: dict[str, Any], redigest: bool = True) -> None:
        payload = canonical_json(manifest)
        self.members["manifest.json"] = (payload, zipfile.ZIP_DEFLATED)
        if redigest:
            self.members["manifest.sha256"] = (sha256_hex(payload).encode(), zipfile.ZIP_STORED)

    def array(self, path: str) -> np.ndarray:
        return np.load(io.BytesIO(self.members[f"{path}.npy"][0]), allow_pickle=False)

    def set_array(self, path: str, array: np.ndarray, redigest: bool = True) -> None:
        buffer = io.BytesIO()
        np.save(buffer, array, allow_pickle=False)
        self.members[f"{path}.npy"] = (buffer.getvalue(), self.members.get(
            f"{path}.npy", (b"", zipfile.ZIP_DEFLATED))[1])
        if redigest:
            manifest = self.manifest
            manifest["integrity"]["arrays"][path] = array_digest(array)
            self.set_manifest(manifest)

    def set_blob(self, name: str, data: bytes, column: str, frame_index: int) -> None:
        """Replace a blob and update its size and checksum columns (so only content is bad)."""
        import hashlib

        self.members[name] = (data, zipfile.ZIP_STORED)
        sizes = self.array(f"frames/{column}_nbytes")
        sizes[frame_index] = len(data)
        self.set_array(f"frames/{column}_nbytes", sizes)
        digests = self.array(f"frames/{column}_sha256")
        digests[frame_index] = np.frombuffer(hashlib.sha256(data).digest(), np.uint8)
        self.set_array(f"frames/{column}_sha256", digests)

    def save(self, target: Path, first: str = "mimetype") -> None:
        names = [first] + [n for n in self.members if n != first]
        with zipfile.ZipFile(target, "w") as archive:
            for name in names:
                data, compression = self.members[name]
                archive.writestr(zipfile.ZipInfo(name, date_time=ZIP_DATE), data,
                                 compress_type=compression)


def _edit_manifest(change: Callable[[dict[str, Any]], None]) -> Callable[[ZipEdit], None]:
    def apply(edit: ZipEdit) -> None:
        manifest = edit.manifest
        change(manifest)
        edit.set_manifest(manifest)
    return apply


def _edit_array(path: str, change: Callable[[np.ndarray], np.ndarray | None]
                ) -> Callable[[ZipEdit], None]:
    def apply(edit: ZipEdit) -> None:
        array = edit.array(path)
        result = change(array)
        edit.set_array(path, array if result is None else result)
    return apply


def _set(path: list[Any], value: Any) -> Callable[[dict[str, Any]], None]:
    def change(manifest: dict[str, Any]) -> None:
        node = manifest
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
    return change


def _assign(index: Any, value: Any) -> Callable[[np.ndarray], None]:
    def change(array: np.ndarray) -> None:
        array[index] = value
    return change


def _corrupt_jpeg(edit: ZipEdit) -> None:
    data = bytearray(edit.members["images/s0-0001.jpg"][0])
    data[len(data) // 2:] = b"\x00" * (len(data) - len(data) // 2)
    edit.set_blob("images/s0-0001.jpg", bytes(data[: len(data) // 2 + 8]), "image", 1)


def _eight_bit_depth(edit: ZipEdit) -> None:
    from PIL import Image
    buffer = io.BytesIO()
    Image.fromarray(np.full((6, 8), 100, np.uint8)).save(buffer, format="PNG")
    edit.set_blob("depth/s0-0000.png", buffer.getvalue(), "depth", 0)


def _sixteen_bit_sigma(edit: ZipEdit) -> None:
    sigma = decode_sigma_png(edit.members["depth_sigma/s0-0001.png"][0])
    edit.set_blob("depth_sigma/s0-0001.png", encode_depth_png(sigma.astype(np.uint16)),
                  "depth_sigma", 1)


def _sigma_without_depth(edit: ZipEdit) -> None:
    depth = decode_depth_png(edit.members["depth/s0-0002.png"][0])
    sigma = decode_sigma_png(edit.members["depth_sigma/s0-0002.png"][0]).copy()
    sigma[depth == 0] = 7
    edit.set_blob("depth_sigma/s0-0002.png", encode_sigma_png(sigma), "depth_sigma", 2)


def _swapped_image(edit: ZipEdit) -> None:
    other = edit.members["images/s0-0002.jpg"][0]
    edit.members["images/s0-0000.jpg"] = (other, zipfile.ZIP_STORED)


def _traversal(edit: ZipEdit) -> None:
    edit.members["../../evil.txt"] = (b"escape", zipfile.ZIP_STORED)


def _bomb(edit: ZipEdit) -> None:
    edit.members["extra/padding.bin"] = (b"\x00" * (80 << 20), zipfile.ZIP_DEFLATED)


def _short_matrix(edit: ZipEdit) -> None:
    matrix = edit.array("descriptors/desc0/matrix")
    edit.set_array("descriptors/desc0/matrix", matrix[:-1])


def _unnormalised(edit: ZipEdit) -> None:
    matrix = edit.array("descriptors/desc0/matrix")
    matrix[1] *= 3
    edit.set_array("descriptors/desc0/matrix", matrix)


def _unknown_session(edit: ZipEdit) -> None:
    sessions = edit.array("frames/session_id")
    sessions[2] = "s9"
    edit.set_array("frames/session_id", sessions)


def _stale_digest(edit: ZipEdit) -> None:
    stamps = edit.array("frames/timestamp_ns")
    stamps[0] += 1
    edit.set_array("frames/timestamp_ns", stamps, redigest=False)


def _stale_manifest_digest(edit: ZipEdit) -> None:
    manifest = edit.manifest
    manifest["sessions"][0]["name"] = "renamed"
    edit.set_manifest(manifest, redigest=False)


def _must_understand(manifest: dict[str, Any]) -> None:
    manifest["extensions"].append({"name": "org.example.secret-sauce", "version": "1",
                                   "must_understand": True, "data": {}, "arrays": []})


def _short_column(edit: ZipEdit) -> None:
    edit.set_array("frames/image_quality", edit.array("frames/image_quality")[:-1])


def _swap_index_order(edit: ZipEdit) -> None:
    order = edit.array("index/spatial/order")
    order[[0, 1]] = order[[1, 0]]
    edit.set_array("index/spatial/order", order)


def _repeat_index_entry(edit: ZipEdit) -> None:
    order = edit.array("index/spatial/order")
    order[1] = order[0]
    edit.set_array("index/spatial/order", order)


def _shrink_index_block(edit: ZipEdit) -> None:
    blocks = edit.array("index/spatial/blocks")
    blocks[0, 3] = blocks[0, 0]  # x maximum = x minimum: entries further east fall outside
    edit.set_array("index/spatial/blocks", blocks)


def _without_index(edit: ZipEdit) -> None:
    """The map as a 1.2 writer wrote it: no spatial index."""
    manifest = edit.manifest
    manifest["format_version"] = "1.2"
    del manifest["spatial_index"]
    manifest.pop("image_codecs", None)
    for path in ("order", "centres", "blocks"):
        del manifest["integrity"]["arrays"][f"index/spatial/{path}"]
        del edit.members[f"index/spatial/{path}.npy"]
    edit.set_manifest(manifest)


def _as_version_1_3(edit: ZipEdit) -> None:
    """The map as a 1.3 writer wrote it: no ``image_codecs`` (JPEG only)."""
    manifest = edit.manifest
    manifest["format_version"] = "1.3"
    del manifest["image_codecs"]
    edit.set_manifest(manifest)


def _newer_minor(manifest: dict[str, Any]) -> None:
    manifest["format_version"] = "1.7"
    manifest["field_from_the_future"] = {"anything": True}


#: name -> (base valid map, edit, expected requirements, expected exit code)
INVALID: dict[str, tuple[str, Callable[[ZipEdit], None], list[str], int]] = {
    "wrong_major_version": ("minimal", _edit_manifest(_set(["format_version"], "2.0")),
                            ["VER-1"], 1),
    "bad_version_string": ("minimal", _edit_manifest(_set(["format_version"], "one")),
                           ["VER-3"], 1),
    "non_unit_quaternion": ("multi_session", _edit_array("frames/q_world_cam",
                                                         _assign((1, 0), 0.8)), ["POSE-2"], 1),
    "nan_in_pose": ("multi_session", _edit_array("frames/t_world_cam", _assign((2, 1), np.nan)),
                    ["POSE-1"], 1),
    "asymmetric_covariance": ("multi_session", _edit_array("frames/pose_covariance",
                                                           _assign((0, 0, 1), 0.5)),
                              ["POSE-3"], 1),
    "depth_grid_disagrees_with_intrinsics": (
        "multi_session", _edit_manifest(_set(["cameras", 1, "width"], 10)), ["DEPTH-2"], 1),
    "descriptor_rows_not_frame_count": ("descriptor_sets", _short_matrix, ["DESC-2"], 1),
    "descriptor_not_normalised": ("descriptor_sets", _unnormalised, ["DESC-5"], 1),
    "missing_descriptor_params": ("descriptor_sets", lambda e: e.members.pop(
        "descriptors/desc0/params/codebook.npy"), ["DESC-4"], 1),
    "blob_checksum_mismatch": ("multi_session", _swapped_image, ["INT-3"], 1),
    "array_checksum_mismatch": ("multi_session", _stale_digest, ["INT-2"], 1),
    "manifest_checksum_mismatch": ("multi_session", _stale_manifest_digest, ["INT-1"], 1),
    "corrupt_jpeg": ("multi_session", _corrupt_jpeg, ["IMG-1"], 1),
    "depth_not_16_bit": ("multi_session", _eight_bit_depth, ["DEPTH-1"], 1),
    "image_size_disagrees_with_camera": (
        "minimal", _edit_manifest(_set(["cameras", 0, "height"], 30)), ["IMG-2"], 1),
    "unknown_must_understand_extension": ("minimal", _edit_manifest(_must_understand),
                                          ["EXT-2"], 1),
    "extension_name_not_namespaced": ("optional_extension", _edit_manifest(
        _set(["extensions", 0, "name"], "wheels")), ["EXT-1"], 1),
    "zip_member_path_traversal": ("minimal", _traversal, ["ZIP-2"], 1),
    "zip_decompression_bomb": ("minimal", _bomb, ["ZIP-3"], 1),
    "unknown_session_reference": ("multi_session", _unknown_session, ["CORE-6"], 1),
    "wrong_camera_param_count": ("minimal", _edit_manifest(
        _set(["cameras", 0, "params"], [28.0, 15.5, 11.5])), ["CAM-2"], 1),
    "unknown_time_system": ("multi_session", _edit_array("frames/time_system",
                                                         _assign(0, "GLONASS")), ["TIME-1"], 1),
    "latitude_out_of_range": ("minimal", _edit_manifest(
        _set(["datum", "origin_lat_deg"], 95.0)), ["GEO-2"], 1),
    "crs_not_geographic_3d": ("minimal", _edit_manifest(_set(["datum", "crs"], "EPSG:3857")),
                              ["GEO-3"], 1),
    "unknown_manifest_field": ("minimal", _edit_manifest(_set(["colour"], "blue")),
                               ["CORE-4"], 1),
    "dynamic_ratio_out_of_range": ("multi_session", _edit_array(
        "frames/scores/dynamic_ratio", _assign(3, 1.5)), ["SCORE-2"], 1),
    "depth_unit_not_positive": ("multi_session", _edit_array("frames/depth_unit_m",
                                                             _assign(0, -0.01)), ["DEPTH-3"], 1),
    "jpeg_quality_out_of_range": ("minimal", _edit_array("frames/image_quality",
                                                         _assign(0, 150)), ["IMG-3"], 1),
    "column_length_mismatch": ("multi_session", _short_column, ["CORE-3"], 1),
    "missing_image_member": ("multi_session", lambda e: e.members.pop("images/s1-0002.jpg"),
                             ["ZIP-4"], 1),
    "camera_larger_than_a_jpeg": ("minimal", _edit_manifest(_set(["cameras", 0, "height"],
                                                                  10**9)), ["CAM-3"], 1),
    "depth_sigma_not_8_bit": ("depth_sigma", _sixteen_bit_sigma, ["DEPTH-5"], 1),
    "depth_sigma_on_invalid_cell": ("depth_sigma", _sigma_without_depth, ["DEPTH-5"], 1),
    # the spatial index, new in 1.3
    "spatial_index_disagrees_with_poses": ("multi_session", _swap_index_order, ["INDEX-2"], 1),
    "spatial_index_not_a_permutation": ("multi_session", _repeat_index_entry, ["INDEX-2"], 1),
    "spatial_index_block_misses_a_frame": ("multi_session", _shrink_index_block,
                                           ["INDEX-3"], 1),
    "spatial_index_block_size_out_of_range": ("multi_session", _edit_manifest(
        _set(["spatial_index", "block_size"], 1)), ["INDEX-1"], 1),
    # image codecs, new in 1.4
    "image_codec_not_declared": ("avif_images", _edit_manifest(_set(["image_codecs"], ["jpeg"])),
                                 ["IMG-4"], 1),
    "image_codec_declared_but_unused": ("minimal", _edit_manifest(
        _set(["image_codecs"], ["jpeg", "webp"])), ["IMG-4"], 1),
    "unknown_image_codec": ("minimal", _edit_manifest(_set(["image_codecs"], ["jpeg", "jxl"])),
                            ["IMG-4"], 1),
    # redaction, new in 1.5
    "redaction_in_a_1_4_map": ("redacted", _edit_manifest(_set(["format_version"], "1.4")),
                               ["REDACT-1"], 1),
    "redaction_method_unknown": ("redacted", _edit_manifest(
        _set(["redaction", "passes", 0, "method"], "pixelate")), ["REDACT-2"], 1),
    "redaction_count_below_not_examined": ("redacted", _edit_array(
        "frames/redaction/faces", _assign(0, -2)), ["REDACT-3"], 1),
}


def _dot_segment(edit: ZipEdit) -> None:
    edit.members["./images/extra.jpg"] = (b"\xff\xd8\xff\xd9", zipfile.ZIP_STORED)


def _huge_npy_header(edit: ZipEdit) -> None:
    """A 120-byte .npy member that declares 24 TB: refused before anything is allocated."""
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False,
                                                  "shape": (10 ** 12, 3)})
    edit.members["frames/t_world_cam.npy"] = (b"\x93NUMPY\x01\x00" + header.getvalue()[8:],
                                              zipfile.ZIP_DEFLATED)


def _newline_id(edit: ZipEdit) -> None:
    ids = edit.array("frames/frame_id")
    edit.set_array("frames/frame_id", np.array([ids[0] + "\n", *ids[1:]]))


#: Cases the fuzz campaign of issue 12 found (each a reader bug once): name, base, edit,
#: requirements, exit code; added to INVALID below.
FUZZ_FOUND: dict[str, tuple[str, Callable[[ZipEdit], None], list[str], int]] = {
    "zip_member_dot_segment": ("minimal", _dot_segment, ["ZIP-2"], 1),
    "npy_header_declares_terabytes": ("minimal", _huge_npy_header, ["ZIP-3"], 1),
    # the id no longer names its members either, so their lookups fail too
    "frame_id_with_trailing_newline": ("multi_session", _newline_id,
                                       ["CORE-5", "DEPTH-1", "INT-3", "ZIP-4"], 1),
    "version_in_arabic_indic_digits": ("minimal", _edit_manifest(
        _set(["format_version"], "\u0661.\u0661")), ["VER-3"], 1),
}
INVALID.update(FUZZ_FOUND)


def _riff_chunk(tag: bytes, payload: bytes) -> bytes:
    return tag + struct.pack("<I", len(payload)) + payload + b"\0" * (len(payload) % 2)


def forged_webp(canvas: tuple[int, int]) -> bytes:
    """A one-frame animated WebP of about 120 bytes: a 32x24 frame on a canvas of
    ``canvas`` (width, height), the size a decoder allocates."""
    from PIL import Image

    buffer = io.BytesIO()
    Image.new("RGB", (32, 24), (90, 120, 60)).save(buffer, format="WEBP", quality=50)
    frame = buffer.getvalue()[12:]  # the VP8 chunk of the still image

    def u24(value: int) -> bytes:
        return value.to_bytes(3, "little")

    body = (b"WEBP" + _riff_chunk(b"VP8X", bytes([0x02, 0, 0, 0]) + u24(canvas[0] - 1)
                                  + u24(canvas[1] - 1))
            + _riff_chunk(b"ANIM", bytes(6))
            + _riff_chunk(b"ANMF", u24(0) + u24(0) + u24(31) + u24(23) + u24(100) + b"\0"
                          + frame))
    return b"RIFF" + struct.pack("<I", len(body)) + body


def forged_avif(size: tuple[int, int]) -> bytes:
    """A 32x24 AVIF whose image-size property (``ispe``) declares ``size``."""
    data = bytearray(encode_image(np.full((24, 32, 3), 100, np.uint8), "avif", quality=50))
    at = data.find(b"ispe")
    data[at + 8:at + 16] = struct.pack(">II", *size)
    return bytes(data)


def _forged_image(make: Callable[[], bytes], frame: str = "s0-0001") -> Callable[[ZipEdit], None]:
    def apply(edit: ZipEdit) -> None:
        edit.set_blob(f"images/{frame}.jpg", make(), "image", int(frame[-4:]))
    return apply


def _nan_block(edit: ZipEdit) -> None:
    blocks = edit.array("index/spatial/blocks")
    blocks[0, 1] = np.nan  # a box that holds nothing: every query would miss the block
    edit.set_array("index/spatial/blocks", blocks)


def _unbounded_blocks(edit: ZipEdit) -> None:
    """Block boxes of infinite extent (INDEX-3 lets a box be larger than its entries)."""
    blocks = edit.array("index/spatial/blocks")
    blocks[:, :3], blocks[:, 3:] = -np.inf, np.inf
    edit.set_array("index/spatial/blocks", blocks)


def _codecs_in_1_3(manifest: dict[str, Any]) -> None:
    manifest["format_version"] = "1.3"  # keeps its image_codecs: a field 1.3 does not have


#: Cases of the second hostile-input round (issue 25): forged image headers, lying indexes,
#: wrong-typed manifest lists, codec lists a reader refuses.
ROUND_TWO: dict[str, tuple[str, Callable[[ZipEdit], None], list[str], int]] = {
    "webp_canvas_larger_than_camera": ("webp_images", _forged_image(
        lambda: forged_webp((7904, 5928))), ["IMG-2"], 1),
    "avif_declares_another_size": ("avif_images", _forged_image(
        lambda: forged_avif((7904, 5928))), ["IMG-2"], 1),
    "image_over_the_decoder_limit": ("webp_images", _forged_image(
        lambda: forged_webp((16000, 16000))), ["IMG-1"], 1),
    "score_names_not_strings": ("multi_session", _edit_manifest(_set(["score_names"], [7, 7])),
                                ["CORE-2"], 1),
    "spatial_index_block_is_nan": ("multi_session", _nan_block, ["INDEX-3"], 1),
    "image_codecs_in_a_1_3_map": ("webp_images", _edit_manifest(_codecs_in_1_3), ["IMG-4"], 1),
    "image_codecs_out_of_registry_order": ("minimal", _edit_manifest(
        _set(["image_codecs"], ["webp", "jpeg"])), ["IMG-4"], 1),
}
INVALID.update(ROUND_TWO)


def _corrupt_deflate(source: Path, target: Path) -> None:
    """A deflated member whose stream (not its header) is damaged: zlib fails mid-read."""
    edit = ZipEdit(source)
    edit.save(target)
    raw = bytearray(target.read_bytes())
    with zipfile.ZipFile(target) as archive:
        info = archive.getinfo("frames/t_world_cam.npy")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    raw[start:start + 8] = b"\xff" * 8
    target.write_bytes(bytes(raw))


def _hdf5_pointing_elsewhere(source: Path, target: Path, kind: str) -> None:
    """An HDF5 map that makes the library open another file (``secret.bin`` beside it)."""
    shutil.copy(source, target)
    with h5py.File(target, "a") as handle:
        if kind == "external_link":
            handle["extensions/leak"] = h5py.ExternalLink("secret.bin", "/")
        elif kind == "soft_link":
            handle["extensions/loop"] = h5py.SoftLink("/extensions/loop")
        elif kind == "external_storage":
            handle.create_dataset("extensions/raw", shape=(600,), dtype="u1",
                                  external=[("secret.bin", 0, 600)])
        else:
            layout = h5py.VirtualLayout(shape=(3,), dtype="f8")
            layout[:] = h5py.VirtualSource("secret.bin", "x", shape=(3,))
            handle.create_virtual_dataset("extensions/virtual", layout)


HDF5_ELSEWHERE = ("external_link", "soft_link", "external_storage", "virtual_dataset")


def _truncate(source: Path, target: Path) -> None:
    data = source.read_bytes()
    target.write_bytes(data[: len(data) // 2])


def _hdf5_duplicate_ids(target: Path) -> None:
    with h5py.File(target, "r+") as f:
        ids = f["frames/frame_id"].asstr()[()].tolist()
        ids[1] = ids[0]
        del f["frames/frame_id"]
        f.create_dataset("frames/frame_id", data=ids, dtype=h5py.string_dtype("utf-8"))
        manifest = json.loads(f["manifest"][()])
        manifest["integrity"]["arrays"]["frames/frame_id"] = array_digest(np.asarray(ids))
        payload = canonical_json(manifest)
        del f["manifest"]
        f.create_dataset("manifest", data=payload.decode(), dtype=h5py.string_dtype("utf-8"))
        f.attrs["manifest_sha256"] = sha256_hex(payload)


def generate(out: Path) -> dict[str, Any]:
    """Write the whole corpus under ``out`` and return the expected results."""
    for sub in ("valid", "invalid", "tiles"):
        shutil.rmtree(out / sub, ignore_errors=True)
        (out / sub).mkdir(parents=True)
    expected: dict[str, Any] = {}
    for name, options in VALID.items():
        for suffix in ("h5", "zip"):
            path = out / "valid" / f"{name}.sfmap.{suffix}"
            write_map(path, **options)
            expected[f"valid/{path.name}"] = {"exit_code": 0, "requirements": []}
    newer = ZipEdit(out / "valid" / "minimal.sfmap.zip")
    _edit_manifest(_newer_minor)(newer)
    newer.save(out / "valid" / "newer_minor_version.sfmap.zip")
    expected["valid/newer_minor_version.sfmap.zip"] = {"exit_code": 0, "requirements": [],
                                                       "warnings": ["VER-2"]}
    older = ZipEdit(out / "valid" / "multi_session.sfmap.zip")
    _without_index(older)
    older.save(out / "valid" / "version_1_2_without_index.sfmap.zip")
    expected["valid/version_1_2_without_index.sfmap.zip"] = {"exit_code": 0,
                                                             "requirements": []}
    unbounded = ZipEdit(out / "valid" / "multi_session.sfmap.zip")
    _unbounded_blocks(unbounded)
    unbounded.save(out / "valid" / "spatial_index_unbounded_boxes.sfmap.zip")
    expected["valid/spatial_index_unbounded_boxes.sfmap.zip"] = {"exit_code": 0,
                                                                 "requirements": []}
    previous = ZipEdit(out / "valid" / "multi_session.sfmap.zip")
    _as_version_1_3(previous)
    previous.save(out / "valid" / "version_1_3_jpeg_only.sfmap.zip")
    expected["valid/version_1_3_jpeg_only.sfmap.zip"] = {"exit_code": 0, "requirements": []}
    for name, (base, edit, requirements, code) in INVALID.items():
        zip_edit = ZipEdit(out / "valid" / f"{base}.sfmap.zip")
        edit(zip_edit)
        zip_edit.save(out / "invalid" / f"{name}.sfmap.zip")
        expected[f"invalid/{name}.sfmap.zip"] = {"exit_code": code, "requirements": requirements}
    ordered = ZipEdit(out / "valid" / "minimal.sfmap.zip")
    ordered.save(out / "invalid" / "mimetype_not_first.sfmap.zip", first="manifest.json")
    expected["invalid/mimetype_not_first.sfmap.zip"] = {"exit_code": 2, "requirements": ["ZIP-1"]}
    _truncate(out / "valid" / "multi_session.sfmap.zip", out / "invalid" / "truncated.sfmap.zip")
    expected["invalid/truncated.sfmap.zip"] = {"exit_code": 2, "requirements": ["CORE-1"]}
    _truncate(out / "valid" / "multi_session.sfmap.h5", out / "invalid" / "truncated.sfmap.h5")
    expected["invalid/truncated.sfmap.h5"] = {"exit_code": 2, "requirements": ["CORE-1"]}
    shutil.copy(out / "valid" / "multi_session.sfmap.h5",
                out / "invalid" / "duplicate_frame_ids.sfmap.h5")
    _hdf5_duplicate_ids(out / "invalid" / "duplicate_frame_ids.sfmap.h5")
    expected["invalid/duplicate_frame_ids.sfmap.h5"] = {"exit_code": 1,
                                                       "requirements": ["CORE-5"]}
    _corrupt_deflate(out / "valid" / "multi_session.sfmap.zip",
                     out / "invalid" / "corrupt_deflate_stream.sfmap.zip")
    expected["invalid/corrupt_deflate_stream.sfmap.zip"] = {"exit_code": 1,
                                                           "requirements": ["CORE-1"]}
    for kind in HDF5_ELSEWHERE:
        name = f"hdf5_{kind}.sfmap.h5"
        _hdf5_pointing_elsewhere(out / "valid" / "minimal.sfmap.h5", out / "invalid" / name,
                                 kind)
        expected[f"invalid/{name}"] = {"exit_code": 2, "requirements": ["CORE-1"]}
    expected.update(_tiles(out))
    (out / "expected.json").write_text(json.dumps(expected, indent=2, sort_keys=True) + "\n")
    return expected


def _tiles(out: Path) -> dict[str, Any]:
    tiles = out / "tiles"
    shutil.copy(out / "valid" / "multi_session.sfmap.zip", tiles / "tile-a.sfmap.zip")
    index_tiles([tiles / "tile-a.sfmap.zip"], 18, tiles / "valid.sfmap-tiles.json",
                tileset_id="corpus-tileset", overwrite=True)
    manifest = json.loads((tiles / "valid.sfmap-tiles.json").read_text())
    bad_sum = json.loads(json.dumps(manifest))
    bad_sum["tiles"][0]["sha256"] = "0" * 64
    (tiles / "checksum_mismatch.sfmap-tiles.json").write_text(json.dumps(bad_sum, indent=2))
    escape = json.loads(json.dumps(manifest))
    escape["tiles"][0]["path"] = "../valid/multi_session.sfmap.zip"
    (tiles / "path_traversal.sfmap-tiles.json").write_text(json.dumps(escape, indent=2))
    wrong_key = json.loads(json.dumps(manifest))
    z, x, y = wrong_key["tiles"][0]["key"].split("/")
    wrong_key["tiles"][0]["key"] = f"{z}/{int(x) + 5}/{y}"
    (tiles / "frames_outside_tile.sfmap-tiles.json").write_text(json.dumps(wrong_key, indent=2))
    return {
        **_enu_tiles(out),
        "tiles/valid.sfmap-tiles.json": {"exit_code": 0, "requirements": []},
        "tiles/checksum_mismatch.sfmap-tiles.json": {"exit_code": 1, "requirements": ["TILE-3"]},
        "tiles/path_traversal.sfmap-tiles.json": {"exit_code": 1, "requirements": ["TILE-2"]},
        "tiles/frames_outside_tile.sfmap-tiles.json": {"exit_code": 1,
                                                       "requirements": ["TILE-5"]},
    }


def _enu_tiles(out: Path) -> dict[str, Any]:
    """An ENU tile set (1.1) of multi_session's frames (x = 0, 5, 10 m) in 7.5 m squares with a
    3 m halo: tile 0/0 owns x = 0, 5 and holds x = 10 as halo, tile 1/0 the other way round."""
    tiles = out / "tiles"
    grid = EnuGrid(size_m=7.5, halo_m=3.0, datum=DATUM)
    entries = []
    with open_map(out / "valid" / "multi_session.sfmap.zip") as source:
        x = source.frames.t_world_cam[:, 0]
        for n, (key, owned, halo) in enumerate((("0/0", x < 7.5, (x >= 7.5) & (x < 10.5)),
                                                ("1/0", x >= 7.5, (x >= 4.5) & (x < 7.5)))):
            rows = np.concatenate([np.flatnonzero(owned), np.flatnonzero(halo)])
            path = tiles / f"enu-{key.replace('/', '_')}.sfmap.zip"
            with MapWriter(path, datum=DATUM, cameras=source.cameras.values(),
                           sessions=source.sessions.values(), map_id=MAP_ID.format(100 + n),
                           created_utc=CREATED, overwrite=True,
                           provenance=source.provenance) as writer:
                for row in rows.tolist():
                    writer.add_frame(source.frame(row), image=source.image_bytes(row),
                                     depth=source.depth_bytes(row) or None)
            lat, lon, _ = enu2geodetic(source.frames.t_world_cam[rows], *DATUM.origin)
            entries.append(Tile(key=key, path=path.name, sha256=file_sha256(path),
                                map_id=MAP_ID.format(100 + n), frame_count=len(rows),
                                owned_count=int(owned.sum()),
                                extent=(float(lat.min()), float(lon.min()), float(lat.max()),
                                        float(lon.max()))))
    manifest = TileSet(tileset_id="corpus-enu-tileset", grid=grid, tiles=tuple(entries),
                       format_version="1.1").to_dict()
    variants = {"enu_valid": manifest}
    owned_as_halo = json.loads(json.dumps(manifest))
    owned_as_halo["tiles"][0]["owned_count"] -= 1
    variants["enu_owned_frame_in_halo"] = owned_as_halo
    moved = json.loads(json.dumps(manifest))
    moved["grid"]["datum"]["origin_lat_deg"] += 0.001
    variants["enu_datum_differs"] = moved
    twice = json.loads(json.dumps(manifest))
    shutil.copy(tiles / twice["tiles"][0]["path"], tiles / "enu-5_5.sfmap.zip")
    twice["tiles"].append({**twice["tiles"][0], "key": "5/5", "path": "enu-5_5.sfmap.zip"})
    variants["enu_owned_twice"] = twice
    more = json.loads(json.dumps(manifest))
    more["tiles"][0]["frame_count"] += 5
    more["tiles"][0]["owned_count"] += 5
    variants["enu_frame_count_lies"] = more  # tools once indexed past the file's frames
    tiny = json.loads(json.dumps(manifest))
    tiny["grid"]["size_m"] = 5e-324
    variants["enu_tile_size_not_a_length"] = tiny
    for name, data in variants.items():
        (tiles / f"{name}.sfmap-tiles.json").write_text(json.dumps(data, indent=2) + "\n")
    depth = 100_000  # deeper than any JSON parser's recursion
    (tiles / "nested_too_deeply.sfmap-tiles.json").write_text("[" * depth + "]" * depth)
    return {
        "tiles/enu_frame_count_lies.sfmap-tiles.json": {"exit_code": 1,
                                                        "requirements": ["TILE-4"]},
        "tiles/enu_tile_size_not_a_length.sfmap-tiles.json": {"exit_code": 1,
                                                              "requirements": ["TILE-6"]},
        "tiles/nested_too_deeply.sfmap-tiles.json": {"exit_code": 2,
                                                     "requirements": ["TILE-1"]},
        "tiles/enu_valid.sfmap-tiles.json": {"exit_code": 0, "requirements": []},
        "tiles/enu_owned_frame_in_halo.sfmap-tiles.json": {"exit_code": 1,
                                                           "requirements": ["TILE-8", "TILE-9"]},
        "tiles/enu_datum_differs.sfmap-tiles.json": {"exit_code": 1, "requirements": ["TILE-7"]},
        "tiles/enu_owned_twice.sfmap-tiles.json": {"exit_code": 1,
                                                   "requirements": ["TILE-8", "TILE-9"]},
    }


if __name__ == "__main__":
    target = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).parent
    results = generate(target)
    print(f"wrote {len(results)} corpus files under {target}")
