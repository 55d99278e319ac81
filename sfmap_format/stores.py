"""Tile sets on object stores (``s3://``, ``gs://``, ``az://``), read through fsspec.

fsspec is the common interface of the Python object-store clients (s3fs, gcsfs, adlfs); a
URL's scheme picks the client, which reads its credentials the way that cloud's tools do
(environment, config files, instance roles). Neither is a dependency of the format: the extras
``sfmap[s3]``, ``sfmap[gcs]`` and ``sfmap[azure]`` install them, and a URL whose client is
missing gets a :class:`~sfmap_format.errors.RemoteError` that names the extra. ``memory://``
(fsspec's in-process store) is accepted too, for tests and for apps that stage tiles in memory.

Only sizes and byte ranges are asked of a store, so a tile's download resumes and is bounded
exactly as over HTTP (:class:`~sfmap_format.remote.RemoteTiles` checks the digest). HTTP(S)
stays on the format's own client, whose deadlines hold against hostile servers.
"""

from __future__ import annotations

import posixpath
from typing import Any

from .errors import RemoteError

__all__ = ["STORE_SCHEMES", "ObjectStore", "is_store_url", "join_store_url"]

#: URL schemes read through fsspec, with the extra that installs each one's client.
STORE_SCHEMES = {"s3": "s3", "s3a": "s3", "gs": "gcs", "gcs": "gcs", "az": "azure",
                 "abfs": "azure", "abfss": "azure", "memory": ""}


def _scheme(url: str) -> str:
    head, sep, _ = url.partition("://")
    return head.lower() if sep else ""


def is_store_url(url: str) -> bool:
    return _scheme(url) in STORE_SCHEMES


def join_store_url(base: str, relative: str) -> str:
    """``relative`` (a checked tile path, spec TILE-2) beside the object ``base``."""
    scheme, _, path = base.partition("://")
    return f"{scheme}://{posixpath.join(posixpath.dirname(path), relative)}"


class ObjectStore:
    """The object at ``url``: its size and byte ranges, errors as
    :class:`~sfmap_format.errors.RemoteError`."""

    def __init__(self, url: str) -> None:
        self.url = url
        extra = STORE_SCHEMES.get(_scheme(url), "")
        hint = f"pip install 'sfmap[{extra}]'" if extra else "pip install fsspec"
        try:
            import fsspec
        except ImportError:
            raise RemoteError(f"{_scheme(url)}:// URLs need fsspec ({hint})", path=url) from None
        try:
            self._fs, self._path = fsspec.core.url_to_fs(url)
        except ImportError as exc:
            raise RemoteError(f"{_scheme(url)}:// needs its fsspec client ({hint}): {exc}",
                              path=url) from None
        except (ValueError, OSError) as exc:
            raise RemoteError(f"not a usable store URL ({exc})", path=url) from None

    def _call(self, what: str, method: Any, *args: Any, **kwargs: Any) -> Any:
        try:
            return method(*args, **kwargs)
        except FileNotFoundError:
            raise RemoteError("no such object in the store", path=self.url) from None
        except PermissionError as exc:
            raise RemoteError(f"the store refused access ({exc})", path=self.url) from None
        except (OSError, ValueError, RuntimeError, TimeoutError) as exc:
            raise RemoteError(f"cannot {what} ({type(exc).__name__}: {exc})",
                              path=self.url) from None

    def size(self) -> int:
        size = self._call("read the object's size", self._fs.size, self._path)
        if not isinstance(size, int) or size < 0:
            raise RemoteError("the store gave no size for the object", path=self.url)
        return size

    def read(self, start: int, end: int) -> bytes:
        """Bytes ``[start, end)`` of the object (fewer only at its end)."""
        data = self._call("read the object", self._fs.cat_file, self._path, start=start,
                          end=end)
        return bytes(data)
