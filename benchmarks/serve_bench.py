"""``sfmap serve`` under load: simulated devices replaying a synthetic query session.

    python benchmarks/serve_bench.py [--work out/serve-bench] [--length 300]
                                     [--devices 1,4,16] [--workers 1,2] [--soak 0]

A synthetic street (``sfmap synth``, 512x384 at 2 Hz): session A with its true poses is the
map (sparsified at Xi 0.5, VLAD described); session B's images with their odometry are the
queries. The baseline, measured in the same run: ``sfmap localize`` on the queries as two
processes side by side (the throughput a 2-core machine gets offline) and the offline median
per query. Then for each ``--workers`` value a server is started (time to its first answer
measured) and 1, 4, 16 devices (threads, each its own session) replay every query in order
at once: throughput, p50 / p99 latency, errors, and whether every device's answers equal the
offline results (same status, position within 1 mm). Peak RSS per worker. ``--soak S`` then
keeps 4 devices looping for S seconds and samples the workers' RSS (growth from the first to
the last minute). Results as JSON in the work folder.

The devices run in this process, on the same cores as the server: their HTTP work is counted
against the server's throughput, as it would be for a co-located app.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "examples"))

from serve_client import ServeError, ServerProcess  # noqa: E402 (examples/ on the path)


def scene(work: Path, length: float) -> tuple[Path, Path]:
    """The map and the query folder (made once per work folder and length)."""
    from sfmap_tools.synth import SynthConfig
    from sfmap_tools.synth.localization import localization_scene

    root = work / f"scene-{length:g}"
    if (root / "map.sfmap.h5").exists():
        return root / "map.sfmap.h5", root / "scene" / "session-b"
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    return localization_scene(root, SynthConfig(length_m=length, sessions=2, width=512,
                                                height=384, rate_hz=2.0, seed=4))


def load_queries(folder: Path) -> list[tuple[bytes, int, str]]:
    odometry = np.loadtxt(folder / "poses.txt")
    names = [line.split()[1] for line in (folder / "images.txt").read_text().splitlines()]
    return [((folder / name).read_bytes(), round(row[0] * 1e9),
             ",".join(f"{v:.17g}" for v in row[1:8])) for row, name in zip(odometry, names)]


def offline(map_path: Path, folder: Path, work: Path
            ) -> tuple[list[dict], float, float, float]:
    """Rows of ``sfmap localize``; the throughput of two processes side by side (queries/s),
    over their wall time (with start-up and map opening) and over their time localizing
    (the sum of their per-query totals: the stricter baseline); the offline median per query
    (ms)."""
    command = [sys.executable, "-c", "from sfmap_tools.cli.app import main; main()",
               "localize", str(map_path), "--images", str(folder / "images"), "--odometry",
               str(folder / "poses.txt"), "--overwrite"]
    started = time.perf_counter()
    runs = [subprocess.Popen([*command, "-o", str(work / f"offline{k}.csv")],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            for k in range(2)]
    for run in runs:
        _, err = run.communicate()
        if run.returncode:
            raise SystemExit(f"sfmap localize failed: {err}")
    wall = time.perf_counter() - started
    tables = []
    for k in range(2):
        with open(work / f"offline{k}.csv", newline="") as handle:
            tables.append(list(csv.DictReader(handle)))
    totals = [[float(r["ms_total"]) for r in rows if r.get("ms_total")] for rows in tables]
    localizing = sum(len(t) / (sum(t) / 1000) for t in totals)
    return tables[0], 2 * len(tables[0]) / wall, localizing, float(np.median(totals[0]))


def same(answer: dict, row: dict) -> bool:
    if answer["status"] != row["status"]:
        return False
    if not row["t_x"]:
        return answer["t_x"] is None
    return all(abs(answer[k] - float(row[k])) < 1e-3 for k in ("t_x", "t_y", "t_z"))


def replay(server: ServerProcess, queries: list, devices: int) -> dict:
    """``devices`` sessions replaying every query at once; latency, throughput, answers."""
    latencies: list[float] = []
    answers: dict[int, list[dict | None]] = {}
    errors: list[str] = []

    def device(k: int) -> None:
        client = type(server.client)(server.client.base_url, server.client.token, 120)
        session = client.open_session()
        mine: list[dict | None] = []
        for image, stamp, odometry in queries:
            sent = time.perf_counter()
            try:
                mine.append(client.localize(image, session=session, timestamp_ns=stamp,
                                            odometry=odometry)["result"])
            except (ServeError, OSError) as exc:
                errors.append(str(exc))
                mine.append(None)
            latencies.append(time.perf_counter() - sent)
        client.close_session(session)
        answers[k] = mine

    started = time.perf_counter()
    threads = [threading.Thread(target=device, args=(k,)) for k in range(devices)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    wall = time.perf_counter() - started
    ms = np.array(latencies) * 1000
    return {"devices": devices, "queries": len(latencies), "wall_s": wall,
            "throughput_qps": len(latencies) / wall, "p50_ms": float(np.percentile(ms, 50)),
            "p99_ms": float(np.percentile(ms, 99)), "errors": len(errors),
            "answers": answers}


def worker_rss_mb(server: ServerProcess) -> list[float]:
    """Peak resident memory of each worker (VmHWM), MB."""
    peaks = []
    for pid in server.client.request("GET", "/health")[1]["worker_pids"]:
        status = Path(f"/proc/{pid}/status").read_text()
        line = next(x for x in status.splitlines() if x.startswith("VmHWM:"))
        peaks.append(int(line.split()[1]) / 1024)
    return peaks


def current_rss_mb(server: ServerProcess) -> float:
    total = 0.0
    for pid in server.client.request("GET", "/health")[1]["worker_pids"]:
        status = Path(f"/proc/{pid}/status").read_text()
        line = next(x for x in status.splitlines() if x.startswith("VmRSS:"))
        total += int(line.split()[1]) / 1024
    return total


def soak(server: ServerProcess, queries: list, seconds: float) -> dict:
    """4 devices looping over the queries for ``seconds``; RSS sampled every 10 s."""
    stop = time.monotonic() + seconds
    samples: list[tuple[float, float]] = []
    done = {"queries": 0, "errors": 0}

    def device() -> None:
        client = type(server.client)(server.client.base_url, server.client.token, 120)
        while time.monotonic() < stop:
            session = client.open_session()
            for image, stamp, odometry in queries:
                if time.monotonic() >= stop:
                    break
                try:
                    client.localize(image, session=session, timestamp_ns=stamp,
                                    odometry=odometry)
                except (ServeError, OSError):
                    done["errors"] += 1
                done["queries"] += 1
            client.close_session(session)

    threads = [threading.Thread(target=device) for _ in range(4)]
    start = time.monotonic()
    for thread in threads:
        thread.start()
    while any(t.is_alive() for t in threads):
        samples.append((time.monotonic() - start, current_rss_mb(server)))
        time.sleep(10)
    first = [m for t, m in samples if t <= 60] or [samples[0][1]]
    last = [m for t, m in samples if t >= samples[-1][0] - 60] or [samples[-1][1]]
    return {"seconds": seconds, **done, "rss_first_minute_mb": float(np.mean(first)),
            "rss_last_minute_mb": float(np.mean(last)), "samples": samples}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, default=REPO / "out" / "serve-bench")
    parser.add_argument("--length", type=float, default=300.0)
    parser.add_argument("--devices", default="1,4,16")
    parser.add_argument("--workers", default="1,2")
    parser.add_argument("--soak", type=float, default=0.0, help="seconds (0: none)")
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    map_path, folder = scene(args.work, args.length)
    queries = load_queries(folder)
    rows, offline_wall_qps, offline_qps, offline_ms = offline(map_path, folder, args.work)
    print(f"{len(queries)} queries; offline, 2 x sfmap localize side by side: "
          f"{offline_wall_qps:.2f} queries/s over their wall time (start-up included), "
          f"{offline_qps:.2f} over their time localizing (the baseline below); median "
          f"{offline_ms:.1f} ms per query")
    report: dict = {"queries": len(queries), "offline_qps": offline_qps,
                    "offline_wall_qps": offline_wall_qps, "offline_median_ms": offline_ms,
                    "runs": []}
    print("| workers | devices | queries/s | vs offline | p50 ms | p99 ms | p99 / offline "
          "median | errors | equal to offline |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for workers in (int(w) for w in args.workers.split(",")):
        server = ServerProcess(map_path, "--workers", str(workers), "--max-queue", "64")
        try:
            first = time.perf_counter()
            server.client.localize(queries[0][0])
            startup = server.ready_s + time.perf_counter() - first
            for devices in (int(d) for d in args.devices.split(",")):
                run = replay(server, queries, devices)
                equal = all(a is not None and same(a, r) for answers in run.pop("answers")
                            .values() for a, r in zip(answers, rows))
                run.update(workers=workers, equal_to_offline=equal,
                           startup_to_first_answer_s=startup)
                report["runs"].append(run)
                print(f"| {workers} | {devices} | {run['throughput_qps']:.2f} | "
                      f"{run['throughput_qps'] / offline_qps:.2f} | {run['p50_ms']:.0f} | "
                      f"{run['p99_ms']:.0f} | {run['p99_ms'] / offline_ms:.1f} | "
                      f"{run['errors']} | {'yes' if equal else 'NO'} |")
            rss = worker_rss_mb(server)
            report.setdefault("peak_rss_mb", {})[workers] = rss
            print(f"workers {workers}: start-up to the first answer {startup:.1f} s, peak RSS "
                  f"per worker {', '.join(f'{m:.0f}' for m in rss)} MB")
            if args.soak and workers == max(int(w) for w in args.workers.split(",")):
                result = soak(server, queries, args.soak)
                report["soak"] = result
                print(f"soak {args.soak:.0f} s, 4 devices: {result['queries']} queries, "
                      f"{result['errors']} errors; workers' RSS {result['rss_first_minute_mb']:.0f}"
                      f" MB in the first minute, {result['rss_last_minute_mb']:.0f} MB in the "
                      "last")
        finally:
            server.stop()
    (args.work / "serve_bench.json").write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
