"""A writer killed with SIGKILL mid-write leaves the existing target intact and no partial file."""

import errno
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from sfmap_format import open_map, validate
from sfmap_format._hdf5 import GuardedFile
from sfmap_tools.cli.app import interrupt_again

from .conftest import write_test_map

CHILD = r"""
import sys, time, numpy as np
sys.path.insert(0, {repo!r})
from tests.conftest import CAMERA, DATUM, DEPTH_CAMERA
from sfmap_format import Frame, MapWriter, Session
from sfmap_format.codecs import encode_jpeg
image = encode_jpeg(np.zeros((48, 64), np.uint8))
with MapWriter({target!r}, datum=DATUM, cameras=[CAMERA], sessions=[Session(session_id="s")],
               overwrite=True) as w:
    for i in range(10**7):
        w.add_frame(Frame(frame_id=f"k{{i}}", session_id="s", camera_id="cam", timestamp_ns=i,
                          t_world_cam=[i, 0, 0], q_world_cam=[1, 0, 0, 0]), image=image)
        if i == 300:
            print("writing", flush=True)
"""


@pytest.mark.parametrize("suffix", ["h5", "zip"])
def test_sigkill_mid_write_keeps_old_file(tmp_path, suffix):
    from pathlib import Path

    target = write_test_map(tmp_path / f"map.sfmap.{suffix}", frames=5)
    before = target.read_bytes()
    repo = str(Path(__file__).resolve().parents[1])
    child = subprocess.Popen([sys.executable, "-c", CHILD.format(repo=repo, target=str(target))],
                             stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "writing"
    time.sleep(0.2)
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    assert target.read_bytes() == before
    assert validate(target).valid
    with open_map(target) as m:
        assert len(m) == 5
    names = [p.name for p in tmp_path.iterdir()]
    assert all(n == target.name or n.startswith(f".{target.name}.tmp-") or
               n.startswith(".sfmap-rows-") for n in names), names


def test_sigterm_unwinds_the_cli_and_a_killed_writers_temporary_is_removed(tmp_path):
    from pathlib import Path

    repo = str(Path(__file__).resolve().parents[1])
    out = tmp_path / "scene"
    child = subprocess.Popen([sys.executable, "-c", "import sys; sys.path.insert(0, %r); "
                              "from sfmap_tools.cli.app import main; main()" % repo,
                              "synth", str(out), "--length", "400"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    time.sleep(6)
    child.send_signal(signal.SIGTERM)
    assert child.wait(timeout=60) == 143
    assert "Traceback" not in child.stderr.read()
    assert not list(tmp_path.rglob(".*.tmp-*"))
    # A temporary left by a writer that was SIGKILLed (its PID is gone) is removed by the
    # next write to the same target; one of a running writer is left alone.
    target = tmp_path / "m.sfmap.h5"
    dead = tmp_path / f".{target.name}.tmp-{2 ** 22 + 12345}-deadbeef"
    alive = tmp_path / f".{target.name}.tmp-{os.getpid()}-cafecafe"
    dead.write_bytes(b"partial")
    alive.write_bytes(b"partial")
    write_test_map(target, frames=2)
    assert not dead.exists() and alive.exists()


def test_ctrl_c_at_any_moment_of_a_command_prints_no_traceback(tmp_path):
    """SIGINT while the libraries load, while the command runs and while it shuts down: the
    process ends quietly (killed by SIGINT before the command starts, exit 130 while it runs,
    or done), never with a KeyboardInterrupt traceback. The delays count from the moment the
    interpreter has started (its own start-up, site imports included, is Python's, not
    tested: on a loaded machine it takes longer than the first delays); the child then keeps
    the default SIGINT action as the console script's first line does."""
    target = write_test_map(tmp_path / "map.sfmap.zip", frames=5)
    launcher = [sys.executable, "-c", "import signal; signal.signal(signal.SIGINT, "
                "signal.SIG_DFL); print('up', flush=True); "
                "from sfmap_tools.cli.launch import main; main()"]
    outcomes = set()
    for delay in (0.0, 0.04, 0.1, 0.2, 0.3, 0.5, 0.8, 1.2, 1.6, 2.0, 3.0):
        child = subprocess.Popen([*launcher, "convert", str(target),
                                  str(tmp_path / "out.sfmap.h5"), "--overwrite"],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert child.stdout.readline().strip() == "up"
        time.sleep(delay)
        child.send_signal(signal.SIGINT)
        _, err = child.communicate(timeout=60)
        assert "Traceback" not in err and "KeyboardInterrupt" not in err, (delay, err)
        assert child.returncode in (0, 130, -signal.SIGINT), (delay, child.returncode, err)
        outcomes.add(child.returncode)
    assert -signal.SIGINT in outcomes  # the early signals did land while loading
    assert not list(tmp_path.glob(".*tmp*"))  # and no run left a temporary behind


def test_a_ctrl_c_that_lands_in_a_finaliser_is_delivered_again(monkeypatch):
    """A SIGINT whose KeyboardInterrupt Python raises inside a weakref callback or a
    ``__del__`` is not printed as an ignored exception (a traceback on the user's terminal,
    seen in the test above) and not lost: it is raised again where the command can unwind.
    Other unraisable exceptions still reach the previous hook."""
    seen = []
    monkeypatch.setattr(sys, "unraisablehook", interrupt_again(seen.append))

    class Finalised:
        def __init__(self, error: type[BaseException]) -> None:
            self.error = error

        def __del__(self) -> None:
            raise self.error

    Finalised(RuntimeError)
    assert [u.exc_type for u in seen] == [RuntimeError]
    with pytest.raises(KeyboardInterrupt):
        Finalised(KeyboardInterrupt)
        for _ in range(1000):  # the interrupt lands at the next check of the main thread
            time.sleep(0.001)
    assert len(seen) == 1


DISK_FULL = r"""
import resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG
resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))
sys.argv = ["sfmap", "convert", {source!r}, {target!r}, "--overwrite"]
from sfmap_tools.cli.launch import main
main()
"""


@pytest.mark.parametrize("suffix", ["h5", "zip"])
def test_a_full_disk_is_one_error_line_and_the_old_file_survives(tmp_path, suffix):
    """The file size limit stands in for a full disk (both fail writes the same way); the
    limits put the failure in the blobs, the columns and the manifest."""
    source = write_test_map(tmp_path / f"source.sfmap.{'zip' if suffix == 'h5' else 'h5'}",
                            frames=40)
    target = write_test_map(tmp_path / f"map.sfmap.{suffix}", frames=2)
    before = target.read_bytes()
    for limit in (4_000, 20_000, 60_000, len(before) + 30_000):
        result = subprocess.run(
            [sys.executable, "-c", DISK_FULL.format(limit=limit, source=str(source),
                                                    target=str(target))],
            capture_output=True, text=True, timeout=120, check=False)
        assert result.returncode == 1, (limit, result.returncode, result.stderr[-2000:])
        errors = [line for line in result.stderr.splitlines() if line.strip()]
        assert len(errors) == 1 and errors[0].startswith("error: "), (limit, result.stderr)
        assert str(target) in errors[0] and "writing the map failed" in errors[0]
        assert target.read_bytes() == before
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
            [source.name, target.name])  # no temporary, no spill file


def test_after_a_failed_write_libhdf5_reads_back_what_it_wrote(tmp_path):
    """Once the disk is full the guarded file stops writing but keeps the bytes, so that
    libhdf5 reading back a block it has just written (a B-tree node, a compressed chunk)
    gets its own data: zeros there made it fail, and in a tile-set merge crash with SIGSEGV."""
    guard = GuardedFile(tmp_path / "full.h5")
    with h5py.File(guard, "w") as h5:
        h5.create_dataset("before", data=np.arange(1000))
        h5.flush()
        guard.failure = OSError(errno.EFBIG, "File too large")  # the disk fills here
        rng = np.random.default_rng(0)
        arrays = {f"g{i % 7}/a{i}": rng.normal(size=(int(rng.integers(1, 3000)), 3))
                  for i in range(200)}
        for name, array in arrays.items():
            h5.create_dataset(name, data=array, compression="gzip", chunks=True)
        h5.flush()
        assert all(np.array_equal(h5[name][...], array) for name, array in arrays.items())
        assert np.array_equal(h5["before"][...], np.arange(1000))
    guard.close()
    assert (tmp_path / "full.h5").stat().st_size < 20_000  # nothing after the failure on disk
