"""Co-visibility of structure frames (SF-Loc, Eq. 13-14), vectorised over many pairs.

``tau(i -> j)`` is the share of frame i's depth-grid cells whose 3-D point (the cell's ray at
its stored depth, in camera i) moved by ``T_j^-1 T_i`` lands inside frame j's view with positive
depth. Frame j's view is its depth grid's camera, whose frustum is the image's; "inside" means
a projected position in ``[-0.5, w - 0.5) x [-0.5, h - 0.5)`` of j's grid (pixel centres at
integers). The co-visibility of a pair is ``min(tau(i -> j), tau(j -> i))``.

Denominator (:class:`Denominator`): ``all`` counts every grid cell of frame i, so a cell
without depth is never co-visible (the paper's definition, whose DROID depth is dense);
``valid`` counts only cells with depth, which suits sparse depth (COLMAP points). Occlusion
(``occlusion_tolerance``): when set, a landing point also needs frame j's own depth at that
cell to be no nearer than ``z / (1 + tolerance)`` (a z-buffer test; a cell of j without depth
does not occlude). Neighbour candidates come from a KD-tree over camera centres
(:func:`neighbour_pairs`), within a radius and an optional heading gate.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from sfmap_format import Camera

__all__ = ["Denominator", "GridPoints", "Neighbours", "covisibility", "grid_points",
           "neighbour_pairs", "tau"]

Array = NDArray[np.float64]


class Denominator(StrEnum):
    all = "all"
    valid = "valid"


@dataclass(frozen=True)
class GridPoints:
    """One frame's depth grid as 3-D points in its camera (NaN rows where invalid)."""

    xyz: NDArray[np.float32]      # (3, h * w): x, y, z rows, contiguous for fast broadcasting
    depth: NDArray[np.float32]    # (h, w), NaN invalid
    K: Array                      # grid intrinsics 3x3
    width: int
    height: int

    @property
    def cells(self) -> int:
        return self.xyz.shape[1]

    @property
    def valid_count(self) -> int:
        return int(np.isfinite(self.depth).sum())


def grid_points(depth_m: NDArray[np.floating], grid: Camera) -> GridPoints:
    """Lift a depth grid (metres, NaN or 0 invalid) through its pinhole camera."""
    depth = np.asarray(depth_m, dtype=np.float32).copy()
    depth[~(depth > 0)] = np.nan
    (fx, fy), (cx, cy) = grid.focal, grid.principal_point
    v, u = np.mgrid[0:grid.height, 0:grid.width].astype(np.float32)
    xyz = np.stack([(u - cx) / fx * depth, (v - cy) / fy * depth, depth]).reshape(3, -1)
    return GridPoints(np.ascontiguousarray(xyz), depth, grid.K, grid.width, grid.height)


def _stack(grids: list[GridPoints]) -> NDArray[np.float32]:
    """Points of the frames as (B, 3, C), or (3, C) when all pairs share one frame."""
    if all(g is grids[0] for g in grids):
        return grids[0].xyz
    cells = max(g.cells for g in grids)
    if all(g.cells == cells for g in grids):
        return np.stack([g.xyz for g in grids])
    P = np.full((len(grids), 3, cells), np.nan, np.float32)
    for k, g in enumerate(grids):
        P[k, :, :g.cells] = g.xyz
    return P


def tau(source: list[GridPoints], target: list[GridPoints], T_target_source: Array,
        denominator: Denominator = Denominator.all,
        occlusion_tolerance: float | None = None) -> Array:
    """``tau(source[k] -> target[k])`` for every k, given ``T_target_source`` (B, 4, 4).

    Points are projected with ``M = K_j R`` and ``m = K_j t`` as one batched (3 x 3) @ (3 x C)
    product per pair, divided in place, and tested against ``[-0.5, w - 0.5)`` and
    ``[-0.5, h - 0.5)`` with z > 0 (NaN cells fail every test).
    """
    count = len(source)
    if count == 0:
        return np.zeros(0)
    T = np.asarray(T_target_source, np.float64)
    K = np.stack([g.K for g in target])
    M = (K @ T[:, :3, :3]).astype(np.float32)
    m = (K @ T[:, :3, 3:]).astype(np.float32)
    p = M @ _stack(source)
    p += m
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.divide(x, z, out=x)
        v = np.divide(y, z, out=y)
    right = np.array([g.width for g in target], np.float32)[:, None] - 0.5
    bottom = np.array([g.height for g in target], np.float32)[:, None] - 0.5
    inside = z > 0
    inside &= u >= -0.5
    inside &= u < right
    inside &= v >= -0.5
    inside &= v < bottom
    if occlusion_tolerance is not None:
        inside &= _not_occluded(target, u, v, z, inside, occlusion_tolerance)
    if denominator == Denominator.all:
        total = np.array([s.cells for s in source], np.float64)
    else:
        total = np.array([max(s.valid_count, 1) for s in source], np.float64)
    return np.count_nonzero(inside, axis=1) / total


def _not_occluded(target: list[GridPoints], u: NDArray[np.float32], v: NDArray[np.float32],
                  z: NDArray[np.float32], inside: NDArray[np.bool_],
                  tolerance: float) -> NDArray[np.bool_]:
    """False where the target's own depth at the landing cell is clearly nearer (z-buffer)."""
    ok = np.ones_like(inside)
    for k, g in enumerate(target):
        rows = np.flatnonzero(inside[k])
        cu = np.clip(np.rint(u[k, rows]).astype(np.int64), 0, g.width - 1)
        cv = np.clip(np.rint(v[k, rows]).astype(np.int64), 0, g.height - 1)
        own = g.depth[cv, cu]
        ok[k, rows] = ~(np.isfinite(own) & (own < z[k, rows] / (1.0 + tolerance)))
    return ok


def covisibility(a: list[GridPoints], b: list[GridPoints], T_world_a: Array, T_world_b: Array,
                 denominator: Denominator = Denominator.all,
                 occlusion_tolerance: float | None = None) -> Array:
    """``min(tau(a -> b), tau(b -> a))`` per pair (the paper's bidirectional co-visibility)."""
    T_b_a = np.linalg.inv(T_world_b) @ T_world_a
    forward = tau(a, b, T_b_a, denominator, occlusion_tolerance)
    backward = tau(b, a, np.linalg.inv(T_b_a), denominator, occlusion_tolerance)
    return np.minimum(forward, backward)


class Neighbours:
    """Frames near a frame: camera centre within ``radius_m`` (KD-tree) and optical axis within
    ``heading_gate_deg`` of its own (None: no gate). Queried one frame at a time, so memory does
    not grow with the neighbour lists of a large map."""

    def __init__(self, T_world_cam: Array, radius_m: float = 20.0,
                 heading_gate_deg: float | None = 90.0) -> None:
        self.centres = np.ascontiguousarray(T_world_cam[:, :3, 3])
        self.axes = np.ascontiguousarray(T_world_cam[:, :3, 2])
        self.tree = cKDTree(self.centres)
        self.radius_m = radius_m
        self.cos_gate = None if heading_gate_deg is None else np.cos(np.radians(heading_gate_deg))

    def of(self, i: int) -> NDArray[np.intp]:
        """Sorted indices of frame i's neighbours (itself excluded)."""
        found = np.asarray(self.tree.query_ball_point(self.centres[i], self.radius_m,
                                                      return_sorted=True), dtype=np.intp)
        found = found[found != i]
        if self.cos_gate is not None and len(found):
            found = found[self.axes[found] @ self.axes[i] >= self.cos_gate]
        return found


def neighbour_pairs(T_world_cam: Array, radius_m: float = 20.0,
                    heading_gate_deg: float | None = 90.0) -> list[NDArray[np.intp]]:
    """:class:`Neighbours` of every frame at once (for small maps and tests)."""
    neighbours = Neighbours(T_world_cam, radius_m, heading_gate_deg)
    return [neighbours.of(i) for i in range(len(T_world_cam))]
