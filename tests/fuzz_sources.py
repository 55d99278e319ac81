"""The importer fuzzer: mapping output that is damaged or crafted, through ``sfmap build``.

Promise for each input: the build succeeds, or it is refused with a
:class:`~sfmap_tools.importers.SourceError` or :class:`sfmap_format.SfmapError` (one ``error:``
line at the CLI); never another exception, a crash, a hang (a FIFO where a file belongs) or
memory beyond :data:`MEMORY_HEADROOM`; and nothing outside the source folder is read (a
listing that names ``/etc/passwd`` or ``../x`` must not put that file into the map).

Seeds (:func:`make_seeds`), each a small source folder generated once: the generic layout
(a synthetic street), TUM, COLMAP text and binary models made from the same street, the
street exported to nerfstudio with its depth as ``sparse_pc.ply`` alone, kapture with its
reconstruction's points and observations, and the SF-Loc
fixtures. Mutations: bit flips, truncation, zeroed ranges, token edits (a number or a
name replaced by a hostile value: ``inf``, ``1e400``, ``2**64``, ``/etc/passwd``, ``../x``),
line drops and duplicates, JSON value edits, and file swaps (a FIFO, a folder, an empty file,
a link to a file outside). Each case runs in a forked child with a memory limit and a timeout
(:func:`in_child`), also used by ``tests/fuzz_pickle.py``. Used by ``tests/test_source_fuzz.py``
(bounded, in CI) and ``benchmarks/fuzz_campaign.py --target sources``.
"""

from __future__ import annotations

import functools
import gc
import json
import os
import random
import resource
import select
import shutil
import signal
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# Imported here, in the parent: a forked child that imports OpenCV while another thread of
# the parent (onnxruntime's pool) held a lock can hang.
import cv2
import numpy as np

from sfmap_format import Datum, SfmapError, open_map
from sfmap_tools.build import SourceError, build
from sfmap_tools.exporters import export_nerfstudio
from sfmap_tools.synth import SynthConfig, generate
from sfmap_tools.synth.colmap import write_colmap_model

from . import fuzz

MEMORY_HEADROOM = 2 << 30
TIMEOUT_S = 60.0
#: A file outside every source folder; no map may ever contain its bytes.
SECRET = b"SFMAP-FUZZ-SECRET-"
HOSTILE_TOKENS = ["inf", "-inf", "nan", "1e400", "-1e400", "18446744073709551616",
                  "9223372036854775808", "-1", "0", "1e-320", "", "x", "/etc/passwd",
                  "../../outside.jpg", "C:\\x.jpg", "images/../../outside.jpg", "\x00", "1,2"]
TEXT_SUFFIXES = (".txt", ".csv", ".json", ".yaml", ".yml", ".xml")


# -- running a case in a limited child ------------------------------------------------------

def _address_space() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024
    return 0


def in_child(task: Callable[[], str], timeout_s: float = TIMEOUT_S) -> str:
    """``task()`` in a forked child under a memory limit; its one-line outcome, or
    ``broken: ...`` for a crash (signal), a hang (timeout) or an exception it let through."""
    limit = _address_space() + MEMORY_HEADROOM
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: limited memory; it answers through the pipe and exits at once
        gc.freeze()  # never finalise the parent's garbage here (see sfmap_format._hdf5.probe)
        os.close(read_end)
        try:
            resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
            outcome = task()
        except BaseException as exc:  # noqa: BLE001 - the point of the fuzzer
            outcome = f"broken: {type(exc).__name__}: {str(exc)[:300]}"
        os.write(write_end, outcome.encode("utf-8", "replace")[:4000])
        os._exit(0)
    os.close(write_end)
    ready, _, _ = select.select([read_end], [], [], timeout_s)
    if not ready:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        os.close(read_end)
        return f"broken: no answer within {timeout_s:.0f} s"
    with os.fdopen(read_end, "rb") as answer:
        text = answer.read().decode("utf-8", "replace")
    _, status = os.waitpid(pid, 0)
    if os.WIFSIGNALED(status):
        return f"broken: killed by signal {os.WTERMSIG(status)}"
    return text or "broken: the child ended without an answer"


def build_outcome(source: Path, work: Path, options: dict[str, Any]) -> str:
    """Build ``source`` (in the child): ``ok``, ``refused: ...`` or ``broken: ...``."""
    out = work / "out.sfmap.zip"
    try:
        build(source, out, datum=Datum.local(), overwrite=True, importer_options=options)
    except (SourceError, SfmapError) as exc:
        if "not enough memory" in str(exc):
            return f"broken: ran out of memory inside the budget: {exc}"
        return f"refused: {str(exc)[:300]}"
    except BaseException as exc:  # noqa: BLE001
        return f"broken: {type(exc).__name__}: {str(exc)[:300]}"
    if SECRET in out.read_bytes():
        return "broken: the map holds the bytes of a file outside the source folder"
    with open_map(out) as m:
        return f"ok: {len(m)} frames"


# -- seeds ----------------------------------------------------------------------------------

@dataclass
class Seed:
    """A source folder, the build options it needs and the files worth mutating."""

    folder: Path
    options: dict[str, Any] = field(default_factory=dict)
    files: list[str] = field(default_factory=list)


def _tum_rows(path: Path) -> list[list[float]]:
    return [[float(v) for v in line.split()] for line in path.read_text().splitlines()
            if line.strip() and not line.startswith("#")]


def _tum_from(street: Path, out: Path) -> None:
    """The street as a TUM RGB-D folder: rgb/ and depth/ named by time, associate by time."""
    out.mkdir()
    (out / "rgb").mkdir()
    (out / "depth").mkdir()
    rows = _tum_rows(street / "groundtruth.txt")
    rgb, depth = [], []
    for row, name in zip(rows, sorted((street / "images").iterdir())):
        stamp = f"{row[0]:.6f}"
        os.link(name, out / "rgb" / f"{stamp}.jpg")
        os.link(street / "depth" / f"{name.stem}.png", out / "depth" / f"{stamp}.png")
        rgb.append(f"{stamp} rgb/{stamp}.jpg\n")
        depth.append(f"{stamp} depth/{stamp}.png\n")
    (out / "rgb.txt").write_text("".join(rgb))
    (out / "depth.txt").write_text("".join(depth))
    shutil.copy(street / "groundtruth.txt", out / "groundtruth.txt")
    shutil.copy(street / "camera.json", out / "camera.json")


SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def _kitti_from(drive: Path, out: Path, frames: int = 3) -> None:
    """The first frames of a KITTI stereo drive (left and right images, calib, poses)."""
    out.mkdir()
    shutil.copy(drive / "calib.txt", out / "calib.txt")
    for side in ("image_l", "image_r"):
        (out / side).mkdir()
        for name in sorted((drive / side).iterdir())[:frames]:
            os.link(name, out / side / name.name)
    lines = (drive / "poses.txt").read_text().splitlines(keepends=True)[:frames]
    (out / "poses.txt").write_text("".join(lines))


def make_seeds(root: Path) -> dict[str, Seed]:
    """Generate every seed source under ``root`` (once; a few seconds; what an earlier run
    left there is replaced). Seeds from ``../shared/data`` (kapture, instant-ngp, KITTI) are
    included where it is present."""
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    generate(root / "synth", SynthConfig(length_m=24, sessions=1, rate_hz=2, width=96,
                                         height=64), overwrite=True)
    street = next(p for p in (root / "synth").iterdir() if p.is_dir())
    (root / "outside.jpg").write_bytes(SECRET * 64)
    _tum_from(street, root / "tum_fr2")
    write_colmap_model(street, root / "colmap_txt", points=60, binary=False)
    write_colmap_model(street, root / "colmap_bin", points=60, binary=True)
    sfloc = Path(__file__).resolve().parent / "data" / "sfloc"
    seeds = {
        "generic": Seed(street, {}, ["sfmap-import.json", "camera.json", "poses.txt",
                                     "images.txt", "gnss.csv", "images/000001.jpg",
                                     "depth/000001.png"]),
        "tum": Seed(root / "tum_fr2", {"camera_file": root / "tum_fr2" / "camera.json"},
                    ["rgb.txt", "depth.txt", "groundtruth.txt", "camera.json"]),
        "colmap_txt": Seed(root / "colmap_txt", {}, ["sparse/cameras.txt", "sparse/images.txt",
                                                     "sparse/points3D.txt"]),
        "colmap_bin": Seed(root / "colmap_bin", {}, ["sparse/cameras.bin", "sparse/images.bin",
                                                     "sparse/points3D.bin"]),
        "sfloc_video": Seed(sfloc / "video", {"images": None, "calib": None},
                            ["poses_post.txt", "calib.txt", "depth_video.pkl",
                             "images/1000.500000.png"]),
    }
    kapture = SHARED / "kapture_samples" / "maupertuis" / "kapture"
    if kapture.is_dir():
        shutil.copytree(kapture / "sensors", root / "kapture" / "sensors", copy_function=os.link)
        _linked(kapture, root / "kapture", ["reconstruction/points3d.txt",
                                            "reconstruction/observations.txt"])
        seeds["kapture"] = Seed(root / "kapture", {}, [
            "sensors/sensors.txt", "sensors/trajectories.txt", "sensors/records_camera.txt",
            "sensors/records_gnss.txt", "sensors/records_data/01.jpg",
            "reconstruction/points3d.txt", "reconstruction/observations.txt"])
    ngp = SHARED / "formats" / "nerfstudio_transforms" / "instant_ngp_colmap2nerf_phone"
    if ngp.is_dir():
        shutil.copytree(ngp, root / "nerfstudio", copy_function=os.link)
        seeds["nerfstudio"] = Seed(root / "nerfstudio", {}, [
            "transforms.json", "newfruit_small/IMG_3626.jpg"])
    built = build(street, root / "street.sfmap.h5", datum=Datum.local("metric"))
    assert built.frames_with_depth, "the street seed has depth for the exported cloud"
    export_nerfstudio(root / "street.sfmap.h5", root / "nerfstudio_ply", voxel=0.5)
    transforms = json.loads((root / "nerfstudio_ply" / "transforms.json").read_text())
    for frame in transforms["frames"]:  # depth from the cloud alone
        del frame["depth_file_path"]
    (root / "nerfstudio_ply" / "transforms.json").write_text(json.dumps(transforms))
    shutil.rmtree(root / "nerfstudio_ply" / "depth")
    seeds["nerfstudio_ply"] = Seed(root / "nerfstudio_ply", {}, [
        "transforms.json", "sparse_pc.ply"])
    seeds.update(_phone_and_slam_seeds(root))
    kitti = SHARED / "kitti" / "seq06_frames000-050_stereo"
    if kitti.is_dir():
        _kitti_from(kitti, root / "kitti")
        seeds["kitti"] = Seed(root / "kitti", {}, ["calib.txt", "poses.txt",
                                                   "image_l/000001.png", "image_r/000001.png"])
    return seeds


def _linked(source: Path, target: Path, files: list[str]) -> Path:
    """``files`` of ``source`` hard-linked into ``target`` (same relative paths)."""
    for relative in files:
        (target / relative).parent.mkdir(parents=True, exist_ok=True)
        os.link(source / relative, target / relative)
    return target


def _phone_and_slam_seeds(root: Path) -> dict[str, Seed]:
    """Thinned copies of the Record3D, Stray Scanner, ORB-SLAM and Metashape samples (three
    or four frames each), where ``../shared/data/formats`` has them."""
    formats, seeds = SHARED / "formats", {}
    record3d = formats / "rgbd_phone_capture" / "record3d_exr_rgbd" / "EXR_RGBD"
    if record3d.is_dir():
        files = ["metadata.json"] + [f"{kind}/{i}.{ext}" for i in (0, 12, 24)
                                     for kind, ext in (("rgb", "jpg"), ("depth", "exr"))]
        seeds["record3d"] = Seed(_linked(record3d, root / "record3d", files), {},
                                 ["metadata.json", "depth/0.exr", "rgb/0.jpg"])
    stray = formats / "rgbd_phone_capture" / "stray_scanner" / "demo2_dataset"
    if stray.is_dir():
        folder = _linked(stray, root / "stray", ["odometry.csv", "camera_matrix.csv",
                                                 "depth/000000.png", "confidence/000000.png"])
        (folder / "rgb").mkdir()
        for frame in range(3):
            cv2.imwrite(str(folder / "rgb" / f"{frame:06d}.jpg"),
                        np.full((144, 192, 3), 40 * frame, np.uint8))
        seeds["stray"] = Seed(folder, {}, ["odometry.csv", "camera_matrix.csv",
                                           "depth/000000.png", "confidence/000000.png"])
    orbslam = formats / "slam_trajectory" / "orbslam3_tum_mono"
    if orbslam.is_dir():
        images = [f"data/dataset/rgb/img{n:04d}.png" for n in (292, 302, 309, 332)]
        folder = _linked(orbslam, root / "orbslam", ["KeyFrameTrajectory.txt",
                                                     "data/dataset/rgb.txt", *images])
        (folder / "camera.json").write_text(json.dumps({
            "model": "PINHOLE", "width": 640, "height": 480,
            "params": [517.3, 516.5, 318.6, 255.3]}))
        seeds["orbslam"] = Seed(folder, {"camera_file": folder / "camera.json"},
                                ["KeyFrameTrajectory.txt", "data/dataset/rgb.txt",
                                 "camera.json", images[0]])
    metashape = formats / "metashape_xml" / "aligned_camera_rig"
    if metashape.is_dir():
        folder = _linked(metashape, root / "metashape", ["cameras.xml"])
        for label in ("001", "009", "017"):
            cv2.imwrite(str(folder / f"{label}.jpg"), np.full((216, 324, 3), 90, np.uint8))
        seeds["metashape"] = Seed(folder, {}, ["cameras.xml", "001.jpg"])
    return seeds


# -- mutations ------------------------------------------------------------------------------

def token_edit(data: bytes, rng: random.Random) -> bytes:
    tokens = data.split()
    if not tokens:
        return data + rng.choice(HOSTILE_TOKENS).encode()
    target = rng.choice(tokens)
    index = data.find(target, rng.randrange(max(len(data) - len(target), 1)) // 2)
    if index < 0:
        index = data.find(target)
    return data[:index] + rng.choice(HOSTILE_TOKENS).encode() + data[index + len(target):]


def line_edit(data: bytes, rng: random.Random) -> bytes:
    lines = data.splitlines(keepends=True)
    if len(lines) < 2:
        return data * 2
    i = rng.randrange(len(lines))
    if rng.random() < 0.5:
        return b"".join(lines[:i] + lines[i + 1:])
    return b"".join(lines[:i] + [lines[i]] * rng.randint(2, 5) + lines[i + 1:])


def json_edit(data: bytes, rng: random.Random) -> bytes:
    try:
        value = json.loads(data)
    except ValueError:
        return fuzz.flip(data, rng)
    paths = fuzz.json_paths(value)
    if not paths:
        return fuzz.flip(data, rng)
    path = rng.choice(paths)
    holder = value
    for key in path[:-1]:
        holder = holder[key]
    hostile: list[Any] = [*fuzz.HOSTILE_VALUES, "/etc/passwd", "../outside.jpg", {"a": [1]},
                          [["x"]], 1e400]
    holder[path[-1]] = rng.choice(hostile)
    text = json.dumps(value, allow_nan=True)
    if rng.random() < 0.1:  # deep nesting, as the JSON parser sees it
        text = text[:-1] + ', "deep": ' + "[" * 100_000 + "]" * 100_000 + "}"
    return text.encode()


TEXT_MUTATIONS: dict[str, Callable[[bytes, random.Random], bytes]] = {
    "flip": fuzz.flip, "truncate": fuzz.truncate, "zero": fuzz.zero_range,
    "token": token_edit, "line": line_edit,
}
BINARY_MUTATIONS: dict[str, Callable[[bytes, random.Random], bytes]] = {
    "flip": fuzz.flip, "truncate": fuzz.truncate, "zero": fuzz.zero_range,
}
SWAPS = ("fifo", "folder", "empty", "link_outside")


def _copy_seed(seed: Seed, target: Path) -> None:
    """Hard-linked copy (cheap); a mutated file is unlinked before it is rewritten."""
    if target.exists():
        shutil.rmtree(target)
    shutil.copytree(seed.folder, target, copy_function=os.link, symlinks=True)


def _replace(path: Path, data: bytes | None, swap: str | None, outside: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()  # never write through the hard link into the seed
    path.parent.mkdir(parents=True, exist_ok=True)
    if swap == "fifo":
        os.mkfifo(path)
    elif swap == "folder":
        path.mkdir()
    elif swap == "empty":
        path.write_bytes(b"")
    elif swap == "link_outside":
        path.symlink_to(outside)
    else:
        path.write_bytes(data or b"")


def mutate_case(seeds: dict[str, Seed], rng: random.Random, target: Path, outside: Path
                ) -> tuple[str, Seed]:
    """Copy a random seed to ``target`` and damage one of its files; the mutation's name."""
    name = rng.choice(sorted(seeds))
    seed = seeds[name]
    _copy_seed(seed, target)
    relative = rng.choice(seed.files)
    path = target / relative
    if rng.random() < 0.08:
        swap = rng.choice(SWAPS)
        _replace(path, None, swap, outside)
        return f"{name} {relative} {swap}", seed
    data = (seed.folder / relative).read_bytes()
    if relative.endswith(".json") and rng.random() < 0.6:
        mutation, mutated = "json", json_edit(data, rng)
    else:
        table = TEXT_MUTATIONS if relative.endswith(TEXT_SUFFIXES) else BINARY_MUTATIONS
        mutation = rng.choice(sorted(table))
        mutated = table[mutation](data, rng)
    _replace(path, mutated, None, outside)
    return f"{name} {relative} {mutation}", seed


def options_for(seed: Seed, folder: Path) -> dict[str, Any]:
    """The seed's build options, with paths that live in the source pointing into ``folder``."""
    options = dict(seed.options)
    if "images" in options:  # the SF-Loc video seed: images and calib beside the pickle
        options.update(images=folder / "images", calib=folder / "calib.txt")
    if "camera_file" in options:
        options["camera_file"] = folder / "camera.json"
    return options


def campaign(cases: int, seed: int, work: Path,
             progress: Callable[[int, list[str]], None] | None = None) -> list[str]:
    """``cases`` damaged sources through ``build`` (each in a limited child); what broke."""
    rng = random.Random(seed)
    work.mkdir(parents=True, exist_ok=True)
    seeds = make_seeds(work / "seeds")
    outside = work / "seeds" / "outside.jpg"
    broken: list[str] = []
    target = work / "case"
    for case in range(cases):
        mutation, chosen = mutate_case(seeds, rng, target, outside)
        outcome = in_child(functools.partial(build_outcome, target, work,
                                             options_for(chosen, target)))
        if outcome.startswith("broken"):
            broken.append(f"{mutation}: {outcome}")
        if progress is not None:
            progress(case + 1, broken)
    return broken
