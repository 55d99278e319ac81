"""The stored spatial index (spec section INDEX, since 1.3).

Camera centres are sorted along a Hilbert curve over the map's horizontal extent and cut
into blocks of ``block_size`` consecutive entries; each block stores the bounding box of its
centres. A box query reads the block table (48 bytes per block), then only the entries of
the blocks that overlap the box: a 50 m query on a million-frame map touches a few thousand
entries instead of the whole frame table. Frames keep their file order; the index is a
permutation beside them.

Logical arrays::

    index/spatial/order    int64 (N,)      frame indices in curve order
    index/spatial/centres  float64 (N, 3)  t_world_cam of those frames, in the same order
    index/spatial/blocks   float64 (B, 6)  per block: x, y, z minima then x, y, z maxima
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ._json import Fields
from ._layout import INDEX_PAGE_ROWS, StorageReader, array_digest
from .errors import FormatError

__all__ = ["BLOCKS", "CENTRES", "DEFAULT_BLOCK_SIZE", "INDEX_ARRAYS", "ORDER",
           "SpatialIndex", "SpatialIndexInfo", "build_spatial_index", "hilbert_keys"]

ORDER = "index/spatial/order"
CENTRES = "index/spatial/centres"
BLOCKS = "index/spatial/blocks"
INDEX_ARRAYS = (ORDER, CENTRES, BLOCKS)
DEFAULT_BLOCK_SIZE = 256
#: Block sizes a map may declare (INDEX-1): small enough to prune, large enough to be cheap.
BLOCK_SIZE_RANGE = (8, 65536)
_CURVE_BITS = 16


@dataclass(frozen=True, kw_only=True)
class SpatialIndexInfo:
    """The manifest's ``spatial_index`` object."""

    block_size: int = DEFAULT_BLOCK_SIZE
    curve: str = "hilbert"

    def to_dict(self) -> dict[str, Any]:
        return {"block_size": self.block_size, "curve": self.curve}

    @classmethod
    def from_dict(cls, raw: Any, strict: bool = True) -> SpatialIndexInfo:
        f = Fields(raw, "manifest.spatial_index", "INDEX-1", strict)
        info = cls(block_size=f.int("block_size", minimum=BLOCK_SIZE_RANGE[0],
                                    maximum=BLOCK_SIZE_RANGE[1]),
                   curve=f.str("curve", choices=("hilbert", "morton", "none")))
        f.done()
        return info

    def block_count(self, frames: int) -> int:
        return math.ceil(frames / self.block_size)


def hilbert_keys(xy: NDArray[np.float64], bits: int = _CURVE_BITS) -> NDArray[np.int64]:
    """Position of each point along a Hilbert curve over the points' bounding square,
    quantised to ``2**bits`` cells a side (ties keep their order when sorted stably)."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    if len(xy) == 0:
        return np.zeros(0, np.int64)
    low = xy.min(axis=0)
    span = float(np.max(xy.max(axis=0) - low))
    side = (1 << bits) - 1
    cells = np.zeros(xy.shape, np.int64) if span == 0 else \
        np.clip(np.floor((xy - low) / span * side), 0, side).astype(np.int64)
    x, y = cells[:, 0], cells[:, 1]
    key = np.zeros(len(xy), np.int64)
    step = 1 << (bits - 1)
    while step:
        right = (x & step) > 0
        up = (y & step) > 0
        key += step * step * ((3 * right.astype(np.int64)) ^ up.astype(np.int64))
        # turn the quadrant so that the curve inside it starts where the last one ended
        turn = ~up
        flip = turn & right
        x, y = np.where(flip, side - x, x), np.where(flip, side - y, y)
        x, y = np.where(turn, y, x), np.where(turn, x, y)
        step >>= 1
    return key


def build_spatial_index(centres: NDArray[np.float64], block_size: int = DEFAULT_BLOCK_SIZE
                        ) -> dict[str, NDArray[np.generic]]:
    """The three index arrays for camera centres ``(N, 3)`` (by logical path)."""
    centres = np.asarray(centres, np.float64).reshape(-1, 3)
    order = np.argsort(hilbert_keys(centres[:, :2]), kind="stable").astype(np.int64)
    sorted_centres = np.ascontiguousarray(centres[order])
    starts = np.arange(0, len(order), block_size)
    if len(starts):
        blocks = np.hstack([np.minimum.reduceat(sorted_centres, starts, axis=0),
                            np.maximum.reduceat(sorted_centres, starts, axis=0)])
    else:
        blocks = np.zeros((0, 6))
    return {ORDER: order, CENTRES: sorted_centres, BLOCKS: blocks}


class SpatialIndex:
    """The read side: the block table in memory, entries read (and kept) a page at a time.

    Memory is bounded by the index itself (32 bytes per frame) however many queries run.
    """

    def __init__(self, storage: StorageReader, info: SpatialIndexInfo, frame_count: int,
                 path: str | None = None, blocks_sha256: str | None = None) -> None:
        self.info = info
        self.frame_count = frame_count
        self._path = path
        blocks = storage.read_array(BLOCKS)
        self._expect(BLOCKS, blocks, "float64", (info.block_count(frame_count), 6))
        if blocks_sha256 is not None and array_digest(blocks) != blocks_sha256:
            raise FormatError("block table does not match its checksum (damaged file); "
                              "rebuild the index with sfmap convert", requirement="INT-2",
                              location=BLOCKS, path=path)
        self.blocks = np.asarray(blocks, np.float64)
        boxes_ok = ~np.isnan(self.blocks).any(axis=1) & np.all(
            self.blocks[:, :3] <= self.blocks[:, 3:], axis=1)
        if not boxes_ok.all():
            raise self._damaged(f"block {int(np.flatnonzero(~boxes_ok)[0])} has a NaN or "
                                "inverted box, which holds no entry", "INDEX-3", BLOCKS)
        self._order = storage.lazy_array(ORDER)
        self._centres = storage.lazy_array(CENTRES)
        self._expect(ORDER, self._order, "int64", (frame_count,))
        self._expect(CENTRES, self._centres, "float64", (frame_count, 3))
        self._check_permutation()
        self._pages: dict[int, tuple[NDArray[np.int64], NDArray[np.float64]]] = {}
        self._confirmed = np.zeros(frame_count, bool)

    def _expect(self, name: str, array: Any, dtype: str, shape: tuple[int, ...]) -> None:
        if np.dtype(array.dtype) != np.dtype(dtype) or tuple(array.shape) != shape:
            raise FormatError(f"expected {dtype} {shape}, found {array.dtype} "
                              f"{tuple(array.shape)}; rebuild the index with sfmap convert",
                              requirement="INDEX-1", location=name, path=self._path)

    def _check_permutation(self) -> None:
        """INDEX-2's permutation, checked once on open (8 bytes a frame, read in pages): an
        entry repeated in place of another would drop that frame from every answer."""
        seen = np.zeros(self.frame_count, bool)
        for start in range(0, self.frame_count, INDEX_PAGE_ROWS):
            order = np.asarray(self._order[start:start + INDEX_PAGE_ROWS], np.int64)
            if len(order) and (order.min() < 0 or order.max() >= self.frame_count):
                raise self._damaged("an entry points outside the frame table", "INDEX-2",
                                    ORDER)
            seen[order] = True
        if not seen.all():
            raise self._damaged(f"frame {int(np.flatnonzero(~seen)[0])} has no entry (the "
                                "order is not a permutation)", "INDEX-2", ORDER)

    def _damaged(self, what: str, requirement: str, location: str) -> FormatError:
        return FormatError(f"{what} (damaged index); rebuild it with sfmap convert",
                           requirement=requirement, location=location, path=self._path)

    def within_box(self, low: NDArray[np.float64], high: NDArray[np.float64]
                   ) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
        """Frame indices (ascending) and centres of the frames inside the box
        ``low <= centre <= high`` (use infinities for unbounded axes)."""
        low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
        hit = np.flatnonzero(np.all(self.blocks[:, 3:] >= low, axis=1)
                             & np.all(self.blocks[:, :3] <= high, axis=1))
        if len(hit) == 0:
            return np.zeros(0, np.intp), np.zeros((0, 3))
        size = self.info.block_size
        parts = [self._entries(int(block), size) for block in hit]
        order = np.concatenate([p[0] for p in parts])
        centres = np.concatenate([p[1] for p in parts])
        inside = np.all((centres >= low) & (centres <= high), axis=1)
        order, centres = order[inside], centres[inside]
        sort = np.argsort(order, kind="stable")
        return order[sort].astype(np.intp), centres[sort]

    def confirm(self, rows: NDArray[np.intp], centres: NDArray[np.float64],
                positions: Callable[[NDArray[np.intp]], NDArray[np.float64]]) -> None:
        """Check INDEX-2 for frames a query found: their centres here are their positions in
        the frame table (``positions(ascending rows)`` reads those). Each frame is checked
        once per open map; a mismatch is a FormatError, so a damaged index cannot give a
        wrong answer for the frames it returns."""
        rows = np.asarray(rows, np.intp)
        todo = ~self._confirmed[rows]
        if not todo.any():
            return
        ascending = np.argsort(rows[todo])
        if not np.array_equal(positions(rows[todo][ascending]), centres[todo][ascending]):
            raise self._damaged("the index disagrees with the frames' positions", "INDEX-2",
                                CENTRES)
        self._confirmed[rows[todo]] = True

    def _entries(self, block: int, size: int) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        per_page = max(1, INDEX_PAGE_ROWS // size)
        page, offset = divmod(block, per_page)
        if page not in self._pages:
            start = page * per_page * size
            stop = min(start + per_page * size, self.frame_count)
            order = np.asarray(self._order[start:stop], np.int64)
            centres = np.asarray(self._centres[start:stop], np.float64)
            if len(order) and (order.min() < 0 or order.max() >= self.frame_count):
                raise self._damaged("an entry points outside the frame table", "INDEX-2",
                                    ORDER)
            bounds = self.blocks[start // size + np.arange(len(order)) // size]
            if not np.all((centres >= bounds[:, :3]) & (centres <= bounds[:, 3:])):
                raise self._damaged("an entry lies outside its block", "INDEX-3", CENTRES)
            self._pages[page] = (order, centres)
        order, centres = self._pages[page]
        window = slice(offset * size, (offset + 1) * size)
        return order[window], centres[window]
