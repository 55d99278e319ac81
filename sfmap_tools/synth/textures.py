"""Textures of the synthetic street, stacked into one atlas image for a single remap per frame.

Facades are drawn procedurally: rows of windows and a shop sign with text, so every facade
has corners to match, on a wall that is a random crop of a real photo (from a folder given,
e.g. KITTI or OpenSfM street photos) or a plain colour with noise. The ground
is asphalt noise with patches; cars get one painted texture.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["Atlas", "make_atlas"]

SIZE = 512
PHOTO_SUFFIXES = (".png", ".jpg", ".jpeg")


@dataclass(frozen=True)
class Atlas:
    """``image`` is (count * SIZE, SIZE, 3) uint8; texture k occupies rows k*SIZE..(k+1)*SIZE."""

    image: NDArray[np.uint8]
    facades: int
    #: Texels per metre of each texture.
    texels_per_m: NDArray[np.float64]

    @property
    def ground(self) -> int:
        return self.facades

    @property
    def car(self) -> int:
        return self.facades + 1


def _noise(rng: np.random.Generator, scale: int, amplitude: float) -> NDArray[np.float64]:
    coarse = rng.normal(0, amplitude, (SIZE // scale, SIZE // scale))
    return cv2.resize(coarse, (SIZE, SIZE), interpolation=cv2.INTER_CUBIC)


def _facade(rng: np.random.Generator, wall: NDArray[np.uint8] | None = None
            ) -> NDArray[np.uint8]:
    """Windows, a door-height shop sign with text, on ``wall`` (a photo crop) or a noisy
    plain colour."""
    base = rng.uniform(90, 220, 3) if wall is None else wall.astype(np.float64)
    image = np.clip(base + _noise(rng, 16, 12)[..., None] + rng.normal(0, 6, (SIZE, SIZE, 3)),
                    0, 255).astype(np.uint8)
    rows, cols = rng.integers(3, 6), rng.integers(3, 7)
    cell_w, cell_h = SIZE // cols, SIZE // rows
    glass = tuple(int(v) for v in rng.uniform(20, 90, 3))
    frame = tuple(int(v) for v in rng.uniform(150, 255, 3))
    for r in range(rows):
        for c in range(cols):
            if rng.random() < 0.12:
                continue
            w, h = int(cell_w * rng.uniform(0.4, 0.7)), int(cell_h * rng.uniform(0.4, 0.7))
            x0, y0 = c * cell_w + (cell_w - w) // 2, r * cell_h + (cell_h - h) // 2
            cv2.rectangle(image, (x0 - 4, y0 - 4), (x0 + w + 4, y0 + h + 4), frame, -1)
            cv2.rectangle(image, (x0, y0), (x0 + w, y0 + h), glass, -1)
            cv2.line(image, (x0 + w // 2, y0), (x0 + w // 2, y0 + h), frame, 3)
    sign_y = int(SIZE * rng.uniform(0.55, 0.75))
    colour = tuple(int(v) for v in rng.uniform(0, 255, 3))
    cv2.rectangle(image, (20, sign_y), (SIZE - 20, sign_y + 60), colour, -1)
    text = "".join(rng.choice(list("ABCDEFGHKLMNPRSTUVWXYZ0123456789"), 8))
    cv2.putText(image, text, (36, sign_y + 46), cv2.FONT_HERSHEY_SIMPLEX, 1.6,
                tuple(255 - v for v in colour), 4, cv2.LINE_AA)
    return image


def _photo_crop(photo: NDArray[np.uint8], rng: np.random.Generator) -> NDArray[np.uint8]:
    h, w = photo.shape[:2]
    side = int(min(h, w) * rng.uniform(0.6, 1.0))
    y, x = rng.integers(0, h - side + 1), rng.integers(0, w - side + 1)
    crop = cv2.resize(photo[y:y + side, x:x + side], (SIZE, SIZE), interpolation=cv2.INTER_AREA)
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    gain = rng.uniform(0.8, 1.2, 3)
    return np.clip(crop * gain, 0, 255).astype(np.uint8)


def _ground(rng: np.random.Generator) -> NDArray[np.uint8]:
    grey = 95 + _noise(rng, 8, 10) + _noise(rng, 64, 6) + rng.normal(0, 8, (SIZE, SIZE))
    image = np.repeat(np.clip(grey, 0, 255)[..., None], 3, axis=2).astype(np.uint8)
    for _ in range(25):
        centre = tuple(int(v) for v in rng.integers(0, SIZE, 2))
        axes = tuple(int(v) for v in rng.integers(6, 40, 2))
        shade = int(rng.uniform(50, 150))
        cv2.ellipse(image, centre, axes, float(rng.uniform(0, 180)), 0, 360,
                    (shade, shade, shade), -1)
    return image


def _car(rng: np.random.Generator) -> NDArray[np.uint8]:
    paint = rng.uniform(30, 230, 3)
    image = np.clip(paint + rng.normal(0, 5, (SIZE, SIZE, 3)), 0, 255).astype(np.uint8)
    cv2.rectangle(image, (40, 40), (SIZE - 40, SIZE // 2), (40, 50, 60), -1)
    return image


def _photos(folder: Path | None) -> list[Path]:
    if folder is None:
        return []
    return sorted(p for p in folder.rglob("*") if p.suffix.lower() in PHOTO_SUFFIXES)


def make_atlas(facades: int, rng: np.random.Generator, photo_folder: Path | None = None,
               ) -> Atlas:
    """``facades`` facade textures (from photos under ``photo_folder`` when it has any), then
    the ground and the car texture."""
    photos = _photos(photo_folder)
    tiles = []
    for _ in range(facades):
        image = None
        if photos:
            image = cv2.imread(str(photos[rng.integers(len(photos))]), cv2.IMREAD_COLOR)
        wall = None
        if image is not None and min(image.shape[:2]) >= 64:
            wall = _photo_crop(cv2.cvtColor(image, cv2.COLOR_BGR2RGB), rng)
        tiles.append(_facade(rng, wall))
    tiles += [_ground(rng), _car(rng)]
    texels = np.array([SIZE / 16.0] * facades + [SIZE / 8.0, SIZE / 4.0])
    return Atlas(image=np.concatenate(tiles, axis=0), facades=facades, texels_per_m=texels)
