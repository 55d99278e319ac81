"""What every importer produces: a camera, a session and a stream of posed frames.

Importers only parse their source format and convert its pose convention to ``T_world_cam``;
:func:`sfmap_tools.build.build` does the rest (JPEG encoding, depth gridding, checks, writing)
the same way for all of them.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from sfmap_format import Camera, Datum, DescriptorSetInfo, Session

from ..common.errors import SourceError, ToolUsageError
from ..depth.fill import GridDepth
from ..depth.grids import DepthSamples, DepthUnavailable
from ..georef.gnss import GnssFixes

__all__ = ["BuildSummary", "DepthSamples", "DepthUnavailable", "ImportedDataset", "ImportedFrame",
           "Importer", "MissingDatumError", "SourceError"]



#: Depth for a frame: 3-D points (M, 3) in the image camera's frame (OpenCV axes, metres),
#: samples with uncertainties, or a grid on the frame's depth camera already (posed depth).
DepthPoints = Callable[[], "NDArray[np.float64] | DepthSamples | GridDepth | None"]


class MissingDatumError(SourceError, ToolUsageError):
    """The source states no datum and none was chosen (a usage error, not bad content)."""


@dataclass
class ImportedFrame:
    name: str
    timestamp_ns: int
    T_world_cam: NDArray[np.float64]
    image_path: Path
    depth_points: DepthPoints | None = None
    #: Camera of this frame; None means the dataset's first camera.
    camera_id: str | None = None
    #: The image as baseline JPEG bytes already (kept byte for byte), instead of image_path.
    image_jpeg: bytes | None = None
    #: False: ``image_jpeg`` is only how the pixels travel (a decoded video frame), encoded
    #: again at the map's quality.
    keep_jpeg: bool = True
    #: Global descriptor rows by descriptor-set name.
    descriptors: dict[str, NDArray[np.float32]] = field(default_factory=dict)
    #: Whether camera, pose and depth are already those of the displayed pixels (set by
    #: :class:`sfmap_tools.importers.orient.FrameOrienter`).
    oriented: bool = False


@dataclass
class ImportedDataset:
    format: str
    cameras: list[Camera]
    session: Session
    frames: Iterator[ImportedFrame]
    frame_count: int
    time_system: str = "unknown"
    #: (frame name, reason) of source records that could not become frames.
    drops: list[tuple[str, str]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    parameters: dict[str, Any] = field(default_factory=dict)
    #: The datum the source states for its world frame, if any.
    datum: Datum | None = None
    #: GNSS fixes shipped with the source, for geo-referencing.
    fixes: GnssFixes | None = None
    #: Depth-grid cameras the source defines itself, by image camera id (else 1/scale).
    grid_cameras: dict[str, Camera] = field(default_factory=dict)
    #: Descriptor sets the source ships (rows come with the frames).
    descriptor_sets: list[DescriptorSetInfo] = field(default_factory=list)
    #: Whether the source's world unit is the metre (stereo, RGB-D, VIO); SfM models are not.
    #: None: the source does not say (build takes it as unknown, with a warning).
    metric_scale: bool | None = False
    #: Whether the frames' depth is sparse SfM points (COLMAP): with ``--depth posed`` they
    #: bound each frame's depth range instead of being dropped.
    sparse_depth: bool = False
    #: The world's up direction when the source measured it (ARKit's gravity-aligned world),
    #: and where it came from; None: estimated from the cameras.
    up: NDArray[np.float64] | None = None
    up_source: str = ""


class Importer(Protocol):
    """A source format: a module of :mod:`sfmap_tools.importers` with an ``Options``
    dataclass (what it takes besides the folder), ``detect`` (whether a folder has its layout)
    and ``load`` (the folder's cameras, session and posed frames)."""

    Options: type

    def detect(self, source: Path) -> bool: ...

    def load(self, source: Path, options: Any = ...) -> ImportedDataset: ...


@dataclass
class BuildSummary:
    """Counts of a build run: nothing is dropped without a reason."""

    output: str
    format: str
    frames_read: int = 0
    frames_written: int = 0
    frames_with_depth: int = 0
    dropped: Counter[str] = field(default_factory=Counter)
    without_depth: Counter[str] = field(default_factory=Counter)
    examples: dict[str, list[str]] = field(default_factory=dict)
    #: Up to five frames or files per reason in ``without_depth``.
    without_depth_examples: dict[str, list[str]] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    mean_valid_depth_fraction: float | None = None
    georef: dict[str, Any] | None = None
    #: A local map's up axis as plots, eval and georef take it (``up``, ``source``).
    up: dict[str, Any] | None = None
    #: Regions replaced per redaction class (empty without ``redact``).
    regions_redacted: Counter[str] = field(default_factory=Counter)
    #: With ``depth="posed"``: the frames' spacing (``neighbour_angle_deg``, ``photo_set``),
    #: ``min_confirming``, and the shares of the cells the second pass filled and grew.
    posed_depth: dict[str, Any] | None = None

    def drop(self, name: str, reason: str) -> None:
        """Count a source record that could not become a frame, with an example."""
        _count(self.dropped, self.examples, reason, name)

    def no_depth(self, reason: str, example: str) -> None:
        """Count a written frame without depth, with an example of the reason."""
        _count(self.without_depth, self.without_depth_examples, reason, example)

    def to_dict(self) -> dict[str, Any]:
        return {"output": self.output, "format": self.format, "frames_read": self.frames_read,
                "frames_written": self.frames_written,
                "frames_with_depth": self.frames_with_depth,
                "frames_dropped": sum(self.dropped.values()), "dropped": dict(self.dropped),
                "without_depth": dict(self.without_depth), "examples": self.examples,
                "without_depth_examples": self.without_depth_examples,
                "mean_valid_depth_fraction": self.mean_valid_depth_fraction,
                "georef": self.georef, "up": self.up, "warnings": self.warnings,
                "regions_redacted": dict(self.regions_redacted),
                "posed_depth": self.posed_depth}


def _count(counts: Counter[str], examples: dict[str, list[str]], reason: str,
           example: str) -> None:
    """One more ``reason``, and ``example`` among its first five."""
    counts[reason] += 1
    shown = examples.setdefault(reason, [])
    if len(shown) < 5:
        shown.append(example)

