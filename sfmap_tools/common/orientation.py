"""EXIF orientation: the one rule by which every command sees an image.

A phone stores a portrait photo as landscape sensor pixels plus an EXIF ``Orientation`` tag
saying how to turn them for display. sfmap always works on the *displayed* pixels (what a
person sees is what is stored and matched), so a source that calibrated the unturned sensor
(COLMAP, OpenSfM and most SfM tools) has its camera and poses turned with the pixels: the
camera is the same physical camera, rolled about its optical axis by quarter turns.

Tags 1, 3, 6 and 8 are turns (0, 180, 90 and 270 degrees clockwise to display); 2, 4, 5 and 7
mirror the image, which no rotation of a camera reproduces.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from sfmap_format import Camera
from sfmap_format.model import CAMERA_MODELS

__all__ = ["MIRRORED", "QUARTER_TURNS", "display_pixels", "raw_from_turned", "turned_camera",
           "turned_pose", "turned_points"]

#: EXIF orientation -> clockwise quarter turns that show the stored pixels upright.
QUARTER_TURNS = {1: 0, 6: 1, 3: 2, 8: 3}
#: EXIF orientations that mirror the image (no camera rotation gives them).
MIRRORED = frozenset({2, 4, 5, 7})
def display_pixels(pixels: NDArray[np.generic], orientation: int) -> NDArray[np.generic]:
    """``pixels`` as stored, shown as EXIF ``orientation`` says (1..8; others: unchanged)."""
    if orientation in MIRRORED:
        pixels = np.fliplr(pixels)  # then the turn of the unmirrored tag
        orientation = {2: 1, 4: 3, 5: 8, 7: 6}[orientation]
    turns = QUARTER_TURNS.get(orientation, 0)
    return np.ascontiguousarray(np.rot90(pixels, k=-turns)) if turns else pixels


def raw_from_turned(turns: int) -> NDArray[np.float64]:
    """The rotation ``M`` with ``P_raw = M @ P_turned``: a point in the frame of the camera
    turned ``turns`` quarter turns clockwise (as its image is), in the unturned camera's
    frame (OpenCV axes: x right, y down, z forward)."""
    one = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    return np.linalg.matrix_power(one, turns % 4)


def turned_pose(T_world_cam: NDArray[np.float64], turns: int) -> NDArray[np.float64]:
    """The camera-to-world pose of the camera turned with its image."""
    turn = np.eye(4)
    turn[:3, :3] = raw_from_turned(turns)
    return np.asarray(T_world_cam, np.float64) @ turn


def turned_points(points: NDArray[np.float64], turns: int) -> NDArray[np.float64]:
    """Camera-frame points (N, 3) of the unturned camera in the turned camera's frame."""
    return np.asarray(points, np.float64) @ raw_from_turned(turns)


def turned_camera(camera: Camera, turns: int, camera_id: str | None = None) -> Camera:
    """``camera`` for its image turned ``turns`` quarter turns clockwise: the image size
    swaps on odd turns, focal lengths swap, the principal point moves with the pixels, and
    the terms that are not radial turn with them (tangential ``p1, p2``, thin-prism
    ``sx1, sy1``); radial terms are unchanged. Parameters are found by their spec names."""
    params, width, height = list(camera.params), camera.width, camera.height
    at = {name: k for k, name in enumerate(CAMERA_MODELS[camera.model])}
    for _ in range(turns % 4):
        # one clockwise quarter turn: the new u is (H - 1) - v, the new v is u, so a
        # camera-frame (x, y) becomes (-y, x)
        params[at["cx"]], params[at["cy"]] = (height - 1) - params[at["cy"]], params[at["cx"]]
        if "fx" in at:
            params[at["fx"]], params[at["fy"]] = params[at["fy"]], params[at["fx"]]
        if "p1" in at:
            params[at["p1"]], params[at["p2"]] = params[at["p2"]], -params[at["p1"]]
        if "sx1" in at:
            params[at["sx1"]], params[at["sy1"]] = -params[at["sy1"]], params[at["sx1"]]
        width, height = height, width
    return Camera(camera_id=camera_id or camera.camera_id, model=camera.model, width=width,
                  height=height, params=tuple(float(p) for p in params))
