"""Tile sets on object stores (issue 28), through fsspec's in-process ``memory://`` store: the
manifest reads like the local one, tiles land in the verified cache byte for byte (a warm cache
reads nothing), a partial download resumes with only the missing bytes, a changed object is
refused by its digest, and a URL whose client is not installed names the extra to install."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from sfmap_format import open_map
from sfmap_format.errors import IntegrityError
from sfmap_format.remote import RemoteError, RemoteTiles, is_url
from sfmap_format.tiles import TileFiles, TileSet
from sfmap_tools.tiles.write import tile_maps

from .conftest import write_test_map

fsspec = pytest.importorskip("fsspec", reason="fsspec is in the dev extra")


@pytest.fixture
def published(tmp_path: Path) -> Iterator[tuple[Path, str]]:
    """A tile set written locally and copied to ``memory://<unique>/``; removed after."""
    manifest = tmp_path / "local" / "line.sfmap-tiles.json"
    tile_maps([write_test_map(tmp_path / "line.sfmap.h5", frames=24)], manifest, size_m=15,
              halo_m=3)
    store = fsspec.filesystem("memory")
    root = f"/sfmap-test-{uuid.uuid4().hex}"
    for path in manifest.parent.rglob("*"):
        if path.is_file():
            store.pipe_file(f"{root}/{path.relative_to(manifest.parent).as_posix()}",
                            path.read_bytes())
    yield manifest, f"memory://{root}/{manifest.name}"
    store.rm(root, recursive=True)


def test_a_tile_set_in_a_store_reads_like_its_local_copy(published, tmp_path):
    manifest, url = published
    assert is_url(url) and is_url("s3://bucket/set.sfmap-tiles.json")
    local, remote = TileSet.read(manifest), TileSet.read(url)
    assert remote.to_dict() == local.to_dict() and len(remote.tiles) >= 2
    files = TileFiles(url, cache_dir=tmp_path / "cache")
    for tile in remote.tiles:
        cached = files.path(tile)
        assert cached.read_bytes() == (manifest.parent / tile.path).read_bytes()
        with files.open(tile) as sfmap:
            assert len(sfmap) == tile.frame_count
    cold = files.remote.bytes_downloaded
    assert cold == sum((manifest.parent / t.path).stat().st_size for t in remote.tiles)
    warm = TileFiles(url, cache_dir=tmp_path / "cache")
    for tile in remote.tiles:
        warm.path(tile)
    assert warm.remote.bytes_downloaded == 0
    assert not any(p.suffix == ".part" for p in (tmp_path / "cache").iterdir())


def test_a_partial_download_resumes_and_a_changed_object_is_refused(published, tmp_path):
    manifest, url = published
    tile = TileSet.read(url).tiles[0]
    data = (manifest.parent / tile.path).read_bytes()
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / f"{tile.sha256}.part").write_bytes(data[:len(data) // 3])
    tiles = RemoteTiles(url, cache, chunk_bytes=4096)
    path = tiles.local_path(tile.path, tile.sha256)
    assert path.read_bytes() == data
    assert tiles.bytes_downloaded == len(data) - len(data) // 3
    store = fsspec.filesystem("memory")
    key = url.removeprefix("memory://").rsplit("/", 1)[0] + "/" + tile.path
    store.pipe_file(key, data[:-1] + bytes([data[-1] ^ 1]))
    other = tmp_path / "other"
    with pytest.raises(IntegrityError, match="SHA-256"):
        RemoteTiles(url, other).local_path(tile.path, tile.sha256)
    assert list(other.iterdir()) == []  # the mismatching download left nothing behind
    # a partial of the published bytes resumed onto the changed object: started afresh once
    stale = tmp_path / "stale"
    stale.mkdir()
    (stale / f"{tile.sha256}.part").write_bytes(data[:len(data) // 2])
    with pytest.raises(IntegrityError, match="SHA-256"):
        RemoteTiles(url, stale).local_path(tile.path, tile.sha256)
    assert list(stale.iterdir()) == []
    store.pipe_file(key, data)  # re-published: a corrupt full-length partial is replaced
    (stale / f"{tile.sha256}.part").write_bytes(b"x" * len(data))
    fresh = RemoteTiles(url, stale)
    assert fresh.local_path(tile.path, tile.sha256).read_bytes() == data
    assert fresh.bytes_downloaded == len(data)
    with open_map(path) as sfmap:  # the verified copy is still the published one
        assert np.isfinite(sfmap.frames.T_world_cam).all()


def test_a_missing_object_or_client_is_one_clear_error(published, tmp_path):
    _, url = published
    with pytest.raises(RemoteError, match="no such object"):
        TileSet.read(url.replace(".sfmap-tiles.json", "-gone.sfmap-tiles.json"))
    try:
        import s3fs  # noqa: F401
    except ImportError:
        with pytest.raises(RemoteError, match=r"pip install 'sfmap\[s3\]'"):
            TileSet.read("s3://bucket/city.sfmap-tiles.json")
