"""A small Python client of ``sfmap serve`` (the standard library only).

    python examples/serve_client.py http://127.0.0.1:8750 frames/ --odometry vio.txt

opens a session, sends every image of the folder in name order (with its TUM odometry row
when given, matched by line order) and prints one line per answer. The tests drive the
server through :class:`Client`.
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any, Self

MEDIA = {".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".png": "image/png", ".webp": "image/webp"}


class ServeError(Exception):
    """An answer with a 4xx / 5xx status: ``status``, the ``field`` at fault, ``error``."""

    def __init__(self, status: int, body: dict[str, Any], headers: Any) -> None:
        super().__init__(f"{status}: {body.get('error')} (field {body.get('field')})")
        self.status, self.body, self.headers = status, body, headers


class Client:
    """Talks to one server; ``token`` is sent as a bearer token when given."""

    def __init__(self, base_url: str, token: str | None = None, timeout_s: float = 60.0
                 ) -> None:
        self.base_url, self.token, self.timeout_s = base_url.rstrip("/"), token, timeout_s

    def request(self, method: str, path: str, body: bytes | None = None,
                content_type: str | None = None, params: dict[str, Any] | None = None,
                accept: str | None = None) -> tuple[int, Any]:
        url = self.base_url + path
        if params:
            url += "?" + urllib.parse.urlencode({k: v for k, v in params.items()
                                                 if v is not None})
        headers = {}
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        if content_type:
            headers["Content-Type"] = content_type
        if accept:
            headers["Accept"] = accept
        request = urllib.request.Request(url, data=body, method=method, headers=headers)
        try:
            with urllib.request.urlopen(request, timeout=self.timeout_s) as response:
                raw = response.read()
                kind = response.headers.get("Content-Type", "")
                return response.status, json.loads(raw) if "json" in kind else raw.decode()
        except urllib.error.HTTPError as error:
            raw = error.read()
            try:
                answer = json.loads(raw)
            except ValueError:
                answer = {"error": raw.decode(errors="replace"), "field": None}
            raise ServeError(error.code, answer, error.headers) from None  # any-case .get

    def open_session(self) -> str:
        return str(self.open_session_on()[0])

    def open_session_on(self) -> tuple[str, int]:
        """A new session and the index of the server worker that holds it."""
        answer = self.request("POST", "/sessions")[1]
        return str(answer["session"]), int(answer["worker"])

    def close_session(self, session: str) -> None:
        self.request("DELETE", f"/sessions/{session}")

    def localize(self, image: bytes, media_type: str = "image/jpeg",
                 session: str | None = None, **fields: Any) -> Any:
        """One query; ``fields``: timestamp_ns or timestamp_s, odometry ("x,y,z,qx,qy,qz,qw"),
        camera (a dict), prior ("lat,lon,radius"), format ("geopose")."""
        if isinstance(fields.get("camera"), dict):
            fields["camera"] = json.dumps(fields["camera"])
        path = "/localize" if session is None else f"/sessions/{session}/localize"
        return self.request("POST", path, image, media_type, fields)[1]


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


class ServerProcess:
    """``sfmap serve MAP OPTIONS`` in a child process on 127.0.0.1 and a free port, ready
    (``/health`` ok) when the constructor returns; :meth:`stop` sends SIGTERM and returns
    the exit code and what it printed on stderr."""

    def __init__(self, map_path: str | Path, *options: str, token: str | None = None,
                 start_timeout_s: float = 120.0) -> None:
        self.port = free_port()
        command = [sys.executable, "-c", "from sfmap_tools.cli.app import main; main()",
                   "serve", str(map_path), "--port", str(self.port), *options]
        if token:
            command += ["--token", token]
        self.started = time.monotonic()
        self.process = subprocess.Popen(command, stdout=subprocess.PIPE,
                                        stderr=subprocess.PIPE, text=True)
        self.client = Client(f"http://127.0.0.1:{self.port}", token)
        deadline = self.started + start_timeout_s
        while True:
            if self.process.poll() is not None:
                raise RuntimeError(f"the server exited: {self.process.stderr.read()}")
            try:
                if self.client.request("GET", "/health")[1]["ok"]:
                    break
            except (OSError, ServeError):
                pass
            if time.monotonic() > deadline:
                self.process.kill()
                raise RuntimeError(f"the server did not start in {start_timeout_s:.0f} s")
            time.sleep(0.1)
        self.ready_s = time.monotonic() - self.started

    def stop(self) -> tuple[int, str]:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        try:
            _, err = self.process.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            self.process.kill()
            _, err = self.process.communicate()
        return self.process.returncode, err

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("server")
    parser.add_argument("images", type=Path)
    parser.add_argument("--odometry", type=Path, help="TUM rows: t x y z qx qy qz qw")
    parser.add_argument("--token")
    args = parser.parse_args()
    client = Client(args.server, args.token)
    images = sorted(p for p in args.images.iterdir() if p.suffix.lower() in MEDIA)
    rows = ([line.split() for line in args.odometry.read_text().splitlines()
             if line.strip() and not line.startswith("#")] if args.odometry else [])
    session = client.open_session()
    for k, path in enumerate(images):
        odometry = ",".join(rows[k][1:8]) if k < len(rows) else None
        stamp = float(rows[k][0]) if k < len(rows) else 0.1 * k
        answer = client.localize(path.read_bytes(), MEDIA[path.suffix.lower()], session,
                                 timestamp_s=stamp, odometry=odometry)
        result, pose = answer["result"], answer["geopose"]
        where = ("" if pose is None else
                 f" {pose['position']['lat']:.7f} {pose['position']['lon']:.7f}")
        print(f"{path.name} {result['status']}{where} {result.get('ms_total', '')} ms")
    client.close_session(session)


if __name__ == "__main__":
    main()
