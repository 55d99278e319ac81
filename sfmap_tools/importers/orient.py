"""Frames whose photo carries an EXIF turn, turned with their camera (``sfmap build``).

sfmap stores and matches the displayed pixels (:mod:`sfmap_tools.common.orientation`). A source that
calibrated the pixels as stored in the file (COLMAP, OpenSfM, Meshroom: a portrait phone photo
is a landscape camera to them) gets, for such a frame, its camera turned by the same quarter
turns, its pose rolled about the optical axis and its depth points turned with it. Which
pixels the source calibrated is read from the sizes: a camera of the stored size and not the
displayed one calibrated the stored pixels; one of the displayed size needs nothing. When the
sizes cannot tell (a square image, a half turn) the stored pixels are taken, as every SfM tool
named above calibrates them.
"""

from __future__ import annotations

from dataclasses import replace

from sfmap_format import Camera

from ..common.imageio import image_header
from ..common.orientation import MIRRORED, QUARTER_TURNS, turned_camera, turned_points, turned_pose
from ..depth.grids import grid_camera
from .base import DepthPoints, DepthSamples, ImportedFrame

__all__ = ["FrameOrienter"]


class FrameOrienter:
    """Turns each frame whose image is stored turned (see the module docstring); the turned
    cameras (and their depth grids) join :attr:`cameras` and :attr:`grids`."""

    def __init__(self, cameras: dict[str, Camera], grids: dict[str, Camera],
                 source_grids: dict[str, Camera], grid_scale: int) -> None:
        """``grids``: every camera's depth grid; ``source_grids``: those the source defines
        itself (turned with their camera; the others are made anew at ``grid_scale``)."""
        self.cameras, self.grids = dict(cameras), dict(grids)
        self._source_grids, self._grid_scale = source_grids, grid_scale
        #: Frames turned, by quarter turns.
        self.turned: dict[int, int] = {}

    def orient(self, item: ImportedFrame, default_camera: str) -> ImportedFrame | str:
        """``item`` ready for its displayed pixels, or the reason it cannot be."""
        if item.oriented:
            return item
        width, height, orientation = image_header(
            item.image_jpeg if item.image_jpeg is not None else item.image_path)
        camera_id = item.camera_id or default_camera
        camera = self.cameras[camera_id]
        item = replace(item, oriented=True)
        if orientation == 1 or (camera.width, camera.height) != (width, height):
            return item  # upright, or the source calibrated the displayed pixels
        if orientation in MIRRORED:
            return (f"EXIF orientation {orientation} mirrors the photo: no camera pose shows it "
                    "(export the photo unmirrored)")
        turns = QUARTER_TURNS[orientation]
        turned = self._turned(camera, turns)
        self.turned[turns] = self.turned.get(turns, 0) + 1
        loader = item.depth_points
        return replace(item, camera_id=turned.camera_id,
                       T_world_cam=turned_pose(item.T_world_cam, turns),
                       depth_points=None if loader is None else _turned_depth(loader, turns))

    def _turned(self, camera: Camera, turns: int) -> Camera:
        camera_id = f"{camera.camera_id}-cw{90 * turns}"
        if camera_id not in self.cameras:
            turned = turned_camera(camera, turns, camera_id)
            grid = self._source_grids.get(camera.camera_id)
            grid = (turned_camera(grid, turns, f"{grid.camera_id}-cw{90 * turns}")
                    if grid is not None else grid_camera(turned, self._grid_scale))
            self.cameras[camera_id], self.grids[camera_id] = turned, grid
        return self.cameras[camera_id]


def _turned_depth(loader: DepthPoints, turns: int) -> DepthPoints:
    def load() -> object:
        points = loader()
        if points is None:
            return None
        if isinstance(points, DepthSamples):
            anchors = points.anchors
            return replace(points, points=turned_points(points.points, turns),
                           anchors=None if anchors is None else turned_points(anchors, turns))
        return turned_points(points, turns)
    return load  # type: ignore[return-value]
