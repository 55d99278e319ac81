"""Tile sets served over HTTP(S): the manifest fetched, tiles downloaded into a local cache.

A remote tile set is a manifest URL (``https://host/city.sfmap-tiles.json``) whose tile paths
resolve against it (spec TILE-10). A tile is fetched whole, in ranged chunks
(``Range: bytes=a-b``), into ``<cache>/<sha256>.part``; only once every byte is there and the
SHA-256 equals the manifest's is it renamed to ``<cache>/<sha256><suffix>``, the cache entry.
So a dropped connection or a wrong file never leaves a cache entry: the next fetch resumes
the partial download from where it stopped, and a digest mismatch discards it. Entries are
named by content, so a changed tile set never reads a stale tile, and tiles shared by two
versions of a set are downloaded once. Only the standard library's HTTP client is used.
"""

from __future__ import annotations

import hashlib
import os
import re
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass, field
from http.client import HTTPException
from pathlib import Path

from .errors import IntegrityError, SfmapError

__all__ = ["RemoteError", "RemoteTiles", "default_cache_dir", "fetch_bytes", "is_url"]

#: Bytes asked for per request while downloading a tile.
CHUNK_BYTES = 1 << 20
#: The largest manifest read from a URL.
MAX_MANIFEST_BYTES = 64 << 20
TIMEOUT_S = 30.0
_RANGE = re.compile(r"bytes (\d+)-(\d+)/(\d+|\*)")


class RemoteError(SfmapError, OSError):
    """A remote tile set or tile could not be read (network, server or size problem)."""


def is_url(text: str | os.PathLike[str]) -> bool:
    return str(text).lower().startswith(("http://", "https://"))


def default_cache_dir() -> Path:
    """``$SFMAP_CACHE``, else ``$XDG_CACHE_HOME/sfmap/tiles``, else ``~/.cache/sfmap/tiles``."""
    if os.environ.get("SFMAP_CACHE"):
        return Path(os.environ["SFMAP_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "sfmap" / "tiles"


def _open(url: str, start: int | None = None, end: int | None = None):  # type: ignore[no-untyped-def]
    if not is_url(url):  # never file:// or other schemes urllib would follow
        raise RemoteError("not an http(s) URL", path=url)
    request = urllib.request.Request(url, headers={"User-Agent": "sfmap"})
    if start is not None:
        request.add_header("Range", f"bytes={start}-{'' if end is None else end}")
    try:
        return urllib.request.urlopen(request, timeout=TIMEOUT_S)
    except urllib.error.HTTPError as exc:
        raise RemoteError(f"HTTP {exc.code} {exc.reason}", path=url) from None
    except (urllib.error.URLError, OSError, HTTPException) as exc:
        reason = getattr(exc, "reason", exc)
        raise RemoteError(f"cannot connect: {reason}", path=url) from None


def fetch_bytes(url: str, max_bytes: int = MAX_MANIFEST_BYTES) -> bytes:
    """The body of ``url`` (a manifest), refused above ``max_bytes``."""
    with _open(url) as response:
        try:
            data = response.read(max_bytes + 1)
        except (OSError, HTTPException) as exc:
            raise RemoteError(f"connection lost while reading: {exc}", path=url) from None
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
    #: Bytes received from the server by this object (the benchmark's cold / warm figure).
    bytes_downloaded: int = 0

    def url(self, relative: str) -> str:
        """A tile path (relative, spec TILE-2) as a URL beside the manifest."""
        return urllib.parse.urljoin(self.manifest_url, urllib.parse.quote(relative))

    def local_path(self, relative: str, sha256: str) -> Path:
        """The cached, verified copy of a tile, downloaded (or resumed) when missing."""
        if not re.fullmatch(r"[0-9a-f]{64}", sha256):
            raise RemoteError(f"tile digest {sha256!r} is not a SHA-256", path=self.url(relative))
        suffix = ".sfmap.zip" if relative.lower().endswith(".zip") else ".sfmap.h5"
        final = self.cache_dir / f"{sha256}{suffix}"
        if final.is_file():
            return final
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        partial = self.cache_dir / f"{sha256}.part"
        url = self.url(relative)
        self._download(url, partial)
        digest = hashlib.sha256()
        with open(partial, "rb") as handle:
            while chunk := handle.read(1 << 22):
                digest.update(chunk)
        if digest.hexdigest() != sha256:
            partial.unlink(missing_ok=True)
            raise IntegrityError("downloaded tile does not match the manifest's SHA-256 "
                                 "(the server holds another file; re-publish the tile set)",
                                 requirement="TILE-3", path=url)
        os.replace(partial, final)
        return final

    def _download(self, url: str, partial: Path) -> None:
        """Fill ``partial`` with the whole body of ``url``, resuming what it already holds."""
        done = partial.stat().st_size if partial.exists() else 0
        total: int | None = None
        with open(partial, "ab") as out:
            while total is None or done < total:
                with _open(url, done, done + self.chunk_bytes - 1) as response:
                    status = response.status
                    if status == 200:  # no range support: the whole body, from the start
                        out.seek(0)
                        out.truncate()
                        done = 0
                        total = _int(response.headers.get("Content-Length"))
                    elif status == 206:
                        match = _RANGE.fullmatch(response.headers.get("Content-Range", ""))
                        if not match or int(match.group(1)) != done:
                            raise RemoteError("the server answered another byte range than "
                                              "asked", path=url)
                        total = None if match.group(3) == "*" else int(match.group(3))
                    else:
                        raise RemoteError(f"unexpected HTTP status {status}", path=url)
                    expected = _int(response.headers.get("Content-Length"))
                    got = 0
                    try:
                        while block := response.read(1 << 16):
                            out.write(block)
                            got += len(block)
                            self.bytes_downloaded += len(block)
                    except (OSError, HTTPException) as exc:
                        out.flush()
                        raise RemoteError(f"connection lost after {done + got} bytes ({exc}); "
                                          "fetch again to resume", path=url) from None
                    out.flush()
                    if expected is not None and got != expected:
                        raise RemoteError(f"connection lost after {done + got} bytes (the "
                                          f"response promised {expected} more); fetch again to "
                                          "resume", path=url)
                    done += got
                    if status == 200:
                        return
                    if got == 0:
                        raise RemoteError("the server sent an empty range", path=url)
                if total is None:
                    raise RemoteError("the server gave no total size", path=url)


def _int(text: str | None) -> int | None:
    return int(text) if text is not None and text.isdigit() else None
