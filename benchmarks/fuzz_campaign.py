"""The long fuzz campaign: damaged maps, pickles or importer sources, with the promises checked.

    python benchmarks/fuzz_campaign.py --cases 100000 [--target maps|pickles|sources|tiles|all]
                                       [--seed 0] [--workdir out/fuzz] [--minutes M]
                                       [--workers N]

``--target maps`` (the default): each case is one mutated corpus file (bit flips, truncation,
zeroed ranges, manifest and container edits: ``tests/fuzz.py``) run through the ten reading
commands of ``tests.fuzz.commands`` in-process, with the promises of the README as the
assertions. ``--target pickles``: each case is one mutated SF-Loc pickle
(``tests/fuzz_pickle.py``: flips, truncations, opcode edits, wrong-typed fields) loaded and
built in a forked child with a memory limit. ``--target sources``: each case is a damaged
importer source (generic, TUM, COLMAP text and binary, SF-Loc, kapture, KITTI:
``tests/fuzz_sources.py``) through ``build`` in a limited child. ``--target tiles``: each case
is a mutated tile set (lying manifests, tile paths out of the folder, FIFOs, counts, grids,
nesting: ``tests/fuzz_tiles.py``) through every tile-set command, with a malformed query
filter. ``--target all`` shares the cases between the four harnesses. Workers run in separate
processes (each with its own work folder). Prints cases, runs, broken promises by class with
one example each and cases per second. Exit status 1 when any promise broke.
"""

from __future__ import annotations

import argparse
import collections
import multiprocessing
import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests import fuzz, fuzz_pickle, fuzz_sources, fuzz_tiles

TARGETS = {"maps": fuzz.campaign, "pickles": fuzz_pickle.campaign,
           "sources": fuzz_sources.campaign, "tiles": fuzz_tiles.campaign}


def _worker(args: tuple[str, int, int, Path, float]) -> tuple[int, list[str]]:
    target, cases, seed, work, deadline = args
    from sfmap_format import _hdf5

    _hdf5.PROBE_TIMEOUT_S = 0.5  # the corpus maps probe in milliseconds (as in the tests)
    done, latest = 0, []

    def progress(count: int, found: list) -> None:
        nonlocal done, latest
        done, latest = count, found
        if time.time() > deadline:
            raise TimeoutError

    try:
        TARGETS[target](cases, seed, work, progress)
    except TimeoutError:
        pass  # a time-limited run: what was found so far
    return done, [str(b) for b in latest]


#: Runs per case: how many commands each target's case goes through.
RUNS = {"maps": len(fuzz.commands(Path("x"), Path("."))), "pickles": 1, "sources": 1,
        "tiles": len(fuzz_tiles.commands(Path("x"), Path("."), random.Random(0)))}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cases", type=int, default=100_000)
    parser.add_argument("--target", choices=sorted(TARGETS) + ["all"], default="maps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workdir", type=Path, default=Path("out/fuzz"))
    parser.add_argument("--minutes", type=float, default=None,
                        help="stop after this long (--target all: an equal share each)")
    parser.add_argument("--workers", type=int, default=2)
    options = parser.parse_args()
    targets = sorted(TARGETS) if options.target == "all" else [options.target]
    started = time.time()
    jobs = []
    for n, target in enumerate(targets):
        deadline = (started + 60 * options.minutes * (n + 1) / len(targets)
                    if options.minutes else float("inf"))
        share = -(-options.cases // (options.workers * len(targets)))
        jobs += [(target, share, options.seed * 1000 + k, options.workdir / target / f"w{k}",
                  deadline) for k in range(options.workers)]
    with multiprocessing.get_context("spawn").Pool(options.workers) as pool:
        results = pool.map(_worker, jobs)
    seconds = time.time() - started
    print("| target | cases | runs | broken promises |\n| --- | --- | --- | --- |")
    total_cases = total_runs = 0
    broken: list[str] = []
    for target in targets:
        mine = [r for job, r in zip(jobs, results) if job[0] == target]
        cases = sum(done for done, _ in mine)
        found = [b for _, f in mine for b in f]
        total_cases += cases
        total_runs += cases * RUNS[target]
        broken += found
        print(f"| {target} | {cases} | {cases * RUNS[target]} | {len(found)} |")
    print(f"| all | {total_cases} | {total_runs} | {len(broken)} |")
    print(f"seconds {seconds:.0f}, cases/s {total_cases / max(seconds, 1e-9):.1f}")
    classes = collections.Counter(b.split(": ", 2)[-1].split(":")[0] for b in broken)
    for problem, count in classes.most_common():
        example = next(b for b in broken if problem in b)
        print(f"  {count:6d}  {problem}   e.g. {example[:160]}")
    return 1 if broken else 0


if __name__ == "__main__":
    raise SystemExit(main())
