"""A local HTTP file server with byte ranges, for the remote tile-set tests and benchmark.

``serve(folder)`` runs Python's ``http.server`` on 127.0.0.1 in a thread, answers
``Range: bytes=a-b`` with 206, and can be told to drop the connection after sending some bytes
of a body (``server.drop_after = N``), as a failing mobile link does.
"""

from __future__ import annotations

import re
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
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
def serve(folder: Path) -> Iterator[tuple[RangeServer, str]]:
    """The server and the base URL of ``folder`` (``http://127.0.0.1:PORT/``)."""
    handler = lambda *args, **kw: _Handler(*args, directory=str(folder), **kw)  # noqa: E731
    server = RangeServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield server, f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)
