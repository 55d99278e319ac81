"""``sfmap serve`` (issue 29): the real server (uvicorn on a free port, started with the CLI)
answering over HTTP: sessions equal to the offline localizer, the GeoPose against pyproj,
every bad input class, the token, the queue limit, idle expiry, a killed worker and a
graceful shutdown."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("fastapi",
                    reason="sfmap serve needs the serve extra: pip install -e '.[serve]'")
pytest.importorskip("uvicorn", reason="sfmap serve needs the serve extra")

from pyproj import Transformer

from sfmap_format.pose import pose_matrix, quat_xyzw_to_wxyz
from sfmap_tools.localize import LocalizerConfig, open_localizer
from sfmap_tools.synth import SynthConfig
from sfmap_tools.synth.localization import localization_scene

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "examples"))
from serve_client import Client, ServeError, ServerProcess, free_port  # noqa: E402

pytestmark = pytest.mark.xdist_group("serve")

TOKEN = "test-token-123"
CONFIG = SynthConfig(length_m=80, sessions=2, width=256, height=192, rate_hz=2.0, seed=9,
                     overlap_shift=0.3, gnss_sigma_h_m=0.05, gnss_sigma_v_m=0.1,
                     gnss_outlier_rate=0.0)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A described map of session A (true poses) and session B's images with odometry."""
    map_path, folder = localization_scene(tmp_path_factory.mktemp("serve"), CONFIG)
    odometry = np.loadtxt(folder / "poses.txt")
    names = [line.split()[1] for line in (folder / "images.txt").read_text().splitlines()]
    queries = [((folder / name).read_bytes(), round(row[0] * 1e9),
                ",".join(f"{v:.17g}" for v in row[1:8])) for row, name in zip(odometry, names)]
    return map_path, queries


class Server(ServerProcess):
    """The real server with the test token, and a way to find its workers."""

    def __init__(self, map_path: Path, *options: str) -> None:
        super().__init__(map_path, *options, token=TOKEN)
        self.client.timeout_s = 60

    def workers(self) -> list[int]:
        """The pids of the worker processes (the server's spawned children)."""
        pids = [int(p) for task in Path(f"/proc/{self.process.pid}/task").iterdir()
                for p in (task / "children").read_text().split()]  # started from any thread
        return sorted(p for p in pids if b"spawn_main" in _cmdline(p))


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:  # ended meanwhile
        return b""


@pytest.fixture(scope="module")
def server(scene):
    running = Server(scene[0], "--workers", "2", "--max-pixels", "100000")
    yield running
    code, err = running.stop()
    assert code == 0, err
    assert "Traceback" not in err


def _offline(map_path: Path, queries) -> list[dict]:
    rows = []
    with open_localizer(map_path, LocalizerConfig(max_pixels=100000)) as localizer:
        for image, stamp, odometry in queries:
            values = [float(v) for v in odometry.split(",")]
            rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(image, np.uint8), cv2.IMREAD_COLOR),
                               cv2.COLOR_BGR2RGB)
            pose = pose_matrix(values[:3], quat_xyzw_to_wxyz(np.array(values[3:])))
            rows.append(localizer.localize(rgb, stamp, pose).to_row())
    return rows


def _same(served: dict, offline: dict) -> None:
    assert served["status"] == offline["status"]
    if offline["t_x"] is None:
        assert served["t_x"] is None
        return
    for key in ("t_x", "t_y", "t_z"):
        assert abs(served[key] - offline[key]) < 1e-3  # within 1 mm


def test_sessions_answer_like_the_offline_localizer_and_do_not_mix(scene, server):
    map_path, queries = scene
    offline = _offline(map_path, queries)
    assert sum(r["status"] in ("ok", "propagated") for r in offline) >= len(queries) // 2
    client = server.client
    first, second = client.open_session(), client.open_session()
    answers = {first: [], second: []}
    for image, stamp, odometry in queries:  # two devices interleaved, on both workers
        for session in (first, second):
            answers[session].append(client.localize(image, session=session,
                                                    timestamp_ns=stamp, odometry=odometry))
    for session in (first, second):
        assert [a["session"] for a in answers[session]] == [session] * len(queries)
        for answer, row in zip(answers[session], offline):
            _same(answer["result"], row)
    client.close_session(first)
    with pytest.raises(ServeError) as closed:
        client.localize(queries[0][0], session=first, timestamp_ns=10**19)
    assert closed.value.status == 404 and closed.value.body["field"] == "session"


def test_the_geopose_agrees_with_pyproj(scene, server):
    map_path, queries = scene
    client = server.client
    session = client.open_session()
    answers = [client.localize(image, session=session, timestamp_ns=stamp, odometry=odometry)
               for image, stamp, odometry in queries[:8]]
    answer = next(a for a in answers if a["geopose"] is not None)
    row, geopose = answer["result"], answer["geopose"]
    assert set(geopose) == {"position", "quaternion"}
    with open_localizer(map_path) as localizer:
        lat0, lon0, h0 = localizer.map.datum.origin
    # independent: PROJ's topocentric conversion at the datum origin and at the camera
    topo = "+proj=pipeline +step +proj=cart +ellps=WGS84 +step +proj=topocentric " \
           "+ellps=WGS84 +lon_0={} +lat_0={} +h_0={}"
    datum_enu = Transformer.from_pipeline(topo.format(lon0, lat0, h0))
    centre = np.array([row["t_x"], row["t_y"], row["t_z"]])
    lon, lat, h = datum_enu.transform(*centre, direction="INVERSE")
    assert abs(geopose["position"]["lat"] - lat) < 1e-9
    assert abs(geopose["position"]["lon"] - lon) < 1e-9
    assert abs(geopose["position"]["h"] - h) < 1e-4
    q = geopose["quaternion"]
    from scipy.spatial.transform import Rotation

    R_geopose = Rotation.from_quat([q["x"], q["y"], q["z"], q["w"]]).as_matrix()
    R_map = Rotation.from_quat([row["q_x"], row["q_y"], row["q_z"], row["q_w"]]).as_matrix()
    local_enu = Transformer.from_pipeline(topo.format(lon, lat, h))
    for axis in range(3):  # each camera axis, as a 1 m step, in the camera's tangent plane
        tip_ecef = datum_enu.transform(*(centre + R_map[:, axis]), direction="INVERSE")
        tip = np.array(local_enu.transform(*tip_ecef)) - np.array(local_enu.transform(
            lon, lat, h))
        assert np.allclose(tip / np.linalg.norm(tip), R_geopose[:, axis], atol=1e-6), axis
    only = client.localize(queries[8][0], session=session, timestamp_ns=queries[8][1],
                           odometry=queries[8][2], format="geopose")
    assert set(only) == {"position", "quaternion"}


def _png(width: int, height: int) -> bytes:
    return cv2.imencode(".png", np.full((height, width, 3), 128, np.uint8))[1].tobytes()


def test_every_bad_input_is_a_4xx_naming_the_field_and_the_server_goes_on(scene, server):
    _, queries = scene
    image, stamp, odometry = queries[0]
    client = server.client
    session = client.open_session()
    cases = [  # (what is sent, expected status, expected field)
        ({"body": b"not an image at all"}, 415, "image"),
        ({"body": image[: len(image) // 3]}, 415, "image"),  # a cut JPEG
        ({"body": _png(400, 400)}, 413, "image"),  # above --max-pixels 100000
        ({"body": b""}, 422, "image"),
        ({"body": image, "content_type": "text/plain"}, 415, "image"),
        ({"params": {"odometry": "1,2,3"}}, 422, "odometry"),
        ({"params": {"odometry": "1,2,3,0,0,0,0"}}, 422, "odometry"),
        ({"params": {"odometry": ",".join(["2"] * 16)}}, 422, "odometry"),
        ({"params": {"camera": "{not json"}}, 422, "camera"),
        ({"params": {"camera": json.dumps({"model": "PINHOLE", "width": 10})}}, 422,
         "camera"),
        ({"params": {"prior": "91,0,10"}}, 422, "prior"),
        ({"params": {"timestamp_ns": "soon"}}, 422, "timestamp_ns"),
        ({"params": {"colour": "red"}}, 422, "colour"),
        ({"params": {"format": "xml"}}, 422, "format"),
    ]
    for sent, status, field in cases:
        params = {"timestamp_ns": stamp, **sent.get("params", {})}
        with pytest.raises(ServeError) as refused:
            client.request("POST", f"/sessions/{session}/localize", sent.get("body", image),
                           sent.get("content_type", "image/jpeg"), params)
        assert (refused.value.status, refused.value.body["field"]) == (status, field), sent
        assert "Traceback" not in refused.value.body["error"]
    with pytest.raises(ServeError) as unknown:
        client.localize(image, session="no-such-session", timestamp_ns=stamp)
    assert unknown.value.status == 404
    with pytest.raises(ServeError) as untimed:
        client.localize(image, session=session)
    assert (untimed.value.status, untimed.value.body["field"]) == (422, "timestamp_ns")
    client.localize(image, session=session, timestamp_ns=stamp, odometry=odometry)
    with pytest.raises(ServeError) as backwards:
        client.localize(image, session=session, timestamp_ns=stamp - 1, odometry=odometry)
    assert (backwards.value.status, backwards.value.body["field"]) == (409, "timestamp_ns")
    for token in (None, "wrong"):
        with pytest.raises(ServeError) as denied:
            Client(client.base_url, token).localize(image)
        assert denied.value.status == 401
    assert Client(client.base_url).request("GET", "/health")[1]["ok"]  # no token needed
    # and the server still answers, with multipart too
    boundary = "sfmapboundary"
    body = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"timestamp_ns\"\r\n\r\n"
            f"{stamp}\r\n--{boundary}\r\nContent-Disposition: form-data; name=\"image\"; "
            f"filename=\"q.jpg\"\r\nContent-Type: image/jpeg\r\n\r\n").encode() + image + \
        f"\r\n--{boundary}--\r\n".encode()
    status, answer = client.request("POST", "/localize", body,
                                    f"multipart/form-data; boundary={boundary}")
    assert status == 200 and answer["result"]["status"] in ("ok", "too_few_matches")
    metrics = client.request("GET", "/metrics")[1]
    assert 'sfmap_requests_total{code="415",route="/sessions/{session_id}/localize"}' in metrics
    assert "sfmap_request_seconds_bucket" in metrics
    schema = client.request("GET", "/openapi.json")[1]
    assert {"/sessions", "/sessions/{session_id}/localize", "/localize"} <= set(schema["paths"])
    info = client.request("GET", "/map")[1]
    assert info["frames"] > 0 and info["datum"]["kind"] == "geodetic"


def test_a_killed_worker_is_restarted_and_its_sessions_end(scene, server):
    _, queries = scene
    image, stamp, odometry = queries[0]
    client = server.client
    held: dict[int, list[str]] = {0: [], 1: []}
    while not (held[0] and held[1]):  # sessions on both workers
        session, worker = client.open_session_on()
        held[worker].append(session)
    for session in held[0] + held[1]:
        client.localize(image, session=session, timestamp_ns=stamp, odometry=odometry)
    pids = client.request("GET", "/health")[1]["worker_pids"]
    assert sorted(pids) == server.workers()
    os.kill(pids[0], signal.SIGKILL)
    deadline = time.monotonic() + 60
    health = client.request("GET", "/health")[1]
    while not health["ok"] or pids[0] in health["worker_pids"]:
        assert time.monotonic() < deadline, health
        time.sleep(0.2)
        health = client.request("GET", "/health")[1]
    assert len(server.workers()) == 2 and pids[0] not in server.workers()
    for worker, expected in ((0, 404), (1, 200)):  # the killed worker's sessions ended
        for session in held[worker]:
            try:
                client.localize(image, session=session, timestamp_ns=stamp + 1,
                                odometry=odometry)
                status = 200
            except ServeError as exc:
                status = exc.status
            assert status == expected, (worker, session)
    fresh = client.open_session()
    assert client.localize(image, session=fresh, timestamp_ns=stamp)["result"]["status"]
    assert 'sfmap_worker_restarts 1.0' in client.request("GET", "/metrics")[1]


def test_queue_limit_expiry_and_graceful_shutdown(scene):
    map_path, queries = scene
    image, stamp, _ = queries[0]
    busy = Server(map_path, "--workers", "1", "--max-queue", "1", "--idle", "1")
    try:
        client = busy.client
        session = client.open_session()
        answers: list[object] = []

        def send() -> None:
            try:
                answers.append(client.localize(image)["result"]["status"])
            except ServeError as exc:
                answers.append((exc.status, exc.headers.get("Retry-After")))

        threads = [threading.Thread(target=send) for _ in range(6)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(60)
        assert (503, "1") in answers and any(isinstance(a, str) for a in answers)
        # idle longer than --idle 1 and the expiry sweep (every quarter of it): it expires
        time.sleep(3)
        with pytest.raises(ServeError) as expired:
            client.localize(image, session=session, timestamp_ns=stamp)
        assert expired.value.status == 404
        # SIGTERM with a request in flight (a 4x larger image: ~1 s of SIFT): it is
        # answered, then the server exits 0
        decoded = cv2.imdecode(np.frombuffer(image, np.uint8), cv2.IMREAD_COLOR)
        large = cv2.imencode(".jpg", cv2.resize(decoded, (1024, 768)))[1].tobytes()
        answers.clear()
        slow = threading.Thread(target=lambda: answers.append(
            client.localize(large)["result"]["status"]))
        slow.start()
        deadline = time.monotonic() + 30
        while "sfmap_queue 1.0" not in client.request("GET", "/metrics")[1]:
            assert time.monotonic() < deadline, "the request never reached the server"
            time.sleep(0.005)
        busy.process.send_signal(signal.SIGTERM)
    finally:
        code, err = busy.stop()
    slow.join(60)
    assert answers and isinstance(answers[0], str), answers
    assert code == 0 and "Traceback" not in err, err


def test_the_node_and_curl_clients_in_examples_work(scene, server):
    """The examples a non-Python developer starts from, run against the real server."""
    map_path, _ = scene
    folder = map_path.parent / "scene" / "session-b" / "images"
    url = server.client.base_url
    if shutil.which("node"):
        node = subprocess.run(["node", str(REPO / "examples" / "serve_client.mjs"), url,
                               str(folder), TOKEN], capture_output=True, text=True,
                              timeout=120, check=False)
        assert node.returncode == 0, node.stderr
        lines = node.stdout.splitlines()
        assert len(lines) == len(list(folder.iterdir()))
        assert sum(" ok " in f"{line} " for line in lines) >= 1
    if shutil.which("curl"):
        images = sorted(folder.iterdir())[:2]
        curl = subprocess.run(["bash", str(REPO / "examples" / "serve_curl.sh"),
                               *map(str, images)], capture_output=True, text=True,
                              timeout=120, check=False,
                              env={**os.environ, "SFMAP_SERVER": url, "SFMAP_TOKEN": TOKEN})
        assert curl.returncode == 0, curl.stderr
        assert curl.stdout.strip().endswith("204") and '"datum"' in curl.stdout


def test_a_tile_set_is_served_like_its_map(scene, tmp_path):
    """sfmap serve TILESET: each session's window of tiles follows its own position."""
    from sfmap_tools.tiles.write import tile_maps

    map_path, queries = scene
    tileset = tmp_path / "tiles" / "t.sfmap-tiles.json"
    tile_maps([map_path], tileset, size_m=40, halo_m=25)
    tiled = Server(tileset, "--workers", "1")
    try:
        client = tiled.client
        assert client.request("GET", "/map")[1]["tiles"] >= 2
        session = client.open_session()
        statuses = [client.localize(image, session=session, timestamp_ns=stamp,
                                    odometry=odometry)["result"]["status"]
                    for image, stamp, odometry in queries[:10]]
        offline = [row["status"] for row in _offline(map_path, queries[:10])]
        assert statuses.count("ok") >= max(offline.count("ok") - 1, 3), (statuses, offline)
    finally:
        code, err = tiled.stop()
    assert code == 0, err


def test_a_sessions_requests_run_one_at_a_time_in_the_order_they_came(scene, server):
    """Five requests of one session sent 50 ms apart, while the first is still running:
    each waits for the one before, none is refused as out of order, answers in order."""
    _, queries = scene
    client = server.client
    session = client.open_session()
    done: dict[int, float] = {}
    answers: dict[int, str] = {}

    def send(k: int) -> None:
        image, stamp, odometry = queries[k]
        answers[k] = client.localize(image, session=session, timestamp_ns=stamp,
                                     odometry=odometry)["result"]["status"]
        done[k] = time.monotonic()

    threads = [threading.Thread(target=send, args=(k,)) for k in range(5)]
    for thread in threads:
        thread.start()
        time.sleep(0.05)
    for thread in threads:
        thread.join(60)
    assert sorted(answers) == list(range(5))  # every one answered, no 409
    assert [k for k, _ in sorted(done.items(), key=lambda kv: kv[1])] == list(range(5))


def test_a_map_it_cannot_serve_or_a_port_in_use_is_one_error_line(scene, tmp_path):
    from .conftest import write_test_map

    command = [sys.executable, "-c", "from sfmap_tools.cli.app import main; main()", "serve"]
    bare = write_test_map(tmp_path / "bare.sfmap.h5", descriptors=False)
    refused = subprocess.run([*command, str(bare), "--port", str(free_port())],
                             capture_output=True, text=True, timeout=120, check=False)
    assert refused.returncode == 1 and "Traceback" not in refused.stderr
    assert refused.stderr.count("error:") == 1 and "descriptor set" in refused.stderr
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        busy = subprocess.run([*command, str(scene[0]), "--port",
                               str(taken.getsockname()[1])],
                              capture_output=True, text=True, timeout=120, check=False)
    assert busy.returncode == 1 and "Traceback" not in busy.stderr
    assert "cannot listen there" in busy.stderr
