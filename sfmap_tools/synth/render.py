"""Ray-cast rendering of the synthetic street with exact z-depth.

Every pixel's ray is intersected with the ground plane (z = 0); then each rectangle near the
camera is tested against the rays inside its projected bounding box only; the nearest hit
wins. Because rays are
built as ``R @ [x, y, 1]`` in camera coordinates, the ray parameter at the hit *is* the z-depth.
Colour comes from one ``cv2.remap`` into the texture atlas, times a Lambertian shading factor
for the session's sun; pixels that hit nothing are sky (depth invalid).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from sfmap_format import Camera

from .scene import Quads
from .textures import SIZE, Atlas

__all__ = ["Lighting", "render"]

MAX_DEPTH_M = 120.0


@dataclass(frozen=True)
class Lighting:
    """A session's look: sun direction (unit, ENU), ambient share, exposure gain and gamma."""

    sun: tuple[float, float, float] = (0.4, 0.3, 0.87)
    ambient: float = 0.45
    gain: float = 1.0
    gamma: float = 1.0
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)


def _rays(camera: Camera) -> NDArray[np.float32]:
    (fx, fy), (cx, cy) = camera.focal, camera.principal_point
    u, v = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    return np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u, float)], -1).reshape(-1, 3)


def render(camera: Camera, T_world_cam: NDArray[np.float64], quads: Quads, atlas: Atlas,
           lighting: Lighting, rng: np.random.Generator | None = None,
           ) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
    """RGB image (H, W, 3) and z-depth in metres (H, W; 0 = sky) seen from ``T_world_cam``."""
    rays = (_rays(camera) @ T_world_cam[:3, :3].T).astype(np.float32)
    origin = T_world_cam[:3, 3].astype(np.float32)
    n = len(rays)
    depth = np.full(n, np.inf, np.float32)
    tex_x = np.zeros(n, np.float32)
    tex_y = np.zeros(n, np.float32)
    texture = np.full(n, -1, np.int64)
    shade = np.ones(n, np.float32)
    sun = np.asarray(lighting.sun, np.float32)
    sun /= np.linalg.norm(sun)

    # Ground: z = 0, texture coordinates are world metres.
    down = rays[:, 2] < -1e-6
    t = np.where(down, -origin[2] / np.where(down, rays[:, 2], -1.0), np.inf)
    hit = down & (t < MAX_DEPTH_M)
    depth[hit] = t[hit]
    tex_x[hit] = origin[0] + t[hit] * rays[hit, 0]
    tex_y[hit] = origin[1] + t[hit] * rays[hit, 1]
    texture[hit] = atlas.ground
    shade[hit] = lighting.ambient + (1 - lighting.ambient) * max(float(sun[2]), 0.0)

    depth, tex_x, tex_y, texture, shade = (a.reshape(camera.height, camera.width)
                                           for a in (depth, tex_x, tex_y, texture, shade))
    rays_image = rays.reshape(camera.height, camera.width, 3)
    for q in _visible(quads, T_world_cam):
        box = _pixel_box(quads, q, T_world_cam, camera)
        if box is None:
            continue
        v0, v1, u0, u1 = box
        sub = rays_image[v0:v1, u0:u1]
        normal, eu, ev = (quads.normal[q].astype(np.float32), quads.edge_u[q].astype(np.float32),
                          quads.edge_v[q].astype(np.float32))
        rel = (origin - quads.origin[q]).astype(np.float32)
        lu, lv = float(eu @ eu), float(ev @ ev)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -float(rel @ normal) / (sub @ normal)
        a = (float(rel @ eu) + t * (sub @ eu)) / lu
        b = (float(rel @ ev) + t * (sub @ ev)) / lv
        closer = ((t > 0.05) & (t < depth[v0:v1, u0:u1]) & (a >= 0) & (a <= 1)
                  & (b >= 0) & (b <= 1))
        if not closer.any():
            continue
        depth[v0:v1, u0:u1][closer] = t[closer]
        tex_x[v0:v1, u0:u1][closer] = a[closer] * np.sqrt(lu) + quads.offset[q, 0]
        tex_y[v0:v1, u0:u1][closer] = (1 - b[closer]) * np.sqrt(lv) + quads.offset[q, 1]
        texture[v0:v1, u0:u1][closer] = quads.texture[q]
        lambert = max(float(quads.normal[q] @ sun), 0.0)
        shade[v0:v1, u0:u1][closer] = lighting.ambient + (1 - lighting.ambient) * lambert
    depth, tex_x, tex_y, texture, shade = (a.reshape(-1)
                                           for a in (depth, tex_x, tex_y, texture, shade))

    sky = texture < 0
    scale = atlas.texels_per_m[np.maximum(texture, 0)].astype(np.float32)
    map_x = np.mod(tex_x * scale, SIZE - 1).astype(np.float32)
    map_y = (np.mod(tex_y * scale, SIZE - 1) + np.maximum(texture, 0) * SIZE).astype(np.float32)
    shape = (camera.height, camera.width)
    colour = cv2.remap(atlas.image, map_x.reshape(shape), map_y.reshape(shape),
                       cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT).reshape(n, 3)
    colour = colour.astype(np.float32) * shade[:, None]
    elevation = np.clip(rays[:, 2] / np.linalg.norm(rays, axis=1), 0, 1)
    colour[sky] = (np.array([200, 215, 235], np.float32)
                   - 80 * elevation[sky, None] * np.array([1.0, 0.7, 0.2], np.float32))
    colour *= np.asarray(lighting.tint, np.float32) * lighting.gain
    colour = 255.0 * (np.clip(colour, 0, 255) / 255.0) ** lighting.gamma
    if rng is not None:
        colour += rng.normal(0, 2.0, colour.shape).astype(np.float32)
    image = np.clip(colour, 0, 255).astype(np.uint8).reshape(camera.height, camera.width, 3)
    depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    return image, depth.reshape(camera.height, camera.width)


def _pixel_box(quads: Quads, q: int, T_world_cam: NDArray[np.float64], camera: Camera
               ) -> tuple[int, int, int, int] | None:
    """Pixel rows and columns ``(v0, v1, u0, u1)`` a rectangle can cover (None: unseen)."""
    o, eu, ev = quads.origin[q], quads.edge_u[q], quads.edge_v[q]
    corners = np.array([o, o + eu, o + ev, o + eu + ev]) - T_world_cam[:3, 3]
    cam = corners @ T_world_cam[:3, :3]
    if (cam[:, 2] < 0.05).all():
        return None
    if (cam[:, 2] < 0.05).any():  # crosses the image plane: test the whole image
        return 0, camera.height, 0, camera.width
    (fx, fy), (cx, cy) = camera.focal, camera.principal_point
    u = fx * cam[:, 0] / cam[:, 2] + cx
    v = fy * cam[:, 1] / cam[:, 2] + cy
    u0, u1 = max(int(np.floor(u.min())) - 1, 0), min(int(np.ceil(u.max())) + 2, camera.width)
    v0, v1 = max(int(np.floor(v.min())) - 1, 0), min(int(np.ceil(v.max())) + 2, camera.height)
    if u0 >= u1 or v0 >= v1:
        return None
    return v0, v1, u0, u1


def _visible(quads: Quads, T_world_cam: NDArray[np.float64]) -> NDArray[np.intp]:
    """Rectangles that may be seen: within reach and not wholly behind the camera."""
    offset = quads.centre - T_world_cam[:3, 3]
    radius = 0.5 * np.linalg.norm(quads.edge_u + quads.edge_v, axis=1)
    distance = np.linalg.norm(offset, axis=1)
    ahead = offset @ T_world_cam[:3, 2] > -radius
    return np.flatnonzero((distance - radius < MAX_DEPTH_M) & ahead)
