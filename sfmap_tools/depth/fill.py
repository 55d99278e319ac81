"""Fill the depth cells a frame's own sweep left empty from its neighbours' cells.

The plane sweep keeps a pixel only where its best plane wins and two neighbours confirm it;
across the 10-40 degree baselines of a photo set that leaves surfaces which the neighbours
did measure empty in this frame (a window that slants away, an occluder in one view). As MVS
pipelines render their fused model back into each view, every empty cell here takes the
cells of its neighbours that land in it, nearest surface first, when:

- at least ``agreeing`` neighbours carry a depth within ``agreement`` (relative) of their
  median, from cells inside a surface (whose own neighbours lie within ``agreement``);
- the frame's own image confirms that depth: the grey window around the cell, placed at that
  depth (fronto-parallel), correlates with an agreeing neighbour's image at ``min_zncc`` or
  better, by ``peak_margin`` better than at the depths ``agreement`` nearer and farther,
  while that neighbour sees the window move at least ``min_motion_px`` between those two
  depths. The correlation is ZNCC weighted bilaterally, as PatchMatch MVS weighs it: pixels
  of the window's centre grey level count most, so a window across a depth edge measures
  the centre's surface, and a window of sky beside a roof has no texture. A background
  surface that a neighbour sees where this frame sees a foreground one fails here; so does a
  neighbour too close to tell depths apart, and a surface so oblique that the correlation
  barely changes with depth (the far road of a drive). This check, not the number of
  neighbours, is what keeps wrong cells out: one agreeing neighbour (the default) adds cells
  at the same error rate as two on the sets with a reference (benchmarks/RESULTS.md).

Then the cells with a depth grow into the empty cells beside them, as PatchMatch
propagates: for ``grow_rounds`` rounds an empty cell tries the depth of each valid
4-neighbour and keeps the one that ``grow_confirming`` neighbours' images confirm best (the
same check, no carried cell needed). This reaches the surfaces that no neighbour's sweep
measured either.

Works on the stored grids, so it runs after every frame's sweep (``sfmap densify``'s second
pass) and needs only a frame's neighbours at a time.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from sfmap_format import Camera

from .grids import image_rays, pixel_rays
from .planesweep import View

__all__ = ["FillSettings", "FilledGrid", "GridDepth", "fill_from_neighbours"]


@dataclass(frozen=True)
class FillSettings:
    """How empty cells are filled from neighbours (see the module docstring)."""

    #: Neighbours carried in: the nearest frames looking the same way (0: no fill).
    views: int = 16
    #: Largest angle between their viewing directions and the frame's (wider than the
    #: sweep's neighbours: a cell is carried, not window-matched, across the angle).
    max_view_angle_deg: float = 60.0
    #: Neighbours whose carried depth must agree (within ``agreement``, relative, of their
    #: median; also the surface test of a carried cell and the depth step of the peak test).
    agreeing: int = 1
    agreement: float = 0.08
    #: Correlation (1 is a perfect match) the frame's window needs with a neighbour's, and
    #: by how much it must beat the correlations at the depths ``agreement`` nearer and farther.
    min_zncc: float = 0.6
    peak_margin: float = 0.1
    #: Grey levels (0..255) of the bilateral weights: a pixel that far from the window's
    #: centre value weighs exp(-1/2) of it.
    bilateral_sigma: float = 12.0
    #: ZNCC window, working pixels (odd), at ``oversample`` working pixels per cell.
    window: int = 7
    oversample: int = 4
    #: Grey-level standard deviation (0..255) the frame's window needs.
    min_texture: float = 3.0
    #: Working pixels a confirming neighbour must see the window move between the depths
    #: ``agreement`` nearer and farther.
    min_motion_px: float = 2.0
    #: Rounds of growth from the cells with a depth into their empty 4-neighbours (0: none),
    #: and the neighbours' images that must confirm a grown cell (no neighbour measured it).
    grow_rounds: int = 4
    grow_confirming: int = 2


@dataclass(frozen=True)
class GridDepth:
    """A frame's stored depth as the fill reads it: z per cell (NaN invalid) with relative
    sigmas, the grid's camera and the frame's pose (``T_world_cam``)."""

    depth: NDArray[np.float64]
    sigma: NDArray[np.float64]
    camera: Camera
    T_world_cam: NDArray[np.float64]


@dataclass(frozen=True)
class FilledGrid:
    """The frame's grid after the fill, which cells it added, and which of those grew from
    the frame's own cells (no neighbour's cell landed in them)."""

    depth: NDArray[np.float64]
    sigma: NDArray[np.float64]
    filled: NDArray[np.bool_]
    grown: NDArray[np.bool_]


def _smooth(depth: NDArray[np.float64], tolerance: float) -> NDArray[np.bool_]:
    """Cells whose valid 4-neighbours all lie within ``tolerance`` (relative) of their
    depth: inside a surface, not on a depth edge."""
    padded = np.pad(depth, 1, constant_values=np.nan)
    centre = padded[1:-1, 1:-1]
    ok = np.ones(depth.shape, bool)
    for shifted in (padded[:-2, 1:-1], padded[2:, 1:-1], padded[1:-1, :-2], padded[1:-1, 2:]):
        with np.errstate(invalid="ignore"):
            ok &= ~(np.abs(shifted - centre) > tolerance * centre)
    return ok


def _carried(target: GridDepth, source: GridDepth, tolerance: float
             ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``source``'s valid cells inside a surface (:func:`_smooth`) lifted to 3-D and
    projected into ``target``'s grid: per cell the nearest one's z in the target camera and
    its sigma (NaN where none lands). A cell on a depth edge is left out: its median depth
    sits on its centre's ray, which may see the other side of the edge."""
    h, w = target.depth.shape
    depth, sigma = np.full(h * w, np.nan), np.full(h * w, np.nan)
    rays = image_rays(source.camera)
    valid = np.isfinite(source.depth) & np.isfinite(rays).all(axis=-1)
    valid &= _smooth(source.depth, tolerance)
    if not valid.any():
        return depth.reshape(h, w), sigma.reshape(h, w)
    points = np.column_stack([rays[valid], np.ones(int(valid.sum()))]) * source.depth[valid,
                                                                                     None]
    cell_sigma = source.sigma[valid]
    T = np.linalg.inv(target.T_world_cam) @ source.T_world_cam
    in_target = points @ T[:3, :3].T + T[:3, 3]
    front = in_target[:, 2] > 0
    pixels, ok = target.camera.project(in_target[front])
    u, v = np.rint(pixels[:, 0]), np.rint(pixels[:, 1])
    ok &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
    cells = (v[ok] * w + u[ok]).astype(np.intp)
    z, s = in_target[front, 2][ok], cell_sigma[front][ok]
    order = np.lexsort((z, cells))  # by cell, nearest first
    cells, first = np.unique(cells[order], return_index=True)
    depth[cells], sigma[cells] = z[order][first], s[order][first]
    return depth.reshape(h, w), sigma.reshape(h, w)


def _nanmedian(stack: NDArray[np.float64]) -> NDArray[np.float64]:
    """Median over the first axis ignoring NaN; NaN where a cell has no value at all."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN cells
        return np.nanmedian(stack, axis=0)


def _windows(centres: NDArray[np.float64], window: int) -> NDArray[np.float64]:
    """Working-pixel coordinates (M, window**2, 2) of the windows around ``centres``."""
    r = window // 2
    du, dv = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1))
    offsets = np.column_stack([du.ravel(), dv.ravel()]).astype(np.float64)
    return centres[:, None, :] + offsets[None]


def _sample(view: View, pixels: NDArray[np.float64]) -> tuple[NDArray[np.float32],
                                                            NDArray[np.bool_]]:
    """Grey values at ``pixels`` (M, K, 2) and whether the whole window has a source."""
    map_u = np.nan_to_num(pixels[..., 0], nan=-1e6).astype(np.float32)
    map_v = np.nan_to_num(pixels[..., 1], nan=-1e6).astype(np.float32)
    values = cv2.remap(view.image, map_u, map_v, cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    support = cv2.remap(view.support.astype(np.float32), map_u, map_v, cv2.INTER_NEAREST,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return values, (support > 0).all(axis=1)


def _bilateral_weights(reference: NDArray[np.float32], sigma: float) -> NDArray[np.float32]:
    """Per window (M, K) weights summing to 1: a pixel counts by how close its grey level is
    to the window's centre pixel's."""
    centre = reference[:, reference.shape[1] // 2, None]
    weights = np.exp(-0.5 * ((reference - centre) / sigma) ** 2)
    return (weights / weights.sum(axis=1, keepdims=True)).astype(np.float32)


def _weighted_spread(values: NDArray[np.float32], weights: NDArray[np.float32]
                     ) -> NDArray[np.float32]:
    """``values`` less their weighted mean per window."""
    return values - (weights * values).sum(axis=1, keepdims=True)


def _zncc(a: NDArray[np.float32], b: NDArray[np.float32], weights: NDArray[np.float32]
          ) -> NDArray[np.float64]:
    """Weighted ZNCC of windows ``a`` and ``b`` (M, K); NaN where either is flat."""
    a, b = _weighted_spread(a, weights), _weighted_spread(b, weights)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (weights * a * b).sum(axis=1) / np.sqrt((weights * a * a).sum(axis=1)
                                                       * (weights * b * b).sum(axis=1))


def _correlation(reference: NDArray[np.float32], weights: NDArray[np.float32],
                 rays: NDArray[np.float64], origin: NDArray[np.float64],
                 z: NDArray[np.float64], view: View
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Weighted ZNCC of the frame's windows with ``view``'s, the windows placed
    fronto-parallel at depth ``z`` (M,), and the view's pixel (M, 2) of each window's centre
    (NaN where a window leaves the view or passes behind it). ``rays`` (M, K, 3) are the
    windows' rays of unit depth and ``origin`` the frame's centre, both in the view's
    homogeneous pixels (through its K and rotation), so a depth costs one multiply."""
    projected = rays * z[:, None, None].astype(np.float32) + origin
    with np.errstate(invalid="ignore", divide="ignore"):
        pixels = projected[..., :2] / projected[..., 2:3]
    pixels[projected[..., 2] <= 0] = np.nan
    values, inside = _sample(view, pixels)
    score = np.where(inside, _zncc(reference, values, weights), np.nan)
    return score, pixels[:, pixels.shape[1] // 2]


def _support(target: GridDepth, image: View, cells: tuple[NDArray[np.intp], NDArray[np.intp]],
             z: NDArray[np.float64], sources: Sequence[tuple[View, NDArray[np.bool_]]],
             settings: FillSettings) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """How many of ``sources`` (a view and the candidates it may confirm) confirm each
    candidate cell (rows, columns) at depth ``z``, and its best such correlation (NaN where
    none does). A view confirms where the frame's textured window correlates with it at
    ``min_zncc``, by ``peak_margin`` better than at the depths ``agreement`` nearer and
    farther, and it sees the window move at least ``min_motion_px`` between those two (a view
    with little parallax correlates at any depth and confirms nothing)."""
    v, u = cells
    cell_rays = pixel_rays(np.column_stack([u, v]), target.camera)
    centres = np.column_stack([cell_rays, np.ones(len(u))]) @ image.K.T
    pixels = _windows(centres[:, :2], settings.window)
    reference, whole = _sample(image, pixels)
    weights = _bilateral_weights(reference, settings.bilateral_sigma)
    texture = np.sqrt((weights * _weighted_spread(reference, weights) ** 2).sum(axis=1))
    keep = whole & (texture >= settings.min_texture)
    window_rays = (np.concatenate([pixels, np.ones(pixels.shape[:2] + (1,))], -1)
                   @ np.linalg.inv(image.K).T).astype(np.float32)
    step = 1 + settings.agreement
    count = np.zeros(len(u), np.intp)
    best = np.full(len(u), np.nan)
    for view, allowed in sources:
        tried = np.flatnonzero(allowed & keep)
        if not len(tried):
            continue

        T = np.linalg.inv(view.T_world_cam) @ image.T_world_cam
        # float32: a thousandth of a pixel is all the windows need, at half the memory traffic
        rays = window_rays[tried] @ (view.K @ T[:3, :3]).T.astype(np.float32)
        origin = (view.K @ T[:3, 3]).astype(np.float32)

        def correlation(at: NDArray[np.intp], depth: NDArray[np.float64]
                        ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
            return _correlation(reference[tried[at]], weights[tried[at]], rays[at], origin,
                                depth, view)

        everyone = np.arange(len(tried))
        score, _ = correlation(everyone, z[tried])
        with np.errstate(invalid="ignore"):
            high = np.flatnonzero(score >= settings.min_zncc)
        if not len(high):
            continue
        # only the cells that correlate well enough are worth the two other depths
        nearer, near_pixel = correlation(high, z[tried[high]] / step)
        farther, far_pixel = correlation(high, z[tried[high]] * step)
        tried, score = tried[high], score[high]
        motion = np.linalg.norm(near_pixel - far_pixel, axis=1)
        with np.errstate(invalid="ignore"):  # a window off the view does not beat ``score``
            beaten = np.fmax(nearer, farther) + settings.peak_margin >= score
        confirmed = ~beaten & (motion >= settings.min_motion_px)
        confirms = tried[confirmed]
        count[confirms] += 1
        best[confirms] = np.fmax(best[confirms], score[confirmed])
    return count, best


_STEPS = ((-1, 0), (1, 0), (0, -1), (0, 1))


def _shifted(grid: NDArray[np.float64], dv: int, du: int) -> NDArray[np.float64]:
    """``grid`` moved so that each cell holds its neighbour at (+dv, +du) (NaN off the grid)."""
    h, w = grid.shape
    padded = np.pad(grid, 1, constant_values=np.nan)
    return padded[1 + dv:1 + dv + h, 1 + du:1 + du + w]


def _grown(depth: NDArray[np.float64], sigma: NDArray[np.float64], target: GridDepth,
           image: View, views: Sequence[View], settings: FillSettings
           ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``depth`` and ``sigma`` grown, up to ``grow_rounds`` times, into the empty cells beside
    the valid ones: a cell tries each valid 4-neighbour's depth and takes the one most of
    ``views`` (at least ``grow_confirming``) confirm, the best correlated among those, with
    that neighbour's sigma but at least half of ``agreement``: the check brackets the depth
    only within ``agreement``."""
    for _ in range(settings.grow_rounds):
        empty = ~np.isfinite(depth)
        tries = [(_shifted(depth, dv, du), _shifted(sigma, dv, du)) for dv, du in _STEPS]
        found = [np.nonzero(empty & np.isfinite(z)) for z, _ in tries]
        rows = np.concatenate([r for r, _ in found])
        if not len(rows):
            break
        cols = np.concatenate([c for _, c in found])
        z = np.concatenate([d[cells] for (d, _), cells in zip(tries, found)])
        s = np.concatenate([g[cells] for (_, g), cells in zip(tries, found)])
        anywhere = np.ones(len(rows), bool)
        count, score = _support(target, image, (rows, cols), z,
                                [(view, anywhere) for view in views], settings)
        good = np.flatnonzero(count >= settings.grow_confirming)
        if not len(good):
            break
        # per cell the candidate most views confirm, then the best correlated
        key = rows * depth.shape[1] + cols
        order = good[np.lexsort((-score[good], -count[good], key[good]))]
        _, first = np.unique(key[order], return_index=True)
        chosen = order[first]
        depth, sigma = depth.copy(), sigma.copy()
        depth[rows[chosen], cols[chosen]] = z[chosen]
        sigma[rows[chosen], cols[chosen]] = np.maximum(s[chosen], settings.agreement / 2)
    return depth, sigma


def fill_from_neighbours(target: GridDepth, image: View,
                         neighbours: Sequence[tuple[GridDepth, View]],
                         settings: FillSettings = FillSettings()) -> FilledGrid:
    """``target`` with its empty cells filled from ``neighbours`` (each a stored grid and its
    frame's image prepared at ``oversample`` working pixels per cell, like ``image``), then
    grown into the cells beside them that the images confirm (:func:`_grown`)."""
    empty = ~np.isfinite(target.depth)
    if not empty.any() or len(neighbours) < settings.agreeing:
        nothing = np.zeros(target.depth.shape, bool)
        return FilledGrid(target.depth, target.sigma, nothing, nothing)
    carried = [_carried(target, grid, settings.agreement) for grid, _ in neighbours]
    depths = np.stack([d for d, _ in carried])
    sigmas = np.stack([s for _, s in carried])
    median = _nanmedian(np.where(empty[None], depths, np.nan))
    with np.errstate(invalid="ignore"):
        agrees = np.abs(depths - median[None]) <= settings.agreement * median[None]
    candidate = empty & (agrees.sum(axis=0) >= settings.agreeing)
    depth, sigma = target.depth, target.sigma
    if candidate.any():
        cells = np.nonzero(candidate)
        sources = [(view, agrees[k][cells]) for k, (_, view) in enumerate(neighbours)]
        count, _ = _support(target, image, cells, median[cells], sources, settings)
        carried_in = np.zeros(target.depth.shape, bool)
        carried_in[cells[0][count > 0], cells[1][count > 0]] = True
        depth = np.where(carried_in, median, depth)
        sigma = np.where(carried_in, _nanmedian(np.where(agrees, sigmas, np.nan)), sigma)
    carried_depth = depth
    if settings.grow_rounds and np.isfinite(depth).any():
        depth, sigma = _grown(depth, sigma, target, image, [view for _, view in neighbours],
                              settings)
    return FilledGrid(depth=depth, sigma=sigma, filled=empty & np.isfinite(depth),
                      grown=np.isfinite(depth) & ~np.isfinite(carried_depth))
