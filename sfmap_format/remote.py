"""Tile sets served over HTTP(S) or kept on object stores: the manifest fetched, tiles
downloaded into a local cache.

A remote tile set is a manifest URL (``https://host/city.sfmap-tiles.json``) whose tile paths
resolve against it (spec TILE-10). A tile is fetched whole, in ranged chunks
(``Range: bytes=a-b``), into ``<cache>/<sha256>.part``; only once every byte is there and the
SHA-256 equals the manifest's is it renamed to ``<cache>/<sha256><suffix>``, the cache entry.
So a dropped connection or a wrong file never leaves a cache entry: the next fetch resumes
the partial download from where it stopped, and a digest mismatch discards it. Entries are
named by content, so a changed tile set never reads a stale tile, and tiles shared by two
versions of a set are downloaded once. HTTP(S) goes through the standard library's client;
``s3://``, ``gs://``, ``az://`` (and fsspec's ``memory://``) through fsspec
(:mod:`sfmap_format.stores`), in the same ranged, resumable, digest-checked way.

The server is untrusted: every fetch has an overall deadline (a watchdog shuts its sockets,
so a stalled server, a trickle of a byte a second or an endless run of ``100 Continue``
cannot hold it), bodies are read up to what was asked for and a size limit, redirects go
to ``http(s)`` only and never from ``https`` to ``http``, and a partial download that cannot be
completed (a full-length ``.part`` that does not match its digest) is discarded.
"""

from __future__ import annotations

import http.client
import os
import re
import socket
import ssl
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from http.client import HTTPException
from pathlib import Path
from typing import Any

from ._layout import file_sha256
from .errors import IntegrityError, RemoteError
from .stores import ObjectStore, is_store_url, join_store_url

__all__ = ["HTTPStatusError", "RemoteError", "RemoteTiles", "default_cache_dir", "fetch_bytes",
           "is_url"]

#: Bytes asked for per request while downloading a tile.
CHUNK_BYTES = 1 << 20
#: The largest manifest read from a URL.
MAX_MANIFEST_BYTES = 64 << 20
#: The largest tile downloaded (a tile is a map file of a few thousand frames: megabytes).
MAX_TILE_BYTES = 4 << 30
#: Seconds one socket operation (connect, a read) may wait.
TIMEOUT_S = 30.0
#: Seconds a manifest fetch, and one tile's download, may take in all.
MANIFEST_DEADLINE_S = 120.0
TILE_DEADLINE_S = 1800.0
#: Redirects followed per request.
MAX_REDIRECTS = 5
_RANGE = re.compile(r"bytes (\d+)-(\d+)/(\d+|\*)")


class HTTPStatusError(RemoteError):
    """The server answered with an HTTP error status (``status``)."""

    def __init__(self, status: int, reason: str, url: str) -> None:
        super().__init__(f"HTTP {status} {reason}", path=url)
        self.status = status


def is_url(text: str | os.PathLike[str]) -> bool:
    """Whether ``text`` names a remote manifest or tile: ``http(s)://`` or an object store
    (:mod:`sfmap_format.stores`)."""
    return _is_http(str(text)) or is_store_url(str(text))


def _is_http(url: str) -> bool:
    return url.lower().startswith(("http://", "https://"))


def default_cache_dir() -> Path:
    """``$SFMAP_CACHE``, else ``$XDG_CACHE_HOME/sfmap/tiles``, else ``~/.cache/sfmap/tiles``."""
    if os.environ.get("SFMAP_CACHE"):
        return Path(os.environ["SFMAP_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "sfmap" / "tiles"


class _Deadline:
    """An overall time limit for one fetch: when it passes, every socket the fetch opened is
    shut down, which ends any read blocked on it (a socket timeout alone cannot stop a server
    that sends a byte just often enough)."""

    def __init__(self, seconds: float, url: str) -> None:
        self.seconds = seconds
        self.url = url
        self.expires = time.monotonic() + seconds
        self.expired = False
        self._sockets: list[socket.socket] = []
        self._lock = threading.Lock()
        self._timer = threading.Timer(seconds, self._expire)
        self._timer.daemon = True
        self._timer.start()

    def track(self, sock: socket.socket) -> None:
        with self._lock:
            self._sockets.append(sock)
            if self.expired:
                _shut(sock)

    def _expire(self) -> None:
        with self._lock:
            self.expired = True
            for sock in self._sockets:
                _shut(sock)

    def timeout(self) -> float:
        """The socket timeout for the next operation: the usual one, or what is left."""
        left = self.expires - time.monotonic()
        if left <= 0 or self.expired:
            raise self.error()
        return min(TIMEOUT_S, left)

    def error(self) -> RemoteError:
        return RemoteError(f"the server did not answer in full within {self.seconds:g} s",
                           path=self.url)

    def cancel(self) -> None:
        self._timer.cancel()


def _shut(sock: socket.socket) -> None:
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass  # already closed


class _Tracked:
    """Connection mixin: hands each socket it opens to the fetch's deadline."""

    deadline: _Deadline

    def connect(self) -> None:
        super().connect()  # type: ignore[misc]
        self.deadline.track(self.sock)  # type: ignore[attr-defined]


class _HTTP(_Tracked, http.client.HTTPConnection):
    pass


class _HTTPS(_Tracked, http.client.HTTPSConnection):
    pass


class _Handlers(urllib.request.HTTPHandler, urllib.request.HTTPSHandler,
                urllib.request.HTTPRedirectHandler):
    """http(s) opening through tracked connections, and redirects to http(s) only, never
    from https down to http, at most :data:`MAX_REDIRECTS` of them."""

    max_redirections = MAX_REDIRECTS

    def __init__(self, deadline: _Deadline) -> None:
        urllib.request.HTTPHandler.__init__(self)
        urllib.request.HTTPSHandler.__init__(self)
        self.deadline = deadline
        self.tls_context: ssl.SSLContext | None = None  # None: http.client's default (verified)

    def _connection(self, base: type) -> Any:
        deadline = self.deadline

        def make(*args: Any, **kwargs: Any) -> Any:
            connection = base(*args, **kwargs)
            connection.deadline = deadline
            return connection
        return make

    def http_open(self, req: urllib.request.Request) -> Any:
        return self.do_open(self._connection(_HTTP), req)

    def https_open(self, req: urllib.request.Request) -> Any:
        return self.do_open(self._connection(_HTTPS), req, context=self.tls_context)

    def redirect_request(self, req: urllib.request.Request, fp: Any, code: int, msg: str,
                         headers: Any, newurl: str) -> urllib.request.Request | None:
        old, new = urllib.parse.urlsplit(req.full_url), urllib.parse.urlsplit(newurl)
        if new.scheme not in ("http", "https") or (old.scheme == "https"
                                                   and new.scheme == "http"):
            raise RemoteError(f"refused redirect to {new.scheme or 'a relative'}:// URL "
                              f"(only http(s), never from https to http)", path=req.full_url)
        return super().redirect_request(req, fp, code, msg, headers, newurl)


@contextmanager
def _fetching(url: str, seconds: float) -> Iterator[_Deadline]:
    """A deadline for one fetch of ``url``; its expiry turns any error into a timeout."""
    deadline = _Deadline(seconds, url)
    try:
        yield deadline
    except (OSError, HTTPException) as exc:
        if deadline.expired and not isinstance(exc, IntegrityError):
            raise deadline.error() from None
        raise
    finally:
        deadline.cancel()


def _open(url: str, deadline: _Deadline, start: int | None = None,
          end: int | None = None) -> Any:
    if not _is_http(url):  # never file:// or other schemes urllib would follow
        raise RemoteError("not an http(s) URL", path=url)
    request = urllib.request.Request(url, headers={"User-Agent": "sfmap"})
    if start is not None:
        request.add_header("Range", f"bytes={start}-{'' if end is None else end}")
    opener = urllib.request.build_opener(_Handlers(deadline))
    try:
        return opener.open(request, timeout=deadline.timeout())
    except urllib.error.HTTPError as exc:
        raise HTTPStatusError(exc.code, str(exc.reason), url) from None
    except RemoteError:
        raise
    except (urllib.error.URLError, OSError, HTTPException, ValueError) as exc:
        if deadline.expired:
            raise deadline.error() from None
        reason = getattr(exc, "reason", exc)
        raise RemoteError(f"cannot connect: {reason}", path=url) from None


def _read(response: Any, limit: int, deadline: _Deadline, url: str, sink: Any = None
          ) -> tuple[bytes, int]:
    """Read a body up to ``limit`` bytes (one more is read to tell a longer body): into
    ``sink`` when given (the bytes returned are then empty), with the deadline checked
    between blocks. Returns the bytes and how many were read."""
    parts: list[bytes] = []
    got = 0
    while got <= limit:
        try:
            block = response.read(min(1 << 16, limit + 1 - got))
        except (OSError, HTTPException) as exc:
            if deadline.expired:
                raise deadline.error() from None
            raise RemoteError(f"connection lost after {got} bytes ({exc}); fetch again to "
                              "resume", path=url) from None
        if not block:
            break
        if deadline.expired:
            raise deadline.error()
        got += len(block)
        if sink is None:
            parts.append(block)
        else:
            sink(block)
    if deadline.expired:
        raise deadline.error()
    return b"".join(parts), got


def fetch_bytes(url: str, max_bytes: int = MAX_MANIFEST_BYTES,
                deadline_s: float | None = None) -> bytes:
    """The body of ``url`` (a manifest), refused above ``max_bytes`` or when it does not
    arrive within ``deadline_s`` (default :data:`MANIFEST_DEADLINE_S`; object stores keep their
    client's own timeouts)."""
    if is_store_url(url):
        store = ObjectStore(url)
        size = store.size()
        if size > max_bytes:
            raise RemoteError(f"larger than {max_bytes} bytes; not a tile-set manifest",
                              path=url)
        data = store.read(0, size)
        if len(data) != size:
            raise RemoteError(f"the store returned {len(data)} of {size} bytes", path=url)
        return data
    with _fetching(url, deadline_s or MANIFEST_DEADLINE_S) as deadline:
        with _open(url, deadline) as response:
            data, _ = _read(response, max_bytes, deadline, url)
            length = response.headers.get("Content-Length")
    if len(data) > max_bytes:
        raise RemoteError(f"larger than {max_bytes} bytes; not a tile-set manifest", path=url)
    if length is not None and length.isdigit() and int(length) != len(data):
        raise RemoteError(f"connection lost after {len(data)} of {length} bytes", path=url)
    return data


@dataclass
class RemoteTiles:
    """Downloads the tiles of the manifest at ``manifest_url`` into ``cache_dir``."""

    manifest_url: str
    cache_dir: Path = field(default_factory=default_cache_dir)
    chunk_bytes: int = CHUNK_BYTES
    #: Seconds one tile's download may take in all, and its largest size.
    deadline_s: float = TILE_DEADLINE_S
    max_tile_bytes: int = MAX_TILE_BYTES
    #: Bytes received from the server by this object (the benchmark's cold / warm figure).
    bytes_downloaded: int = 0

    def url(self, relative: str) -> str:
        """A tile path (relative, spec TILE-2) as a URL beside the manifest."""
        if is_store_url(self.manifest_url):
            return join_store_url(self.manifest_url, relative)
        return urllib.parse.urljoin(self.manifest_url, urllib.parse.quote(relative))

    def local_path(self, relative: str, sha256: str) -> Path:
        """The cached, verified copy of a tile, downloaded (or resumed) when missing."""
        if not re.fullmatch(r"[0-9a-f]{64}", sha256):
            raise RemoteError(f"tile digest {sha256[:80]!r} is not a SHA-256",
                              path=self.url(relative))
        suffix = ".sfmap.zip" if relative.lower().endswith(".zip") else ".sfmap.h5"
        final = self.cache_dir / f"{sha256}{suffix}"
        if final.is_file():
            return final
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        partial = self.cache_dir / f"{sha256}.part"
        url = self.url(relative)
        if not (partial.is_file() and file_sha256(partial) == sha256):
            if is_store_url(url):
                if self._fill_from_store(url, partial) and file_sha256(partial) != sha256:
                    partial.unlink()  # resumed onto bytes of another object: start afresh
                    self._fill_from_store(url, partial)
            else:
                with _fetching(url, self.deadline_s) as deadline:
                    self._download(url, partial, deadline)
            if file_sha256(partial) != sha256:
                partial.unlink(missing_ok=True)
                raise IntegrityError("downloaded tile does not match the manifest's SHA-256 "
                                     "(the server holds another file; re-publish the tile "
                                     "set)", requirement="TILE-3", path=url)
        os.replace(partial, final)
        return final

    def _download(self, url: str, partial: Path, deadline: _Deadline) -> None:
        """Fill ``partial`` with the whole body of ``url``, resuming what it already holds;
        a partial the server cannot complete (asked past its end) is started afresh once."""
        if partial.exists() and not partial.is_file():
            raise RemoteError(f"{partial} is not a regular file", path=url)
        try:
            self._fill(url, partial, deadline)
        except _PastTheEnd:
            partial.unlink(missing_ok=True)  # longer than the tile, or its end is damaged
            self._fill(url, partial, deadline)

    def _fill_from_store(self, url: str, partial: Path) -> bool:
        """Fill ``partial`` with the object at ``url`` in ranged reads, resuming what it
        holds (started afresh when it is longer than the object); whether it resumed."""
        if partial.exists() and not partial.is_file():
            raise RemoteError(f"{partial} is not a regular file", path=url)
        store = ObjectStore(url)
        total = store.size()
        if total > self.max_tile_bytes:
            raise RemoteError(f"the tile is {total} bytes, above the limit of "
                              f"{self.max_tile_bytes}", path=url)
        done = partial.stat().st_size if partial.exists() else 0
        if done > total:
            partial.unlink()
            done = 0
        resumed = done > 0
        with open(partial, "ab") as out:
            while done < total:
                end = min(done + self.chunk_bytes, total)
                block = store.read(done, end)
                if not block or len(block) > end - done:
                    raise RemoteError(f"the store answered {len(block)} bytes for the "
                                      f"{end - done} asked at byte {done}", path=url)
                out.write(block)
                out.flush()
                done += len(block)
                self.bytes_downloaded += len(block)
        return resumed

    def _fill(self, url: str, partial: Path, deadline: _Deadline) -> None:
        done = partial.stat().st_size if partial.exists() else 0
        total: int | None = None
        with open(partial, "ab") as out:
            while total is None or done < total:
                try:
                    response = _open(url, deadline, done, done + self.chunk_bytes - 1)
                except HTTPStatusError as exc:
                    if done and exc.status == 416:  # Range Not Satisfiable
                        raise _PastTheEnd from None
                    raise
                with response:
                    status = response.status
                    asked = self.chunk_bytes
                    if status == 200:  # no range support: the whole body, from the start
                        out.seek(0)
                        out.truncate()
                        done = 0
                        total = _int(response.headers.get("Content-Length"))
                        asked = self.max_tile_bytes if total is None else total
                    elif status == 206:
                        match = _RANGE.fullmatch(response.headers.get("Content-Range", ""))
                        if not match or int(match.group(1)) != done:
                            raise RemoteError("the server answered another byte range than "
                                              "asked", path=url)
                        total = None if match.group(3) == "*" else int(match.group(3))
                        asked = min(asked, int(match.group(2)) - done + 1)
                    else:
                        raise RemoteError(f"unexpected HTTP status {status}", path=url)
                    if total is not None and total > self.max_tile_bytes:
                        raise RemoteError(f"the tile is {total} bytes, above the limit of "
                                          f"{self.max_tile_bytes}", path=url)
                    expected = _int(response.headers.get("Content-Length"))
                    limit = asked if expected is None else min(expected, asked)
                    try:
                        _, got = _read(response, limit, deadline, url, out.write)
                    finally:
                        out.flush()
                    self.bytes_downloaded += got
                    if got > limit:
                        raise RemoteError(f"the server sent more than the {limit} bytes it "
                                          "was asked for", path=url)
                    if expected is not None and got != expected:
                        raise RemoteError(f"connection lost after {done + got} bytes (the "
                                          f"response promised {expected} more); fetch again "
                                          "to resume", path=url)
                    done += got
                    if done > self.max_tile_bytes:
                        raise RemoteError(f"the tile is larger than the limit of "
                                          f"{self.max_tile_bytes} bytes", path=url)
                    if status == 200:
                        return
                    if got == 0:
                        raise RemoteError("the server sent an empty range", path=url)
                if total is None:
                    raise RemoteError("the server gave no total size", path=url)


class _PastTheEnd(Exception):
    """The server has nothing past the partial download's end (HTTP 416)."""


def _int(text: str | None) -> int | None:
    return int(text) if text is not None and text.isdigit() else None
