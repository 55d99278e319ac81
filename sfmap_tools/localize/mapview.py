"""What a localizer reads of a map: one map file, or a window over the tiles of a tile set.

:class:`sfmap_format.SfMap` and :class:`sfmap_tools.localize.tiles.TileWindow` both have this
shape, so :class:`~sfmap_tools.localize.localizer.Localizer` runs on either without knowing
which (``open_localizer`` picks).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from sfmap_format import Camera, Datum, Frame

__all__ = ["FrameColumns", "MapView"]


class FrameColumns(Protocol):
    """The frame-table columns the localizer reads, one row per frame."""

    @property
    def frame_id(self) -> NDArray[Any]: ...
    @property
    def camera_id(self) -> NDArray[Any]: ...
    @property
    def T_world_cam(self) -> NDArray[np.float64]: ...
    @property
    def has_depth(self) -> NDArray[np.bool_]: ...


class MapView(Protocol):
    """Frames by row index, their cameras and one descriptor set, in one datum."""

    @property
    def frames(self) -> FrameColumns: ...
    @property
    def cameras(self) -> Mapping[str, Camera]: ...
    @property
    def datum(self) -> Datum: ...
    @property
    def descriptor_sets(self) -> Mapping[str, Any]: ...

    def descriptors(self, name: str) -> NDArray[Any]: ...
    def frame(self, i: int) -> Frame: ...
    def image(self, i: int) -> NDArray[np.uint8]: ...
    def depth(self, i: int) -> Any: ...
    def depth_sigma(self, i: int) -> NDArray[np.float32] | None: ...
    def close(self) -> None: ...
