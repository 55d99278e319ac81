"""Dense depth for one posed frame from posed neighbours: plane-sweep stereo with ZNCC.

The reference frame and each neighbour are resampled to a common working resolution as
distortion-free pinholes (:func:`working_view`; fisheye and other distorted models go through
their own projection). Two families of planes are swept: fronto-parallel ones, uniform in
inverse depth, and, when a ground direction is given, planes parallel to the ground (a road or
floor seen at a grazing angle matches only on those). For each plane every neighbour is warped
into the reference through the plane's homography ``K_n (R + t n^T / d) K_r^-1`` and compared
window by window with zero-mean normalised cross-correlation (robust to exposure changes). The
neighbour costs of a plane are fused by averaging the better half of them, so a point occluded
in some views is decided by the others; the winning plane is refined to sub-plane precision
with a parabola, and each pixel takes the family that matched better.

A pixel is kept when the fused correlation is high, at least ``min_views`` neighbours match
at the chosen depth, its window is textured and fully seen, and the minimum lies inside the
swept range (not at its far end: sky). Each kept pixel carries a relative 1-sigma uncertainty
from its parallax (how far it moves per unit inverse depth in the widest neighbour) and the
sweep's resolution. :func:`geometric_agreement` then checks a frame's depth against a
neighbour's own (``sfmap_tools.depth.densify`` requires that of several neighbours). The sweep
streams plane by plane: no cost volume is held, memory is a few working-size images per
neighbour.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from sfmap_format import Camera

__all__ = ["SweepResult", "SweepSettings", "View", "geometric_agreement", "plane_sweep",
           "sweep_travel", "working_camera", "working_view"]


#: Normal of fronto-parallel planes (their offset is the depth z).
FRONTO = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class SweepSettings:
    """Parameters of :func:`plane_sweep` (defaults tuned on KITTI 06 against stereo)."""

    #: Side of the ZNCC window at working resolution, pixels (odd).
    window: int = 7
    #: Planes are spaced so that no neighbour pixel moves more than this between two planes.
    plane_step_px: float = 1.0
    min_planes: int = 24
    max_planes: int = 128
    #: Cap of the ground-aligned family (``plane_sweep(ground=...)``).
    max_ground_planes: int = 48
    #: Fused correlation a kept pixel needs (1 is a perfect match).
    min_zncc: float = 0.6
    #: Grey-level standard deviation (0..255) a window needs to be matched at all.
    min_texture: float = 3.0
    #: Neighbours that must match at the chosen depth (fewer when fewer exist). One: the
    #: geometric check that follows (a neighbour's own sweep agreeing) is the second view;
    #: asking two to match as well cost cells on every benchmark set at no gain in accuracy.
    min_views: int = 1
    #: 1-sigma precision of a match, working pixels: with the pixel's parallax (how far it
    #: moves per unit inverse depth in the widest neighbour) it bounds the depth's precision.
    match_precision_px: float = 1.0
    #: Pixels whose relative depth uncertainty exceeds this are dropped.
    max_sigma: float = 0.08


@dataclass(frozen=True)
class View:
    """A frame resampled for matching: grey float32 pinhole image (0 where it has no
    source), where it has a source (``support``, 1 or 0), its K and its pose.

    Invalid pixels are zeros with a support mask, never NaN: OpenCV's box filter keeps
    running sums, so a single NaN would spoil the rest of its row and column."""

    image: NDArray[np.float32]
    support: NDArray[np.uint8]
    K: NDArray[np.float64]
    T_world_cam: NDArray[np.float64]

    @property
    def shape(self) -> tuple[int, int]:
        return self.image.shape[0], self.image.shape[1]


class _Posed(Protocol):
    """What plane geometry needs of a view: intrinsics, pose and size (rows, columns)."""

    K: NDArray[np.float64]
    T_world_cam: NDArray[np.float64]

    @property
    def shape(self) -> tuple[int, int]: ...


@dataclass(frozen=True)
class _Pinhole:
    """A posed pinhole without pixels (:func:`sweep_travel` before any image is read)."""

    K: NDArray[np.float64]
    T_world_cam: NDArray[np.float64]
    shape: tuple[int, int]


@dataclass(frozen=True)
class SweepResult:
    """Depth (z, NaN invalid) and relative 1-sigma uncertainty at working resolution."""

    depth: NDArray[np.float64]
    sigma: NDArray[np.float64]
    camera: Camera
    planes: int

    @property
    def valid_fraction(self) -> float:
        return float(np.isfinite(self.depth).mean())

    def points(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Camera-frame points (M, 3) of the valid pixels and their relative sigmas (M,)."""
        v, u = np.nonzero(np.isfinite(self.depth))
        return _backproject(self, u, v, self.depth[v, u]), self.sigma[v, u]


def working_camera(camera: Camera, width: int) -> Camera:
    """The distortion-free pinhole of ``camera``'s view at most ``width`` pixels wide."""
    scale = min(1.0, width / camera.width)
    w, h = max(round(camera.width * scale), 8), max(round(camera.height * scale), 8)
    return camera.ideal_pinhole().scaled(f"{camera.camera_id}-sweep", w, h)


def working_view(gray: NDArray[np.uint8], camera: Camera, T_world_cam: NDArray[np.float64],
                 width: int) -> View:
    """``gray`` (the frame's full-size grey image) as a pinhole view for :func:`plane_sweep`,
    at most ``width`` pixels wide.

    Distorted models are resampled through their projection; pixels with no source (outside
    the image or behind a fisheye's field of view) are left out of ``support`` and never
    match."""
    target = working_camera(camera, width)
    source = np.asarray(gray, np.float32)
    if not camera.is_distorted:
        image = cv2.resize(source, (target.width, target.height), interpolation=cv2.INTER_AREA)
    else:
        (fx, fy), (cx, cy) = target.focal, target.principal_point
        u, v = np.meshgrid(np.arange(target.width), np.arange(target.height))
        rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u, float)], -1)
        pixels, ok = camera.project(rays.reshape(-1, 3))
        pixels[~ok] = -1e6
        maps = pixels.reshape(target.height, target.width, 2).astype(np.float32)
        factor = camera.width / target.width  # anti-alias before point sampling
        if factor > 1.5:
            source = cv2.GaussianBlur(source, (0, 0), 0.5 * factor)
        image = cv2.remap(source, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    support = np.isfinite(image).astype(np.uint8)
    return View(image=np.nan_to_num(image, nan=0.0), support=support, K=target.K,
                T_world_cam=np.asarray(T_world_cam, np.float64))


def _box(image: NDArray[np.float32], window: int) -> NDArray[np.float32]:
    return cv2.boxFilter(image, -1, (window, window), borderType=cv2.BORDER_REPLICATE)


def _homographies(reference: _Posed, neighbour: _Posed, inverse_offsets: NDArray[np.float64],
                  normal: NDArray[np.float64] = FRONTO) -> NDArray[np.float64]:
    """(P, 3, 3) maps from reference pixels to neighbour pixels, one per plane
    ``normal . X = 1 / inverse_offset`` (reference camera frame)."""
    T = np.linalg.inv(neighbour.T_world_cam) @ reference.T_world_cam
    R, t = T[:3, :3], T[:3, 3]
    K_inv = np.linalg.inv(reference.K)
    return np.stack([neighbour.K @ (R + np.outer(t, normal) * d) @ K_inv
                     for d in inverse_offsets])


def _travel(reference: _Posed, neighbour: _Posed, u: NDArray[np.float64], v: NDArray[np.float64],
            low: float, high: float, normal: NDArray[np.float64] = FRONTO
            ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """How far reference pixels ``(u, v)`` move in the neighbour between the planes of
    inverse offsets ``low`` and ``high``, and where they land on the first, (2, M)."""
    pixels = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    ends = _homographies(reference, neighbour, np.array([low, high]), normal) @ pixels
    with np.errstate(divide="ignore", invalid="ignore"):
        ends = ends[:, :2] / ends[:, 2:3]
        return np.linalg.norm(ends[1] - ends[0], axis=0), ends[0]


def _parallax(reference: View, neighbours: list[View], low: float, high: float
              ) -> NDArray[np.float64]:
    """Per reference pixel, the largest distance (pixels) it moves per unit inverse depth in
    any neighbour: small near the epipole of forward motion, where depth is ill-posed."""
    h, w = reference.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    best = np.zeros(u.size)
    for neighbour in neighbours:
        best = np.fmax(best, _travel(reference, neighbour, u, v, low, high)[0] / (high - low))
    return best.reshape(h, w)


def _lattice_travel(reference: _Posed, neighbours: Sequence[_Posed], near: float,
                    far: float, normal: NDArray[np.float64] = FRONTO) -> NDArray[np.float64]:
    """How far (pixels) each of a 9x7 lattice of reference pixels moves over the family's
    whole range in the neighbour where it moves most, for the pixels some neighbour sees on
    the first plane (an empty array when none does)."""
    h, w = reference.shape
    u, v = np.meshgrid(np.linspace(0, w - 1, 9), np.linspace(0, h - 1, 7))
    travel = np.full(u.size, -np.inf)
    for neighbour in neighbours:
        shift, start = _travel(reference, neighbour, u, v, 1 / far, 1 / near, normal)
        seen = (start[0] >= 0) & (start[0] < w) & (start[1] >= 0) & (start[1] < h) \
            & np.isfinite(shift)
        travel = np.where(seen, np.fmax(travel, shift), travel)
    return travel[np.isfinite(travel)]


def sweep_travel(reference: Camera, T_reference: NDArray[np.float64],
                 neighbours: Sequence[tuple[Camera, NDArray[np.float64]]], near: float,
                 far: float) -> float:
    """How far (pixels of these cameras) the median reference pixel moves in its widest
    neighbour between the fronto-parallel planes at ``far`` and ``near``: the planes a sweep
    needs for one pixel per plane where most pixels are (the median, not the largest: under
    forward motion the image's edges move much more than the rest). It grows linearly with
    the working resolution, so a caller can choose a resolution whose sweep its plane budget
    resolves before any image is read; 0 when no neighbour sees the reference."""
    def posed(camera: Camera, T: NDArray[np.float64]) -> _Pinhole:
        return _Pinhole(K=camera.K, T_world_cam=np.asarray(T, np.float64),
                        shape=(camera.height, camera.width))
    travel = _lattice_travel(posed(reference, T_reference),
                             [posed(c, T) for c, T in neighbours], near, far)
    return float(np.median(travel)) if travel.size else 0.0


def _plane_count(reference: View, neighbours: list[View], near: float, far: float,
                 normal: NDArray[np.float64], settings: SweepSettings, cap: int) -> int:
    """Planes so that consecutive ones move no neighbour pixel more than ``plane_step_px``."""
    travel = _lattice_travel(reference, neighbours, near, far, normal)
    largest = float(travel.max()) if travel.size else 0.0
    planes = int(np.ceil(largest / settings.plane_step_px)) + 1
    return int(np.clip(planes, settings.min_planes, cap))


class _Winner:
    """Running minimum over planes of a cost image, with the costs on either side of it."""

    def __init__(self, shape: tuple[int, int]) -> None:
        self.cost = np.full(shape, np.inf, np.float32)
        self.index = np.full(shape, -1, np.int32)
        self.before = np.full(shape, np.nan, np.float32)
        self.after = np.full(shape, np.nan, np.float32)
        self._previous = np.full(shape, np.nan, np.float32)

    def update(self, k: int, cost: NDArray[np.float32]) -> NDArray[np.bool_]:
        """Take plane k's costs into account; returns where plane k is the new minimum."""
        np.copyto(self.after, cost, where=self.index == k - 1)
        better = cost < self.cost
        np.copyto(self.before, self._previous, where=better)
        np.copyto(self.cost, cost, where=better)
        np.copyto(self.after, np.float32(np.nan), where=better)
        self.index[better] = k
        self._previous = cost
        return better

    def refined(self) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """Sub-plane index of the minimum and where it is a proper, curved minimum."""
        a, b, c = (x.astype(np.float64) for x in (self.before, self.cost, self.after))
        curvature = a - 2 * b + c
        proper = np.isfinite(curvature) & (curvature > 1e-6)
        with np.errstate(divide="ignore", invalid="ignore"):
            offset = np.where(proper, 0.5 * (a - c) / curvature, 0.0)
        return self.index + np.clip(offset, -0.5, 0.5), proper


def _mean_of_smallest(costs: NDArray[np.float32], count: int) -> NDArray[np.float32]:
    """Mean of the ``count`` smallest of each pixel's costs (n, H, W): an insertion network of
    element-wise minima, much faster than sorting along a short first axis."""
    smallest = [np.full(costs.shape[1:], np.inf, np.float32) for _ in range(count)]
    for cost in costs:
        carried = cost
        for i in range(count):
            low = np.minimum(smallest[i], carried)
            carried = np.maximum(smallest[i], carried)
            smallest[i] = low
    return sum(smallest[1:], smallest[0]) / np.float32(count)


def plane_sweep(reference: View, neighbours: list[View], near: float, far: float,
                settings: SweepSettings = SweepSettings(),
                ground: tuple[NDArray[np.float64], float, float] | None = None) -> SweepResult:
    """Depth of ``reference`` between ``near`` and ``far`` (its z, map units) from neighbours.

    ``ground`` adds a second family of planes, ``(normal, nearest, farthest)``: planes
    ``normal . X = d`` (``normal`` a unit vector in the reference camera pointing at the
    ground, ``d`` its distance from the camera between ``nearest`` and ``farthest``). A road
    or floor seen at a grazing angle matches only on such planes; each pixel takes the family
    whose best plane matches better."""
    if not neighbours:
        raise ValueError("plane sweep needs at least one neighbour")
    if not 0 < near < far:
        raise ValueError(f"depth range must satisfy 0 < near < far, got {near}, {far}")
    h, w = reference.shape
    window = settings.window
    ref = reference.image
    ref_mean = _box(ref, window)
    ref_var = np.maximum(_box(ref * ref, window) - ref_mean ** 2, 0)
    whole = cv2.erode(reference.support, cv2.getStructuringElement(cv2.MORPH_RECT,
                                                                    (window, window))) > 0
    textured = (ref_var >= settings.min_texture ** 2) & whole
    stats = (ref, ref_mean, ref_var)
    families = [(FRONTO, near, far, settings.max_planes)]
    if ground is not None:
        families.append((np.asarray(ground[0], np.float64), ground[1], ground[2],
                         settings.max_ground_planes))
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    K_inv = np.linalg.inv(reference.K)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ K_inv.T  # z = 1
    best_cost = np.full((h, w), np.inf)
    estimate = np.full((h, w), np.nan)
    step = np.full((h, w), np.nan)
    at_best = np.full((len(neighbours), h, w), 2.0, np.float32)
    planes = 0
    for normal, nearest, farthest, cap in families:
        count = _plane_count(reference, neighbours, nearest, farthest, normal, settings, cap)
        offsets = np.linspace(1 / farthest, 1 / nearest, count)  # index 0: the far end
        winner, costs = _sweep_family(reference, neighbours, normal, offsets, stats, window)
        index, proper = winner.refined()
        facing = rays @ normal  # 1 for fronto-parallel planes; <= 0 never meets the plane
        usable = proper & (winner.index > 0) & (winner.index < count - 1) & (facing > 1e-3)
        better = usable & (winner.cost < best_cost)
        family_step = (offsets[1] - offsets[0]) * facing
        np.copyto(best_cost, winner.cost, where=better)
        np.copyto(estimate, (offsets[0] + index * (offsets[1] - offsets[0])) * facing,
                  where=better)
        np.copyto(step, family_step, where=better)
        np.copyto(at_best, costs, where=better[None])
        planes += count
    parallax = _parallax(reference, neighbours, 1 / far, 1 / near)
    return _decide(estimate, best_cost, at_best, step, textured, parallax, settings,
                   reference, planes)


def _lands_inside(H: NDArray[np.float64], width: int, height: int,
                  target: tuple[int, int]) -> NDArray[np.bool_]:
    """For each homography of ``H`` (P, 3, 3), whether every reference pixel maps inside the
    target image (its corners do, in front: a homography keeps straight lines, so the
    image's convex outline maps to its hull)."""
    corners = np.array([[0, 0, 1], [width - 1, 0, 1], [0, height - 1, 1],
                        [width - 1, height - 1, 1]], np.float64)
    mapped = np.einsum("pij,cj->pci", H, corners)
    z = mapped[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = mapped[..., 0] / z, mapped[..., 1] / z
    inside = (z > 0) & (x >= 0) & (x <= target[1] - 1) & (y >= 0) & (y <= target[0] - 1)
    return inside.all(axis=1)


def _sweep_family(reference: View, neighbours: list[View], normal: NDArray[np.float64],
                  offsets: NDArray[np.float64],
                  stats: tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]],
                  window: int) -> tuple[_Winner, NDArray[np.float32]]:
    """The fused best plane of one family per pixel and each neighbour's cost at it."""
    ref, ref_mean, ref_var = stats
    with np.errstate(divide="ignore"):
        ref_scale = np.where(ref_var > 1e-6, 1 / np.sqrt(ref_var), 0).astype(np.float32)
    h, w = reference.shape
    erode = cv2.getStructuringElement(cv2.MORPH_RECT, (window, window))
    homographies = [_homographies(reference, n, offsets, normal) for n in neighbours]
    # planes on which a neighbour with a source everywhere covers the whole reference view
    covering = [_lands_inside(H, w, h, n.shape) if n.support.all()
                else np.zeros(len(offsets), bool)
                for H, n in zip(homographies, neighbours, strict=True)]
    fused = _Winner((h, w))
    at_best = np.full((len(neighbours), h, w), 2.0, np.float32)
    keep_best = max(1, (len(neighbours) + 1) // 2)
    costs = np.empty((len(neighbours), h, w), np.float32)
    for k in range(len(offsets)):
        for j, neighbour in enumerate(neighbours):
            H = homographies[j][k]
            warped = cv2.warpPerspective(neighbour.image, H, (w, h),
                                         flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            mean = _box(warped, window)
            var = _box(warped * warped, window) - mean * mean
            cross = _box(ref * warped, window) - ref_mean * mean
            zncc = cross * ref_scale / np.sqrt(np.maximum(var, np.float32(1e-6)))
            if covering[j][k]:
                np.subtract(np.float32(1), zncc, out=costs[j])
            else:  # 2 (no match) unless the whole window has a source (np.where: 10x slower)
                support = cv2.warpPerspective(neighbour.support, H, (w, h),
                                              flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)
                unseen = np.float32(2) * (1 - cv2.erode(support, erode))
                np.maximum(np.float32(1) - zncc, unseen, out=costs[j])
        better = fused.update(k, _mean_of_smallest(costs, keep_best))
        np.copyto(at_best, costs, where=better[None])
    return fused, at_best


def _decide(estimate: NDArray[np.float64], cost: NDArray[np.float64],
            at_best: NDArray[np.float32], step: NDArray[np.float64],
            textured: NDArray[np.bool_], parallax: NDArray[np.float64],
            settings: SweepSettings, reference: View, planes: int) -> SweepResult:
    """Depth and sigma where the best plane (``estimate``: inverse depth) matches well in the
    fused cost and in enough neighbours, and its depth is precise enough."""
    agreeing = (1 - at_best >= settings.min_zncc).sum(axis=0)
    good = textured & np.isfinite(estimate) & (1 - cost >= settings.min_zncc)
    good &= agreeing >= min(settings.min_views, len(at_best))
    with np.errstate(invalid="ignore", divide="ignore"):
        sigma = np.hypot(settings.match_precision_px / parallax, step / 4) / estimate
    good &= np.isfinite(sigma) & (sigma <= settings.max_sigma) & (estimate > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(good, 1 / estimate, np.nan)
    h, w = reference.shape
    K = reference.K
    camera = Camera.pinhole("sweep", w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    return SweepResult(depth=depth, sigma=np.where(good, sigma, np.nan), camera=camera,
                       planes=planes)


def geometric_agreement(reference: SweepResult, T_world_reference: NDArray[np.float64],
                        other: SweepResult, T_world_other: NDArray[np.float64],
                        max_px: float = 1.0, max_relative: float = 0.02) -> NDArray[np.bool_]:
    """Where ``reference``'s depth is confirmed by ``other``'s independent estimate: a pixel's
    3-D point, projected into the other frame, lands on a pixel whose own depth, carried back,
    reprojects within ``max_px`` of where it started at a depth within ``max_relative`` (the
    forward-backward check of COLMAP's and ACMM's depth-map filtering)."""
    ok = np.zeros(reference.depth.shape, bool)
    v, u = np.nonzero(np.isfinite(reference.depth))
    if len(u) == 0:
        return ok
    T = np.linalg.inv(T_world_other) @ T_world_reference
    points = _backproject(reference, u, v, reference.depth[v, u])
    in_other = points @ T[:3, :3].T + T[:3, 3]
    (fx, fy), (cx, cy) = other.camera.focal, other.camera.principal_point
    with np.errstate(divide="ignore", invalid="ignore"):
        uo = np.rint(fx * in_other[:, 0] / in_other[:, 2] + cx)
        vo = np.rint(fy * in_other[:, 1] / in_other[:, 2] + cy)
    h, w = other.depth.shape
    inside = (in_other[:, 2] > 0) & (uo >= 0) & (uo < w) & (vo >= 0) & (vo < h)
    uo, vo = uo[inside].astype(np.intp), vo[inside].astype(np.intp)
    z_other = other.depth[vo, uo]
    known = np.isfinite(z_other)
    back = _backproject(other, uo[known], vo[known], z_other[known])
    back = (back - T[:3, 3]) @ T[:3, :3]  # into the reference frame: R^T (x - t)
    (rfx, rfy), (rcx, rcy) = reference.camera.focal, reference.camera.principal_point
    index = np.flatnonzero(inside)[known]
    with np.errstate(divide="ignore", invalid="ignore"):
        du = rfx * back[:, 0] / back[:, 2] + rcx - u[index]
        dv = rfy * back[:, 1] / back[:, 2] + rcy - v[index]
        relative = np.abs(back[:, 2] - points[index, 2]) / points[index, 2]
    good = (np.hypot(du, dv) <= max_px) & (relative <= max_relative)
    ok[v[index[good]], u[index[good]]] = True
    return ok


def _backproject(result: SweepResult, u: NDArray[np.generic], v: NDArray[np.generic],
                 z: NDArray[np.float64]) -> NDArray[np.float64]:
    (fx, fy), (cx, cy) = result.camera.focal, result.camera.principal_point
    return np.column_stack([(u - cx) / fx * z, (v - cy) / fy * z, z])
