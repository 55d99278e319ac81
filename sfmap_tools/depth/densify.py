"""Dense depth for posed frames: view selection, depth range, plane sweep, grid reduction.

Used by ``sfmap build --depth posed`` (frames of any importer) and ``sfmap densify`` (frames of
an existing map, e.g. a COLMAP import whose depth is a few sparse points). For every frame:

1. *Scene*: the source's sparse points (COLMAP ``points3D``, an existing sparse grid) or,
   without any, corners tracked into the nearest frame on either side and triangulated
   (:mod:`.tracks`); their depth percentiles, widened, bound the sweep.
2. *Views*: up to ``views`` neighbours chosen by pose alone, so ordered sequences and
   unordered photo sets work alike: among the nearest camera centres, those looking the same
   way (``max_view_angle_deg``) that see enough of the frame's scene points
   (``min_overlap``) with a triangulation angle in range and limited forward motion,
   preferring wide angles and, once one is chosen, neighbours on another side.
3. *Sweep*: :func:`sfmap_tools.depth.planesweep.plane_sweep` at working resolution (lowered
   where the plane cap would space the planes more than ``max_plane_step_px`` apart: wide
   baselines between large photos), fronto-parallel and, when the cameras agree on down,
   ground-parallel planes.
4. *Consistency*: a pixel is kept where at least ``min_confirming`` neighbours' own sweeps
   agree with it (:func:`sfmap_tools.depth.planesweep.geometric_agreement`);
   ``photo_set_confirming`` for a photo set (:func:`settings_for`).
5. *Grid*: the median depth and median relative sigma of the pixels in each grid cell, a
   cell kept when at least ``min_cell_fraction`` of its pixels have a consistent depth.

Then a second pass (:class:`TwoPassDepth`, :mod:`.fill`) fills each frame's cells still empty
from its neighbours' swept grids where its own image confirms them, and grows its cells into
the empty ones beside them.

Frames are processed in the order asked for; decoded views and sweeps are kept in small
caches (a frame's sweep is also its neighbours' check), and each frame's swept grid is held
for the second pass (3 bytes a cell), so memory grows with the map by its grids only and
each frame is swept once when frames come in sequence.
"""

from __future__ import annotations

import functools
import os
import time
from collections import Counter, OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from sfmap_format import Camera, FormatError, Frame, SfMap, open_map
from sfmap_format.codecs import (
    DEFAULT_DEPTH_UNIT_M,
    counts_to_sigma,
    depth_to_counts,
    encode_depth_png,
    encode_sigma_png,
    sigma_to_counts,
)
from sfmap_format.convert import DepthBlobs, copy_frames, refuse_same_file, writer_like

from ..common.provenance import derived_from
from .fill import FillSettings, GridDepth, fill_from_neighbours
from .grids import (
    DEFAULT_GRID_SCALE,
    DepthSamples,
    DepthUnavailable,
    backproject_depth,
    grid_camera,
)
from .planesweep import (
    SweepResult,
    SweepSettings,
    View,
    geometric_agreement,
    plane_sweep,
    sweep_travel,
    working_camera,
    working_view,
)
from .tracks import (
    FrameFeatures,
    PosedDepthOptions,
    matched_depth_points,
    posed_depth_points,
    sift_features,
)

__all__ = ["DenseDepth", "DensifySettings", "DensifySummary", "FramePoses", "OwnDepth",
           "TwoPassDepth", "densify_map", "looking_alike", "select_views"]

#: Grey image (full size) of frame i, or None when it cannot be read.
GrayLoader = Callable[[int], NDArray[np.uint8] | None]
#: Camera-frame anchor points (M, 3) of frame i, or None.
AnchorLoader = Callable[[int], NDArray[np.float64] | None]


@dataclass(frozen=True)
class DensifySettings:
    """How neighbours are chosen and the sweep is run (see the module docstring)."""

    views: int = 4
    candidates: int = 24
    max_view_angle_deg: float = 40.0
    min_overlap: float = 0.3
    min_angle_deg: float = 0.5
    max_angle_deg: float = 30.0
    #: Triangulation angle at which a neighbour counts as fully useful.
    good_angle_deg: float = 6.0
    #: Largest motion along the viewing direction, as a share of the typical depth (image
    #: scale changes this much; window matching tolerates little).
    max_forward: float = 0.5
    #: A cell needs this share of its working pixels with a consistent depth.
    min_cell_fraction: float = 0.15
    #: The depth range is the anchors' 2nd to 98th percentile widened by these factors; the
    #: near end more for tracked corners, which rarely include the nearest surfaces (the road
    #: in front of a car), than for a source's own sparse points.
    near_factor: float = 0.7
    tracked_near_factor: float = 0.3
    far_factor: float = 3.0
    #: Neighbours whose own depth must confirm a pixel's (geometric consistency), and how
    #: closely: reprojection in working pixels, relative depth. :func:`settings_for` takes
    #: ``photo_set_confirming`` instead for a photo set: frames whose viewing direction is,
    #: in the median, ``photo_set_angle_deg`` or more from that of the frame nearest them
    #: (photos 10-40 degrees apart, where fewer neighbours see each surface; a sequence's
    #: frames lie a degree or less apart). None: ``min_confirming`` always.
    min_confirming: int = 2
    photo_set_confirming: int | None = 1
    photo_set_angle_deg: float = 5.0
    confirm_px: float = 2.0
    confirm_relative: float = 0.08
    cache_views: int = 12
    #: Also sweep planes parallel to the ground (roads, floors) when the cameras agree on
    #: which way is down.
    ground_planes: bool = True
    #: Working pixels per grid cell along each axis (4: the sweep runs at 4x the grid's
    #: resolution, 16 pixels per cell; KITTI's 1226x370 at 612x185).
    oversample: int = 4
    min_width: int = 320
    max_width: int = 1024
    #: Longest step (working pixels) between two fronto-parallel planes: where the plane
    #: cap (``sweep.max_planes``) would force longer ones, as wide baselines between
    #: full-size photos do, the frame is swept at a lower resolution (not below
    #: ``min_width``), since window matching misses a surface between planes far apart.
    max_plane_step_px: float = 2.0
    sweep: SweepSettings = field(default_factory=SweepSettings)
    fill: FillSettings = field(default_factory=FillSettings)
    tracks: PosedDepthOptions = field(default_factory=PosedDepthOptions)


@dataclass(frozen=True)
class FramePoses:
    """What view selection needs: poses (N, 4, 4) and each frame's camera."""

    T_world_cam: NDArray[np.float64]
    cameras: Sequence[Camera]

    @property
    def centres(self) -> NDArray[np.float64]:
        return self.T_world_cam[:, :3, 3]

    @property
    def axes(self) -> NDArray[np.float64]:
        return self.T_world_cam[:, :3, 2]


def _overlap(poses: FramePoses, i: int, j: int, depth: float,
             points: NDArray[np.float64] | None = None) -> float:
    """Share of frame i's scene points (camera frame; without them, its view at ``depth``)
    that frame j sees in front of it, in its image."""
    if points is None or len(points) < 8:
        camera = poses.cameras[i]
        u, v = np.meshgrid(np.linspace(0, camera.width - 1, 8),
                           np.linspace(0, camera.height - 1, 6))
        rays = camera.normalised_rays(np.column_stack([u.ravel(), v.ravel()]))
        rays = rays[np.isfinite(rays).all(axis=1)]
        if len(rays) == 0:
            return 0.0
        points = np.column_stack([rays, np.ones(len(rays))]) * depth
    T = np.linalg.inv(poses.T_world_cam[j]) @ poses.T_world_cam[i]
    in_j = points @ T[:3, :3].T + T[:3, 3]
    other = poses.cameras[j]
    pixels, ok = other.project(in_j)
    inside = ok & (in_j[:, 2] > 0) & (pixels[:, 0] >= 0) & (pixels[:, 0] < other.width) \
        & (pixels[:, 1] >= 0) & (pixels[:, 1] < other.height)
    return float(inside.mean())


def neighbour_angle_deg(poses: FramePoses) -> float | None:
    """Median angle (degrees) between a frame's viewing direction and that of the frame whose
    camera centre is nearest; None for fewer than two frames."""
    if len(poses.centres) < 2:
        return None
    _, nearest = cKDTree(poses.centres).query(poses.centres, k=2)
    cosines = np.einsum("ij,ij->i", poses.axes, poses.axes[nearest[:, 1]])
    return float(np.degrees(np.median(np.arccos(np.clip(cosines, -1.0, 1.0)))))


@dataclass(frozen=True)
class FrameSpacing:
    """How far apart the frames look: :func:`neighbour_angle_deg` and whether that makes
    them a photo set (at least ``DensifySettings.photo_set_angle_deg``)."""

    neighbour_angle_deg: float | None
    photo_set: bool


def frame_spacing(poses: FramePoses, settings: DensifySettings) -> FrameSpacing:
    angle = neighbour_angle_deg(poses)
    return FrameSpacing(angle, angle is not None and angle >= settings.photo_set_angle_deg)


def settings_for(spacing: FrameSpacing, settings: DensifySettings) -> DensifySettings:
    """``settings`` for frames so spaced: ``min_confirming`` is ``photo_set_confirming`` for
    a photo set, the rule then spent (``photo_set_confirming`` None, as provenance records
    it)."""
    if settings.photo_set_confirming is None:
        return settings
    confirming = settings.photo_set_confirming if spacing.photo_set else settings.min_confirming
    return replace(settings, min_confirming=confirming, photo_set_confirming=None)


def looking_alike(poses: FramePoses, i: int, settings: DensifySettings,
                  tree: cKDTree | None = None) -> list[int]:
    """Among frame i's ``settings.candidates`` nearest frames (by camera centre), nearest
    first, those that moved and look the same way (``max_view_angle_deg``)."""
    tree = tree or cKDTree(poses.centres)
    count = min(settings.candidates + 1, len(poses.centres))
    distances, nearest = tree.query(poses.centres[i], k=count)
    found = []
    for d, j in zip(np.atleast_1d(distances), np.atleast_1d(nearest)):
        j = int(j)
        if j == i or j >= len(poses.centres) or d <= 1e-9:
            continue
        axis_angle = np.degrees(np.arccos(np.clip(poses.axes[i] @ poses.axes[j], -1, 1)))
        if axis_angle <= settings.max_view_angle_deg:
            found.append(j)
    return found


def select_views(poses: FramePoses, i: int, depth: float, settings: DensifySettings,
                 tree: cKDTree | None = None, points: NDArray[np.float64] | None = None
                 ) -> list[int]:
    """Up to ``settings.views`` neighbours of frame i for a scene about ``depth`` away whose
    ``points`` (camera frame, optional) they should see."""
    R_i = poses.T_world_cam[i][:3, :3]
    scored = []
    for j in looking_alike(poses, i, settings, tree):
        baseline = poses.centres[j] - poses.centres[i]
        angle = np.degrees(2 * np.arctan2(np.linalg.norm(baseline) / 2, depth))
        forward = abs(float(baseline @ poses.axes[i])) / depth
        if forward > settings.max_forward or not \
                settings.min_angle_deg <= angle <= settings.max_angle_deg:
            continue
        overlap = _overlap(poses, i, j, depth, points)
        if overlap < settings.min_overlap:
            continue
        direction = R_i.T @ baseline / np.linalg.norm(baseline)
        scored.append((overlap * min(angle / settings.good_angle_deg, 1.0), j, direction))
    chosen: list[tuple[int, NDArray[np.float64]]] = []
    while scored and len(chosen) < settings.views:
        # prefer a new side: halve a candidate's score per chosen neighbour in its direction
        def worth(item: tuple[float, int, NDArray[np.float64]]) -> float:
            same_side = sum(float(item[2] @ d) > 0.5 for _, d in chosen)
            return item[0] * 0.5 ** same_side
        best = max(scored, key=worth)
        scored.remove(best)
        chosen.append((best[1], best[2]))
    return [j for j, _ in chosen]


@dataclass(frozen=True)
class SweepRange:
    """Where a frame's sweep looks: its depth range, the depth its views are chosen for, and
    the ground family ``(normal, nearest, farthest)`` when the map has an up direction."""

    near: float
    far: float
    hint: float
    ground: tuple[NDArray[np.float64], float, float] | None = None


def _sweep_range(anchors: NDArray[np.float64] | None, down: NDArray[np.float64] | None,
                 settings: DensifySettings, hint_percentile: float = 50,
                 near_factor: float | None = None) -> SweepRange | None:
    """The range from anchor points (M, 3, camera frame): their 2nd to 98th depth percentile
    widened, the ``hint_percentile`` one as the depth views are chosen for, and,
    with ``down`` (the camera-frame direction of gravity), ground planes from a third to three
    times the anchors' 90th-percentile distance below the camera."""
    if anchors is None:
        return None
    points = np.asarray(anchors, np.float64).reshape(-1, 3)
    points = points[np.isfinite(points).all(axis=1) & (points[:, 2] > 0)]
    if len(points) < 8:
        return None
    near, hint, far = np.percentile(points[:, 2], [2, hint_percentile, 98])
    ground = None
    if down is not None and settings.ground_planes:
        below = points @ down
        below = below[below > 0]
        if len(below) >= 8:
            height = float(np.percentile(below, 90))
            ground = (down, height / 3, height * 3)
    near_factor = settings.near_factor if near_factor is None else near_factor
    return SweepRange(float(near * near_factor), float(far * settings.far_factor),
                      float(hint), ground)


@dataclass
class _Swept:
    """What a frame's sweep found: the scene points measured for it (tracked or matched;
    they fill the cells the sweep leaves empty, while a source's own points are the caller's
    to keep), the raw sweep and the neighbours it used, or why it could not run."""

    anchors: DepthSamples | None = None
    result: SweepResult | None = None
    neighbours: list[int] = field(default_factory=list)
    failure: DepthUnavailable | None = None
    sweep_range: SweepRange | None = None


class DenseDepth:
    """Dense depth of frames with known poses; call :meth:`estimate` for each frame."""

    def __init__(self, poses: FramePoses, gray: GrayLoader, grids: Sequence[Camera],
                 anchors: AnchorLoader | None = None,
                 settings: DensifySettings = DensifySettings()) -> None:
        self.poses = poses
        self.grids = grids
        self.settings = settings
        self._gray = gray
        self._anchors = anchors
        self._tree = cKDTree(poses.centres)
        self._views: OrderedDict[tuple[int, int], View | None] = OrderedDict()
        self._sweeps: OrderedDict[int, _Swept] = OrderedDict()
        self._feature_cache: OrderedDict[int, FrameFeatures | None] = OrderedDict()
        self._typical_depth = self._initial_depth()
        axes = poses.T_world_cam[:, :3, 1]  # the cameras' image-down axes in the world
        mean = axes.mean(axis=0)
        self._world_down = mean / np.linalg.norm(mean) if np.linalg.norm(mean) >= 0.9 else None

    def _initial_depth(self) -> float:
        """A scene depth for choosing views before any frame has been measured: the median
        anchor depth of a few frames, else 20 times the median spacing of the cameras."""
        if self._anchors is not None:
            for i in np.linspace(0, len(self.poses.centres) - 1, 5).astype(int):
                found = _sweep_range(self._anchors(int(i)), None, self.settings)
                if found is not None:
                    return found.hint
        if len(self.poses.centres) < 2:
            return 1.0
        spacing, _ = self._tree.query(self.poses.centres, k=2)
        return float(max(20 * np.median(spacing[:, 1]), 1e-6))

    def _width(self, i: int) -> int:
        """Widest working width: ``oversample`` pixels per grid cell, at least ``min_width``
        (small images), at most ``max_width`` (time and memory) and the image's own."""
        wanted = max(self.grids[i].width * self.settings.oversample, self.settings.min_width)
        return min(wanted, self.settings.max_width, self.poses.cameras[i].width)

    def _scaled_width(self, j: int, i: int, width: int) -> int:
        """Frame j's width at the scale of frame i's at ``width`` (the same camera: equal)."""
        scale = width / self.poses.cameras[i].width
        return min(max(round(self.poses.cameras[j].width * scale), 8),
                   self.poses.cameras[j].width)

    def _sweep_width(self, i: int, neighbours: list[int], found_range: SweepRange) -> int:
        """Frame i's working width: :meth:`_width`, lowered (not below ``min_width``) until
        the plane cap spaces the planes at most ``max_plane_step_px`` apart; travel between
        planes scales with the resolution, so one measurement at the widest width decides."""
        widest = self._width(i)
        T = self.poses.T_world_cam
        travel = sweep_travel(
            working_camera(self.poses.cameras[i], widest), T[i],
            [(working_camera(self.poses.cameras[j], self._scaled_width(j, i, widest)), T[j])
             for j in neighbours], found_range.near, found_range.far)
        step = travel / max(self.settings.sweep.max_planes - 1, 1)
        if step <= self.settings.max_plane_step_px:
            return widest
        lowest = min(self.settings.min_width, widest)
        return max(round(widest * self.settings.max_plane_step_px / step), lowest)

    def view(self, i: int, width: int) -> View | None:
        """Frame i prepared for matching at ``width`` pixels (cached)."""
        key = (i, width)
        if key in self._views:
            self._views.move_to_end(key)
            return self._views[key]
        gray = self._gray(i)
        view = None if gray is None else working_view(gray, self.poses.cameras[i],
                                                      self.poses.T_world_cam[i], key[1])
        self._views[key] = view
        while len(self._views) > max(self.settings.cache_views,
                                     2 * self.settings.fill.views + 2):
            self._views.popitem(last=False)  # the fill reads a frame with its neighbours
        return view

    def _down(self, i: int) -> NDArray[np.float64] | None:
        """Gravity in frame i's camera: the cameras' mean down axis, when they agree on it
        (upright driving or walking sequences; not a photo set shot at all angles)."""
        if self._world_down is None:
            return None
        return self.poses.T_world_cam[i][:3, :3].T @ self._world_down

    def _scene(self, i: int) -> tuple[SweepRange, DepthSamples, bool]:
        """Frame i's sweep range and the scene points it comes from: the source's anchors;
        else corners tracked into the nearest frame on either side and triangulated (biased
        to distant surfaces: their lower quartile is the hint, not their median); else, where
        tracking fails (photo sets, wide baselines), features matched with the neighbours.
        The flag says whether the points were measured here rather than given."""
        anchors = None if self._anchors is None else self._anchors(i)
        found = _sweep_range(anchors, self._down(i), self.settings, 50)
        if found is not None and anchors is not None:
            return found, DepthSamples(anchors, np.full(len(anchors), np.nan)), False
        tracked = self._tracked(i, self._nearest(i))
        found = _sweep_range(None if tracked is None else tracked.points, self._down(i),
                             self.settings, 25, self.settings.tracked_near_factor)
        if found is not None and tracked is not None:
            return found, tracked, True
        matched = self._matched(i)
        found = _sweep_range(None if matched is None else matched.points, self._down(i),
                             self.settings, 50)
        if found is None or matched is None:
            raise DepthUnavailable("no depth range: no sparse points, and no corner could be "
                                   "tracked or feature matched with the neighbours")
        return found, matched, True

    def _nearest(self, i: int) -> list[int]:
        """The nearest frame that moved (tracking wants small motion) and the nearest one on
        its other side (else the second nearest)."""
        centres = self.poses.centres
        distances, found = self._tree.query(centres[i], k=min(8, len(centres)))
        moved = [int(j) for d, j in zip(np.atleast_1d(distances), np.atleast_1d(found))
                 if j != i and d > 1e-9]
        if not moved:
            return []
        offset = centres[moved[0]] - centres[i]
        opposite = [j for j in moved[1:] if (centres[j] - centres[i]) @ offset < 0]
        return [moved[0]] + (opposite or moved[1:])[:1]

    def _tracked(self, i: int, neighbours: list[int]) -> DepthSamples | None:
        image = self._gray(i)
        others = [(self._gray(j), self.poses.T_world_cam[j]) for j in neighbours]
        if image is None or not others or any(o is None for o, _ in others):
            return None
        return posed_depth_points(image, self.poses.T_world_cam[i],
                                  [(o, T) for o, T in others if o is not None],
                                  self.poses.cameras[i], self.settings.tracks)

    def alike(self, i: int, max_view_angle_deg: float | None = None) -> list[int]:
        """Frame i's nearest frames that look the same way, nearest first
        (:func:`looking_alike`; within ``max_view_angle_deg``, else the settings')."""
        settings = self.settings if max_view_angle_deg is None else \
            replace(self.settings, max_view_angle_deg=max_view_angle_deg)
        return looking_alike(self.poses, i, settings, self._tree)

    def _match_partners(self, i: int) -> list[int]:
        """Up to ``views`` of the nearest frames that look the same way
        (:func:`looking_alike`) and see the frame's view at the typical depth."""
        partners = [j for j in self.alike(i)
                    if _overlap(self.poses, i, j, self._typical_depth)
                    >= self.settings.min_overlap]
        return partners[:self.settings.views]

    def _features(self, i: int) -> FrameFeatures | None:
        """Frame i's SIFT features (cached like the views)."""
        if i in self._feature_cache:
            self._feature_cache.move_to_end(i)
            return self._feature_cache[i]
        gray = self._gray(i)
        found = None if gray is None else sift_features(gray, self.settings.tracks)
        self._feature_cache[i] = found
        while len(self._feature_cache) > self.settings.cache_views:
            self._feature_cache.popitem(last=False)
        return found

    def _matched(self, i: int) -> DepthSamples | None:
        features = self._features(i)
        if features is None:
            return None
        others = [(self._features(j), self.poses.T_world_cam[j], self.poses.cameras[j])
                  for j in self._match_partners(i)]
        usable = [(f, T, c) for f, T, c in others if f is not None]
        if not usable:
            return None
        return matched_depth_points(features, self.poses.T_world_cam[i], usable,
                                    self.poses.cameras[i], self.settings.tracks)

    def _sweep(self, i: int) -> _Swept:
        """Frame i's scene points, raw plane-sweep depth and neighbours (cached: each frame's
        sweep is also the check of its neighbours')."""
        if i in self._sweeps:
            self._sweeps.move_to_end(i)
            return self._sweeps[i]
        found = _Swept()
        try:
            found_range, scene, measured = self._scene(i)
            found.anchors = scene if measured else None
            self._typical_depth = found_range.hint
            neighbours = select_views(self.poses, i, found_range.hint, self.settings,
                                      self._tree, scene.points)
            if not neighbours:
                raise DepthUnavailable("no posed neighbour sees the frame's scene from a "
                                       "usable baseline")
            width = self._sweep_width(i, neighbours, found_range)
            reference = self.view(i, width)
            views = [v for v in (self.view(j, self._scaled_width(j, i, width))
                                 for j in neighbours) if v is not None]
            if reference is None or not views:
                raise DepthUnavailable("image unreadable")
            found.result = plane_sweep(reference, views, found_range.near, found_range.far,
                                       self.settings.sweep, found_range.ground)
            found.neighbours = neighbours
            found.sweep_range = found_range
        except DepthUnavailable as exc:
            found.failure = exc
        self._sweeps[i] = found
        while len(self._sweeps) > self.settings.cache_views:
            self._sweeps.popitem(last=False)
        return found

    def _confirmed(self, i: int, result: SweepResult, neighbours: list[int]) -> SweepResult:
        """``result`` kept where at least ``min_confirming`` neighbours' own depth agrees."""
        votes = np.zeros(result.depth.shape, np.int32)
        checked = 0
        for j in neighbours:
            other = self._sweep(j).result
            if other is None:
                continue
            checked += 1
            votes += geometric_agreement(result, self.poses.T_world_cam[i], other,
                                         self.poses.T_world_cam[j],
                                         self.settings.confirm_px, self.settings.confirm_relative)
        keep = votes >= max(1, min(self.settings.min_confirming, checked))  # none: no pixel
        return replace(result, depth=np.where(keep, result.depth, np.nan),
                       sigma=np.where(keep, result.sigma, np.nan))

    def estimate(self, i: int) -> DepthSamples:
        """Frame i's dense depth as points with relative sigmas, and the scene points measured
        for it (not a source's own) as the anchors that fill the cells the sweep leaves empty;
        :class:`DepthUnavailable` (with the reason) when it has neither."""
        swept = self._sweep(i)
        points, sigma = np.zeros((0, 3)), np.zeros(0)
        if swept.result is not None:
            points, sigma = self._confirmed(i, swept.result, swept.neighbours).points()
        scene = swept.anchors
        if len(points) == 0 and (scene is None or len(scene.points) == 0):
            raise swept.failure or DepthUnavailable("no pixel has a depth consistent across "
                                                    "views")
        grid = self.grids[i]
        sweep_camera = (working_camera(self.poses.cameras[i], self._width(i))
                        if swept.result is None else swept.result.camera)
        per_cell = (sweep_camera.width / grid.width) * (sweep_camera.height / grid.height)
        return DepthSamples(points=points, sigma=sigma,
                            min_samples=max(1, round(self.settings.min_cell_fraction
                                                     * per_cell)),
                            anchors=None if scene is None else scene.points,
                            anchor_sigma=None if scene is None else scene.sigma)


@dataclass
class DensifySummary:
    """What ``sfmap densify`` did; ``without_depth`` counts the reasons frames kept their old
    depth (or have none)."""

    output: str
    frames: int = 0
    frames_densified: int = 0
    without_depth: Counter[str] = field(default_factory=Counter)
    valid_fraction_before: float = 0.0
    valid_fraction_after: float = 0.0
    #: Median angle between a frame's viewing direction and its nearest frame's, whether
    #: that makes the frames a photo set, and the confirming neighbours the sweep required.
    neighbour_angle_deg: float | None = None
    photo_set: bool = False
    min_confirming: int = 0
    #: Share of all cells the second pass filled, and the share of all cells among those
    #: that grew from a frame's own cells (the rest carried in from the neighbours').
    filled_fraction: float = 0.0
    grown_fraction: float = 0.0
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["without_depth"] = dict(self.without_depth)
        data["seconds_per_frame"] = self.seconds / self.frames if self.frames else None
        return data


def _map_gray(sfmap: SfMap, i: int) -> NDArray[np.uint8]:
    image = sfmap.image(i)
    camera = sfmap.cameras[str(sfmap.frames.camera_id[i])]
    if image.shape[:2] != (camera.height, camera.width):  # IMG-2; the writer names it too
        raise DepthUnavailable(f"image is {image.shape[1]}x{image.shape[0]}, its camera "
                               f"{camera.camera_id} {camera.width}x{camera.height}")
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


@dataclass(frozen=True)
class _FrameDepth:
    """A frame's grid after the sweep, held until the second pass as the counts it will be
    written with (3 bytes a cell), whether the sweep gave it, and why not."""

    counts: NDArray[np.uint16]
    sigma_counts: NDArray[np.uint8]
    unit_m: float
    swept: bool
    failure: str | None = None
    #: Share of the grid's cells the map's own depth held before.
    valid_before: float = 0.0

    @classmethod
    def of(cls, depth: NDArray[np.float64], sigma: NDArray[np.float64], unit_m: float,
           swept: bool, failure: str | None = None, valid_before: float = 0.0
           ) -> _FrameDepth:
        counts = depth_to_counts(depth, unit_m)
        sigma_counts = np.where(counts > 0, sigma_to_counts(sigma), 0).astype(np.uint8)
        return cls(counts, sigma_counts, unit_m, swept, failure, valid_before)

    @property
    def depth(self) -> NDArray[np.float64]:
        return np.where(self.counts > 0, self.counts * self.unit_m, np.nan)

    @property
    def sigma(self) -> NDArray[np.float64]:
        return np.asarray(counts_to_sigma(self.sigma_counts), np.float64)


def _old_depth(sfmap: SfMap, i: int, grid: Camera) -> tuple[NDArray[np.float64],
                                                            NDArray[np.float64]]:
    """The map's own depth of frame i on ``grid`` (NaN where none)."""
    old = sfmap.depth(i)
    if old is None:
        return np.full((grid.height, grid.width), np.nan), np.full((grid.height, grid.width),
                                                                   np.nan)
    sigma = sfmap.depth_sigma(i)
    depth = np.where(old.valid, old.metres, np.nan).astype(np.float64)
    return depth, (np.full(depth.shape, np.nan) if sigma is None
                   else np.where(old.valid, sigma, np.nan).astype(np.float64))


#: Frame i's own depth on its grid before the sweep (NaN where none), its relative sigmas,
#: and the depth unit (metres per count) its grid is written with.
OwnDepth = Callable[[int], tuple[NDArray[np.float64], NDArray[np.float64], float]]


class TwoPassDepth:
    """Every frame's grid from both passes: the frame's sweep, its own depth where the sweep
    found none, then the second pass that fills the cells still empty from its neighbours'
    swept grids (:func:`sfmap_tools.depth.fill.fill_from_neighbours`). A frame is swept when
    it or a neighbour is first asked for, and its swept grid is kept, as the counts it will
    be written with (3 bytes a cell), since it is also its neighbours' fill."""

    def __init__(self, dense: DenseDepth, grids: Sequence[Camera], own_depth: OwnDepth,
                 min_samples: int = 1) -> None:
        self.dense, self.grids, self.settings = dense, grids, dense.settings.fill
        self._own, self._min_samples = own_depth, min_samples
        self._swept: dict[int, _FrameDepth] = {}
        #: Cells of the frames filled so far, those the second pass added, and those of
        #: them that grew from a frame's own cells.
        self.cells = self.added = self.grown = 0

    def swept(self, i: int) -> _FrameDepth:
        """Frame i's grid after its sweep, its own depth where the sweep found none."""
        if i not in self._swept:
            self._swept[i] = self._sweep(i)
        return self._swept[i]

    def _sweep(self, i: int) -> _FrameDepth:
        own_depth, own_sigma, unit = self._own(i)
        before = float(np.isfinite(own_depth).mean())
        try:
            samples = self.dense.estimate(i)
        except DepthUnavailable as exc:
            return _FrameDepth.of(own_depth, own_sigma, unit, swept=False, failure=str(exc),
                                  valid_before=before)
        z, sigma = samples.to_grid(self.grids[i], self._min_samples)
        found = np.isfinite(z)
        if not found.any():
            return _FrameDepth.of(own_depth, own_sigma, unit, swept=False,
                                  failure="no valid depth cell", valid_before=before)
        return _FrameDepth.of(np.where(found, z, own_depth), np.where(found, sigma, own_sigma),
                              unit, swept=True, valid_before=before)

    def _grid(self, i: int) -> GridDepth:
        found = self.swept(i)
        return GridDepth(found.depth, found.sigma, self.grids[i],
                         self.dense.poses.T_world_cam[i])

    def _view(self, i: int) -> View | None:
        return self.dense.view(i, self.grids[i].width * self.settings.oversample)

    def filled(self, i: int) -> tuple[_FrameDepth, int, int]:
        """Frame i's grid after both passes, how many cells the second pass added, and how
        many of those grew from the frame's own."""
        found = self.swept(i)
        self.cells += self.grids[i].width * self.grids[i].height
        image = self._view(i) if self.settings.views else None
        if image is None:
            return found, 0, 0
        partners = self.dense.alike(i, self.settings.max_view_angle_deg)[:self.settings.views]
        neighbours = [(self._grid(j), view) for j in partners
                      if (view := self._view(j)) is not None]
        result = fill_from_neighbours(self._grid(i), image, neighbours, self.settings)
        added, grown = int(result.filled.sum()), int(result.grown.sum())
        if not added:
            return found, 0, 0
        self.added, self.grown = self.added + added, self.grown + grown
        return _FrameDepth.of(result.depth, result.sigma, found.unit_m, found.swept,
                              found.failure, found.valid_before), added, grown

    @property
    def filled_fraction(self) -> float:
        """Share of the filled frames' cells the second pass added."""
        return self.added / self.cells if self.cells else 0.0

    @property
    def grown_fraction(self) -> float:
        """Share of the filled frames' cells that grew from a frame's own."""
        return self.grown / self.cells if self.cells else 0.0

    def grid_depth(self, i: int) -> GridDepth:
        """Frame i's grid after both passes; :class:`DepthUnavailable` (with the sweep's
        reason) when no cell has a depth."""
        found, _, _ = self.filled(i)
        if not found.counts.any():
            raise DepthUnavailable(found.failure or "no valid depth cell")
        return GridDepth(found.depth, found.sigma, self.grids[i],
                         self.dense.poses.T_world_cam[i])


def _own_map_depth(sfmap: SfMap, grids: Sequence[Camera], i: int
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """Frame i's depth in the map (:data:`OwnDepth`), written again in its own unit."""
    table = sfmap.frames
    unit = float(table.depth_unit_m[i]) if table.depth_camera_id[i] else DEFAULT_DEPTH_UNIT_M
    return (*_old_depth(sfmap, i, grids[i]), unit)


def _map_anchors(sfmap: SfMap, i: int) -> NDArray[np.float64] | None:
    grid = sfmap.depth(i)
    if grid is None:
        return None
    return backproject_depth(np.nan_to_num(grid.metres, nan=0.0), grid.camera)


def _declared(sfmap: SfMap, i: int, field: str) -> Camera:
    """The camera frame ``i`` names in ``field``; a FormatError (CORE-6) naming the map,
    the frame and the field when the manifest does not declare it."""
    camera_id = str(getattr(sfmap.frames, field)[i])
    if camera_id not in sfmap.cameras:
        raise FormatError(f"camera {camera_id!r} is not declared in the manifest",
                          requirement="CORE-6",
                          location=f"frames[{sfmap.frames.frame_id[i]}].{field}",
                          path=str(sfmap.path))
    return sfmap.cameras[camera_id]


def _new_grid(sfmap: SfMap, camera: Camera, grid_scale: int) -> Camera:
    """The grid of a frame without depth: 1/``grid_scale`` of its camera, renamed when the
    map already declares another camera under the grid's name (a map built with
    ``--max-side`` declares its grids at the source's resolution)."""
    grid = grid_camera(camera, grid_scale)
    declared = sfmap.cameras.get(grid.camera_id)
    if declared is None or declared == grid:
        return grid
    return replace(grid, camera_id=f"{grid.camera_id}-{grid.width}x{grid.height}")


def densify_map(source: str | os.PathLike[str], output: str | os.PathLike[str], *,
                settings: DensifySettings = DensifySettings(), overwrite: bool = False,
                grid_scale: int = DEFAULT_GRID_SCALE,
                progress: Callable[[int], None] | None = None) -> DensifySummary:
    """Write ``output``: ``source`` with dense depth and depth sigmas for every frame a
    consistent depth was found for. The map's own depth (sparse SfM points, say) bounds each
    frame's depth range and fills cells the sweep left invalid; a frame the sweep fails on
    keeps its depth. A second pass fills the cells still empty from the neighbours' where
    they agree and the frame's image confirms it (``settings.fill``; ``views=0`` skips it).
    Everything else is copied unchanged. ``progress(1)`` is called per frame of each pass.

    The swept grids of all frames are held until the second pass, as the counts they will
    be written with (3 bytes a cell: 11 kB a frame of an 80x45 grid)."""
    started = time.perf_counter()
    source, output = Path(source), Path(output)
    refuse_same_file(source, output)
    summary = DensifySummary(output=str(output))
    with open_map(source) as sfmap:
        table = sfmap.frames
        grids, image_cameras = [], []
        for i in range(len(sfmap)):
            image_cameras.append(_declared(sfmap, i, "camera_id"))
            grids.append(_declared(sfmap, i, "depth_camera_id") if table.depth_camera_id[i]
                         else _new_grid(sfmap, image_cameras[-1], grid_scale))
        poses = FramePoses(table.T_world_cam, image_cameras)
        spacing = frame_spacing(poses, settings)
        settings = settings_for(spacing, settings)
        summary.neighbour_angle_deg = spacing.neighbour_angle_deg
        summary.photo_set = spacing.photo_set
        summary.min_confirming = settings.min_confirming
        dense = DenseDepth(poses, functools.partial(_map_gray, sfmap), grids,
                           functools.partial(_map_anchors, sfmap), settings)
        passes = TwoPassDepth(dense, grids, functools.partial(_own_map_depth, sfmap, grids))
        for i in range(len(sfmap)):  # in order, every frame swept before any is filled
            passes.swept(i)
            if progress is not None:
                progress(1)
        before, after = [], []

        def densified(i: int, frame: Frame) -> DepthBlobs:
            result, added, _ = passes.filled(i)
            before.append(result.valid_before)
            if progress is not None and settings.fill.views:
                progress(1)
            if not (result.swept or added) or not result.counts.any():  # (out of range)
                summary.without_depth[result.failure or "no valid depth cell"] += 1
                after.append(before[-1])
                return frame, sfmap.depth_bytes(i) or None, sfmap.depth_sigma_bytes(i) or None
            summary.frames_densified += 1
            after.append(float((result.counts > 0).mean()))
            frame = replace(frame, depth_camera_id=grids[i].camera_id,
                            depth_unit_m=result.unit_m)
            return frame, encode_depth_png(result.counts), encode_sigma_png(result.sigma_counts)

        with writer_like(sfmap, output, overwrite=overwrite, keep_identity=False,
                         extra_cameras=grids) as writer:
            summary.frames = copy_frames(sfmap, writer, depth=densified)
            summary.valid_fraction_before = float(np.mean(before)) if before else 0.0
            summary.valid_fraction_after = float(np.mean(after)) if after else 0.0
            summary.filled_fraction = passes.filled_fraction
            summary.grown_fraction = passes.grown_fraction
            summary.seconds = time.perf_counter() - started
            writer.add_provenance(derived_from(
                "densify", source, sfmap, asdict(settings),
                {k: v for k, v in summary.to_dict().items() if k != "output"}))
    return summary
