"""A local HTTP file server with byte ranges, for the remote tile-set tests and benchmark.

``serve(folder)`` runs Python's ``http.server`` on 127.0.0.1 in a thread, answers
``Range: bytes=a-b`` with 206, and can be told to drop the connection after sending some bytes
of a body (``server.drop_after = N``), as a failing mobile link does. ``serve_hostile(mode)`` runs a
server that misbehaves on purpose (endless or trickling bodies, stalls, redirects elsewhere),
every misbehaviour bounded in time.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from http.server import BaseHTTPRequestHandler, SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

_RANGE = re.compile(r"bytes=(\d+)-(\d*)")


class RangeServer(ThreadingHTTPServer):
    daemon_threads = True
    drop_after: int | None = None   # bytes of a body sent before the connection is dropped
    bytes_sent = 0
    requests = 0


class _Handler(SimpleHTTPRequestHandler):
    server: RangeServer

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (the base's name)
        pass

    def do_GET(self) -> None:  # noqa: N802 (http.server's naming)
        self.server.requests += 1
        path = Path(self.translate_path(self.path))
        if not path.is_file():
            self.send_error(404)
            return
        data = path.read_bytes()
        start, end = 0, len(data) - 1
        match = _RANGE.fullmatch(self.headers.get("Range", ""))
        if match:
            start = int(match.group(1))
            end = min(int(match.group(2)) if match.group(2) else end, len(data) - 1)
            if start >= len(data):
                self.send_error(416)
                return
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{end}/{len(data)}")
        else:
            self.send_response(200)
        body = data[start:end + 1]
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Accept-Ranges", "bytes")
        self.end_headers()
        if self.server.drop_after is not None and len(body) > self.server.drop_after:
            body = body[:self.server.drop_after]
            self.wfile.write(body)
            self.server.bytes_sent += len(body)
            self.close_connection = True
            self.connection.shutdown(2)
            return
        self.wfile.write(body)
        self.server.bytes_sent += len(body)


@contextmanager
def _running(server: ThreadingHTTPServer) -> Iterator[str]:
    """Serve in a thread; the base URL; stopped and closed on exit."""
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)


@contextmanager
def serve(folder: Path) -> Iterator[tuple[RangeServer, str]]:
    """The server and the base URL of ``folder`` (``http://127.0.0.1:PORT/``)."""
    handler = lambda *args, **kw: _Handler(*args, directory=str(folder), **kw)  # noqa: E731
    server = RangeServer(("127.0.0.1", 0), handler)
    with _running(server) as base:
        yield server, base


#: How long a hostile handler keeps misbehaving at most (every loop is bounded).
HOSTILE_SECONDS = 20.0


class HostileServer(ThreadingHTTPServer):
    daemon_threads = True
    mode = "endless"
    #: For "redirect": where to send the client.
    location = ""
    #: For "wrong_digest" and the range modes: the body served.
    body = b""


class _HostileHandler(BaseHTTPRequestHandler):
    """Answers every GET the way ``server.mode`` says (see :func:`serve_hostile`)."""

    server: HostileServer
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (the base's name)
        pass

    def _drip(self, chunk: bytes, pause: float) -> None:
        """Send ``chunk`` again and again until the client goes or time is up."""
        stop = time.monotonic() + HOSTILE_SECONDS
        try:
            while time.monotonic() < stop:
                self.wfile.write(chunk)
                self.wfile.flush()
                time.sleep(pause)
        except OSError:
            pass
        self.close_connection = True

    def do_GET(self) -> None:  # noqa: N802 (http.server's naming)
        mode = self.server.mode
        if mode == "stall":
            time.sleep(HOSTILE_SECONDS)
            return
        if mode == "continue":
            self._drip(b"HTTP/1.1 100 Continue\r\n\r\n", 0.05)
            return
        if mode in ("redirect", "redirect_ftp"):
            self.send_response(302)
            self.send_header("Location", "ftp://127.0.0.1/x" if mode == "redirect_ftp"
                             else self.server.location)
            self.send_header("Content-Length", "0")
            self.end_headers()
            return
        if mode in ("wrong_digest", "ignore_range"):  # the whole body, whatever was asked
            self.send_response(200)
            self.send_header("Content-Length", str(len(self.server.body)))
            self.end_headers()
            self.wfile.write(self.server.body)
            return
        if mode == "short_length":  # promises more than it sends, then hangs up
            self.send_response(200)
            self.send_header("Content-Length", "1000000")
            self.end_headers()
            self.wfile.write(b"x" * 1000)
            self.close_connection = True
            return
        if mode == "range_endless":  # 206 for any range, an endless body
            self.send_response(206)
            self.send_header("Content-Range", f"bytes 0-{10**12}/{10**12 + 1}")
            self.end_headers()
            self._drip(b"x" * 65536, 0.0)
            return
        self.send_response(200)  # "endless" and "trickle": no length, a body that never ends
        self.end_headers()
        self._drip(b"x" * 65536 if mode == "endless" else b"x", 0.0 if mode == "endless"
                   else 1.0)


@contextmanager
def serve_hostile(mode: str, **settings: Any) -> Iterator[tuple[HostileServer, str]]:
    """A misbehaving server on 127.0.0.1 and its base URL. Modes: ``endless`` (200 without a
    length, never ends), ``trickle`` (a byte a second), ``stall`` (never answers),
    ``continue`` (``100 Continue`` forever), ``redirect`` (to ``location``), ``redirect_ftp``,
    ``wrong_digest`` and ``ignore_range`` (serve ``body`` whole, whatever range was asked),
    ``short_length`` (promises 1 MB, sends 1 kB), ``range_endless`` (206 with an endless
    body)."""
    server = HostileServer(("127.0.0.1", 0), _HostileHandler)
    server.mode = mode
    for name, value in settings.items():
        setattr(server, name, value)
    with _running(server) as base:
        yield server, base
