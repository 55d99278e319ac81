"""Faults in long jobs (issue 25): SIGKILL at several moments, and a full disk, during
``tile``, tile-set ``merge`` and ``sparsify``, ``recode``, ``densify`` and ``subset``.
Afterwards the output is the old one or a complete new one that validates, and running the
command again succeeds.

The kills land at fractions of the time an undisturbed run takes on this machine, so they
hit the job at different stages (loading, computing, writing tiles or frames, the manifest),
the second on what the first left behind;
the file size limit stands in for a full disk (both fail writes the same way).
"""

from __future__ import annotations

import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from sfmap_format import validate
from sfmap_format.tiles import TileSet, validate_tileset

from .tiling_helpers import street_points, write_street_map

#: Tests sharing this module's fixtures run on one pytest-xdist worker (built once).
pytestmark = pytest.mark.xdist_group("long-job-street")

REPO = Path(__file__).resolve().parents[1]
#: Kill moments, as fractions of an undisturbed run's duration.
KILL_AT = (0.5, 0.85)
LAUNCHER = [sys.executable, "-c", f"import sys; sys.path.insert(0, {str(REPO)!r}); "
            "from sfmap_tools.cli.launch import main; main()"]


@pytest.fixture(scope="module")
def street(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 120 m street grid (240 frames), a second drive over part of it, and a 12-frame
    street for densify (whose plane sweep takes a second a frame)."""
    folder = tmp_path_factory.mktemp("faults")
    points, headings = street_points(extent_m=120.0)
    write_street_map(folder / "city.sfmap.h5", points, headings)
    write_street_map(folder / "street.sfmap.h5", points[:12], headings[:12])
    keep = points[:, 0] < 50
    write_street_map(folder / "drive.sfmap.h5", points[keep] + 0.3, headings[keep],
                     session="s1", prefix="g", seed=1, t0=2 * 10**18)
    return folder


def _snapshot(target: Path) -> dict[str, bytes]:
    """The bytes of a map, or of a tile-set manifest and every file in its folder tree."""
    if target.suffix == ".json":
        return {str(p.relative_to(target.parent)): p.read_bytes()
                for p in sorted(target.parent.rglob("*")) if p.is_file()}
    return {target.name: target.read_bytes()} if target.exists() else {}


def _complete(target: Path) -> bool:
    """The output is a whole, valid map or tile set (every tile it names valid)."""
    if target.suffix == ".json":
        if not validate_tileset(target).valid:
            return False
        tiles = TileSet.read(target).tiles
        return all(validate(target.parent / t.path).valid for t in tiles)
    return validate(target).valid


def _unchanged_or_complete(target: Path, before: dict[str, bytes]) -> bool:
    if target.suffix == ".json":
        if target.read_bytes() == before.get(target.name):
            # the old manifest: every file it names must be the old file
            names = [t.path for t in TileSet.read(target).tiles]
            now = _snapshot(target)
            return all(now.get(n) == before.get(n) for n in names)
        return _complete(target)
    if not target.exists():
        return not before
    return target.read_bytes() == before.get(target.name) or _complete(target)


def _run(args: list[str], limit: int | None = None, kill_after: float | None = None
         ) -> tuple[int, str, float]:
    def limited() -> None:
        if limit is not None:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes past it fail with EFBIG
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    started = time.monotonic()
    child = subprocess.Popen([*LAUNCHER, *args], stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True, preexec_fn=limited)
    if kill_after is not None:
        try:
            child.wait(timeout=kill_after)
        except subprocess.TimeoutExpired:
            os.kill(child.pid, signal.SIGKILL)
    _, err = child.communicate(timeout=300)
    return child.returncode, err, time.monotonic() - started


@pytest.fixture(scope="module")
def old_tileset(street: Path) -> Path:
    """The tile set the in-place jobs start from, made once (laid down by copying)."""
    manifest = street / "old" / "c.sfmap-tiles.json"
    subprocess.run([*LAUNCHER, "tile", str(street / "city.sfmap.h5"), "-o", str(manifest),
                    "--size", "40", "--halo", "10"], check=True, capture_output=True)
    return manifest


def _jobs(street: Path, old_tileset: Path, work: Path
          ) -> dict[str, tuple[list[str], Path, Callable[[], None]]]:
    """name -> (arguments, the output they change, how to lay the old output down)."""
    manifest = work / "set" / old_tileset.name
    out = work / "out.sfmap.h5"

    def lay_tileset() -> None:
        shutil.rmtree(manifest.parent, ignore_errors=True)
        shutil.copytree(old_tileset.parent, manifest.parent)

    def lay_map() -> None:
        shutil.copy(street / "drive.sfmap.h5", out)

    return {
        "tile": (["tile", str(street / "city.sfmap.h5"), "-o", str(manifest), "--size", "30",
                  "--halo", "8", "--overwrite"], manifest, lay_tileset),
        "merge": (["merge", str(manifest), str(street / "drive.sfmap.h5"), "--radius", "8",
                   "--policy", "freshness"],
                  manifest, lay_tileset),
        "sparsify": (["sparsify", str(manifest), "--radius", "8"], manifest, lay_tileset),
        "recode": (["recode", str(street / "city.sfmap.h5"), "-o", str(out), "--max-side", "48",
                    "--codec", "webp", "--overwrite"], out, lay_map),
        "densify": (["densify", str(street / "street.sfmap.h5"), "-o", str(out),
                     "--overwrite"],
                    out, lay_map),
        "subset": (["subset", str(street / "city.sfmap.h5"), "--near-enu", "60,60", "--radius",
                    "60", "-o", str(out), "--overwrite"], out, lay_map),
    }


@pytest.mark.parametrize("job", ["tile", "merge", "sparsify", "recode", "densify", "subset"])
def test_a_killed_or_starved_long_job_leaves_the_old_or_the_new_output(
        street: Path, old_tileset: Path, tmp_path: Path, job: str) -> None:
    args, target, lay_old = _jobs(street, old_tileset, tmp_path)[job]
    lay_old()
    code, err, duration = _run(args)  # undisturbed: how long the job takes here
    assert code == 0, err
    assert _complete(target)
    written = _snapshot(target)
    lay_old()
    for fraction in KILL_AT:  # the second kill lands on what the first one left
        before = _snapshot(target)
        _run(args, kill_after=duration * fraction)
        assert _unchanged_or_complete(target, before), (job, fraction)
    code, err, _ = _run(args)  # and a rerun over what both left succeeds
    assert code == 0, (job, err)
    assert _complete(target)
    lay_old()
    before = _snapshot(target)
    # below the smallest file the job writes (a tile, or the map): the first one fails
    smallest = min(len(v) for v in written.values())
    code, err, _ = _run(args, limit=max(4096, smallest // 2))
    assert code == 1, (job, err[-2000:])
    lines = [line for line in err.splitlines() if line.strip()]
    assert lines and lines[-1].startswith("error: ") and "Traceback" not in err, (job, err)
    assert _unchanged_or_complete(target, before)
    assert _snapshot(target) == before, job  # a refused write changes nothing
    # what the killed runs left (temporaries of dead writers) is gone after the rerun
    assert not list(tmp_path.rglob(".*.tmp-*")), job
