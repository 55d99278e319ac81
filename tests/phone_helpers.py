"""Phone-style copies of a generic-layout capture: every photo stored turned with an EXIF
orientation tag, and the camera, poses and depth given for the stored pixels, as COLMAP or
OpenSfM report a portrait phone photo."""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from sfmap_format import Camera
from sfmap_format.pose import pose_matrix, pose_parts
from sfmap_tools.common.orientation import QUARTER_TURNS, turned_camera, turned_pose

ORIENTATION_TAG = 0x0112


def tagged_jpeg(pixels: np.ndarray, orientation: int, quality: int = 95) -> bytes:
    """JPEG bytes of RGB ``pixels`` carrying EXIF ``orientation``."""
    image = Image.fromarray(pixels)
    exif = image.getexif()
    exif[ORIENTATION_TAG] = orientation
    buffer = io.BytesIO()
    image.save(buffer, "JPEG", quality=quality, exif=exif.tobytes())
    return buffer.getvalue()


def phone_copy(session: Path, out: Path, orientation: int = 6) -> Path:
    """``session`` (generic layout, TUM poses, PNG16 depth) copied to ``out`` with each photo
    stored turned back from upright and tagged ``orientation``: shown as tagged, the photos
    are the originals; camera, poses and depth are those of the stored pixels."""
    shutil.copytree(session, out)
    turns = QUARTER_TURNS[orientation]
    back = (4 - turns) % 4  # clockwise turns from upright to stored (np.rot90 turns anticlockwise)
    camera_file = out / "camera.json"
    card = json.loads(camera_file.read_text())
    camera = Camera(camera_id=card["camera_id"], model=card["model"], width=card["width"],
                    height=card["height"], params=tuple(card["params"]))
    stored = turned_camera(camera, back)
    card.update(width=stored.width, height=stored.height, params=list(stored.params))
    camera_file.write_text(json.dumps(card))
    for path in sorted((out / "images").iterdir()):
        upright = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
        path.write_bytes(tagged_jpeg(np.rot90(upright, k=turns).copy(), orientation))
    for path in sorted((out / "depth").glob("*.png")):
        depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(path), np.rot90(depth, k=turns).copy())
    rows = []
    for line in (out / "poses.txt").read_text().splitlines():
        values = [float(v) for v in line.split()]
        T = pose_matrix(values[1:4], [values[7], *values[4:7]])
        t, q = pose_parts(turned_pose(T, back))
        rows.append(" ".join([line.split()[0], *(f"{v:.9f}" for v in t),
                              *(f"{v:.9f}" for v in (*q[1:], q[0]))]))
    (out / "poses.txt").write_text("\n".join(rows) + "\n")
    return out
