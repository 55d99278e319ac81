"""A map's depth as one coloured point cloud: every valid depth cell lifted into the world
with the image's colour at it, and the cells of several frames that fall in one voxel merged
into one point (what the COLMAP export's ``points3D``, the nerfstudio export's
``sparse_pc.ply`` and the kapture export's ``points3d.txt`` hold). :class:`DepthCells` keeps
every cell (COLMAP's tracks need them); :class:`VoxelSums` keeps only running sums per voxel,
so its memory grows with the voxels, not with the frames."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from sfmap_format import DepthGrid, SfMap

__all__ = ["DepthCells", "VoxelCloud", "VoxelSums", "lifted_cells"]


@dataclass(frozen=True)
class VoxelCloud:
    """One point per occupied voxel, and which point each lifted cell went to."""

    #: (K, 3) world points: the mean of each voxel's cells.
    points: NDArray[np.float64]
    #: (K, 3) RGB: the mean colour of each voxel's cells.
    colours: NDArray[np.uint8]
    #: (M, 3) the lifted cells, (M,) the frame row of each, (M,) the point each went to.
    cells: NDArray[np.float64]
    frames: NDArray[np.intp]
    group: NDArray[np.intp]


@dataclass
class DepthCells:
    """Lifted depth cells of the frames added so far: world points, frame rows, colours."""

    points: list[NDArray[np.float64]] = field(default_factory=list)
    frames: list[NDArray[np.intp]] = field(default_factory=list)
    colours: list[NDArray[np.uint8]] = field(default_factory=list)

    def add(self, sfmap: SfMap, i: int, depth: DepthGrid | None = None) -> None:
        """Frame i's valid depth cells as world points with the image's colour there
        (nothing for a frame without depth); ``depth``: its grid, when the caller has read
        it already."""
        found = lifted_cells(sfmap, i, depth)
        if found is None:
            return
        world, colour = found
        self.points.append(world)
        self.frames.append(np.full(len(world), i, np.intp))
        self.colours.append(colour)

    def merged(self, voxel: float) -> VoxelCloud:
        """The cells merged per voxel of side ``voxel`` (map units)."""
        if not self.points:
            return VoxelCloud(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros((0, 3)),
                              np.zeros(0, np.intp), np.zeros(0, np.intp))
        world = np.concatenate(self.points)
        colours = np.concatenate(self.colours).astype(np.float64)
        keys = np.floor(world / voxel).astype(np.int64)
        _, group, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        group = group.ravel()
        points = np.zeros((len(counts), 3))
        np.add.at(points, group, world)
        summed = np.zeros((len(counts), 3))
        np.add.at(summed, group, colours)
        return VoxelCloud(points=points / counts[:, None],
                          colours=np.rint(summed / counts[:, None]).astype(np.uint8),
                          cells=world, frames=np.concatenate(self.frames), group=group)


def lifted_cells(sfmap: SfMap, i: int, depth: DepthGrid | None = None
                 ) -> tuple[NDArray[np.float64], NDArray[np.uint8]] | None:
    """Frame i's valid depth cells as world points (M, 3) and the image's RGB at each (M, 3);
    None for a frame without depth. ``depth``: its grid, when the caller has read it."""
    depth = sfmap.depth(i) if depth is None else depth
    if depth is None:
        return None
    frame = sfmap.frame(i)
    grid = sfmap.cameras[str(frame.depth_camera_id or frame.camera_id)]
    camera = sfmap.cameras[frame.camera_id]
    v, u = np.nonzero(depth.valid)
    rays = grid.normalised_rays(np.column_stack([u, v]).astype(np.float64))
    z = np.asarray(depth.metres, np.float64)[v, u]
    local = np.column_stack([rays * z[:, None], z])
    pixels, seen = camera.project(local)
    keep = np.isfinite(local).all(axis=1) & seen
    image = sfmap.image(i)
    x = np.clip(np.rint(pixels[keep, 0]).astype(np.intp), 0, image.shape[1] - 1)
    y = np.clip(np.rint(pixels[keep, 1]).astype(np.intp), 0, image.shape[0] - 1)
    colour = image[y, x] if image.ndim == 3 else np.repeat(image[y, x][:, None], 3, axis=1)
    T = np.asarray(frame.T_world_cam, np.float64)
    return local[keep] @ T[:3, :3].T + T[:3, 3], np.asarray(colour, np.uint8).reshape(-1, 3)


class VoxelSums:
    """Running sums of lifted cells per voxel of side ``voxel`` (map units): the merged cloud
    of :meth:`DepthCells.merged` without keeping the cells. Cells wait in a buffer of at
    most ``buffer`` before they are folded into the sums."""

    def __init__(self, voxel: float, buffer: int = 1_000_000) -> None:
        self.voxel = voxel
        self._buffer = buffer
        self._keys = np.zeros((0, 3), np.int64)
        self._sums = np.zeros((0, 3))
        self._colours = np.zeros((0, 3))
        self._counts = np.zeros(0, np.int64)
        self._pending: list[tuple[NDArray[np.float64], NDArray[np.uint8]]] = []
        self._pending_cells = 0

    def add(self, sfmap: SfMap, i: int, depth: DepthGrid | None = None) -> None:
        """Frame i's valid depth cells (see :func:`lifted_cells`)."""
        found = lifted_cells(sfmap, i, depth)
        if found is None or len(found[0]) == 0:
            return
        self._pending.append(found)
        self._pending_cells += len(found[0])
        if self._pending_cells >= self._buffer:
            self._fold()

    def _fold(self) -> None:
        """The buffered cells added to the per-voxel sums."""
        if not self._pending:
            return
        world = np.concatenate([w for w, _ in self._pending])
        colours = np.concatenate([c for _, c in self._pending]).astype(np.float64)
        keys = np.concatenate([self._keys, np.floor(world / self.voxel).astype(np.int64)])
        self._keys, group = np.unique(keys, axis=0, return_inverse=True)
        group = group.ravel()
        old = len(self._counts)
        sums, colour_sums = np.zeros((len(self._keys), 3)), np.zeros((len(self._keys), 3))
        counts = np.zeros(len(self._keys), np.int64)
        np.add.at(sums, group[:old], self._sums)
        np.add.at(colour_sums, group[:old], self._colours)
        np.add.at(counts, group[:old], self._counts)
        np.add.at(sums, group[old:], world)
        np.add.at(colour_sums, group[old:], colours)
        np.add.at(counts, group[old:], 1)
        self._sums, self._colours, self._counts = sums, colour_sums, counts
        self._pending, self._pending_cells = [], 0

    def merged(self) -> tuple[NDArray[np.float64], NDArray[np.uint8]]:
        """One point per occupied voxel, the mean of its cells, and their mean colour."""
        self._fold()
        if len(self._counts) == 0:
            return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
        counts = self._counts[:, None]
        return self._sums / counts, np.rint(self._colours / counts).astype(np.uint8)
