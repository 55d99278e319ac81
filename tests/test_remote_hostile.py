"""Remote tile sets against a hostile server on 127.0.0.1: every fetch ends within its
deadline with a clear error, never leaves a cache entry, and follows no redirect to another
scheme (issue 25). The deadlines are shortened here; the defaults are in sfmap_format.remote.
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

import pytest

from sfmap_format import remote
from sfmap_format.errors import IntegrityError
from sfmap_format.remote import RemoteError, RemoteTiles, fetch_bytes
from sfmap_format.tiles import TileSet

from .http_helpers import serve, serve_hostile

DEADLINE_S = 2.0
#: What a fetch may take beyond its deadline (thread wake-up, the socket shutting down).
SLACK_S = 3.0
MODES = ["endless", "trickle", "stall", "continue", "short_length", "range_endless"]


@pytest.fixture(autouse=True)
def short_deadlines(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(remote, "TIMEOUT_S", 1.0)
    monkeypatch.setattr(remote, "MANIFEST_DEADLINE_S", DEADLINE_S)


def _tiles(base: str, cache: Path) -> RemoteTiles:
    return RemoteTiles(base + "set.sfmap-tiles.json", cache, chunk_bytes=1 << 16,
                       deadline_s=DEADLINE_S, max_tile_bytes=1 << 22)


@pytest.mark.parametrize("mode", MODES)
def test_a_misbehaving_server_ends_in_a_clear_error_within_the_deadline(mode, tmp_path):
    with serve_hostile(mode) as (_, base):
        started = time.monotonic()
        with pytest.raises(RemoteError):
            fetch_bytes(base + "set.sfmap-tiles.json", max_bytes=1 << 20)
        assert time.monotonic() - started < DEADLINE_S + SLACK_S
        started = time.monotonic()
        with pytest.raises(RemoteError):
            _tiles(base, tmp_path / "cache").local_path("a.sfmap.h5", "0" * 64)
        assert time.monotonic() - started < DEADLINE_S + SLACK_S
    assert not list((tmp_path / "cache").glob("*.sfmap.*"))  # no cache entry


def test_an_endless_body_is_cut_at_the_size_limit_before_the_deadline(tmp_path):
    with serve_hostile("endless") as (_, base):
        with pytest.raises(RemoteError, match="larger than 4096 bytes"):
            fetch_bytes(base + "m.json", max_bytes=4096)


def test_redirects_go_to_http_only_and_another_ports_endless_body_is_bounded(tmp_path):
    with serve_hostile("redirect_ftp") as (_, base):
        with pytest.raises(RemoteError, match="refused redirect to ftp://"):
            TileSet.read(base + "set.sfmap-tiles.json")
    with serve_hostile("endless") as (_, elsewhere), \
            serve_hostile("redirect", location=elsewhere + "body") as (_, base):
        started = time.monotonic()
        with pytest.raises(RemoteError):
            _tiles(base, tmp_path / "cache").local_path("a.sfmap.h5", "0" * 64)
        assert time.monotonic() - started < DEADLINE_S + SLACK_S


def test_a_digest_that_never_matches_is_refused_and_nothing_is_cached(tmp_path):
    with serve_hostile("wrong_digest", body=b"not the tile" * 100) as (_, base):
        with pytest.raises(IntegrityError, match="SHA-256"):
            _tiles(base, tmp_path / "cache").local_path("a.sfmap.h5", "1" * 64)
    assert list((tmp_path / "cache").iterdir()) == []


def test_a_full_length_corrupt_partial_download_is_discarded_and_fetched_again(tmp_path):
    """A ``.part`` as long as the tile but damaged: the server has nothing past its end
    (416), so it used to stay forever; it is now discarded and the tile downloaded whole."""
    www = tmp_path / "www"
    www.mkdir()
    data = bytes(range(256)) * 300
    (www / "a.sfmap.h5").write_bytes(data)
    digest = hashlib.sha256(data).hexdigest()
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / f"{digest}.part").write_bytes(b"\0" * len(data))
    with serve(www) as (_, base):
        path = _tiles(base, cache).local_path("a.sfmap.h5", digest)
    assert path.read_bytes() == data
    assert not list(cache.glob("*.part"))


def test_a_server_that_ignores_ranges_still_gives_the_verified_tile(tmp_path):
    body = bytes(range(256)) * 1000  # longer than one ranged request
    digest = hashlib.sha256(body).hexdigest()
    with serve_hostile("ignore_range", body=body) as (_, base):
        path = _tiles(base, tmp_path / "cache").local_path("a.sfmap.h5", digest)
    assert path.read_bytes() == body


def test_a_manifest_too_large_and_a_digest_that_names_a_path_are_refused(tmp_path):
    """A manifest of 10^6 tiles is over 64 MiB; the cache entry is named by the digest, so
    a digest that is not 64 hex digits (``../../x``) is refused before any path is made."""
    with serve_hostile("endless") as (_, base):
        with pytest.raises(RemoteError, match="larger than"):
            fetch_bytes(base + "huge.sfmap-tiles.json")
    for digest in ("../../outside", "/etc/passwd", "A" * 64, "0" * 63):
        with pytest.raises(RemoteError, match="not a SHA-256"):
            _tiles("http://127.0.0.1:9/", tmp_path / "cache").local_path("a.sfmap.h5", digest)
    assert not (tmp_path / "cache").exists()
