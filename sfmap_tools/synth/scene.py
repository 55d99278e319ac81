"""A procedural street: a winding road, building facades on both sides, parked cars.

Geometry is a list of textured rectangles (:class:`Quads`): each is ``origin + a * edge_u +
b * edge_v`` for ``a, b`` in [0, 1], with an outward normal, a texture index and an offset into
that texture so that no two buildings look alike. The road is a centreline sampled every metre
(:class:`Road`): straight runs joined by left and right turns taken in alternation, so the road
never crosses itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["Quads", "Road", "make_buildings", "make_cars", "make_road"]

Array = NDArray[np.float64]
ROAD_HALF_WIDTH_M = 7.0


@dataclass(frozen=True)
class Road:
    """Centreline points (N, 2) every metre, their heading (rad, from east) and arc length."""

    xy: Array
    heading: Array
    s: Array

    def at(self, s: Array) -> tuple[Array, Array]:
        """Interpolated centreline position (M, 2) and heading (M,) at arc lengths ``s``."""
        s = np.clip(np.asarray(s, float), 0.0, self.s[-1])
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        heading = np.interp(s, self.s, np.unwrap(self.heading))
        return np.column_stack([x, y]), heading

    @property
    def length(self) -> float:
        return float(self.s[-1])


def make_road(length_m: float, rng: np.random.Generator) -> Road:
    """Straight runs of 60-180 m joined by 90-degree turns of radius 20-35 m, alternating."""
    heading, step = [rng.uniform(-np.pi, np.pi)], 1.0
    turn_sign = rng.choice([-1.0, 1.0])
    while len(heading) < length_m:
        heading.extend([heading[-1]] * int(rng.uniform(60, 180)))
        radius = rng.uniform(20, 35)
        arc = round(radius * np.pi / 2)
        heading.extend(heading[-1] + turn_sign * np.pi / 2 * np.arange(1, arc + 1) / arc)
        turn_sign = -turn_sign
    h = np.asarray(heading[: int(length_m) + 1])
    xy = np.vstack([[0.0, 0.0], np.cumsum(step * np.column_stack([np.cos(h[:-1]),
                                                                   np.sin(h[:-1])]), axis=0)])
    return Road(xy=xy, heading=h, s=np.arange(len(h)) * step)


@dataclass(frozen=True)
class Quads:
    origin: Array   # (N, 3)
    edge_u: Array   # (N, 3)
    edge_v: Array   # (N, 3)
    normal: Array   # (N, 3) unit, outward
    texture: NDArray[np.int64]
    offset: Array   # (N, 2) metres into the texture

    def __len__(self) -> int:
        return len(self.origin)

    @property
    def centre(self) -> Array:
        return self.origin + 0.5 * (self.edge_u + self.edge_v)

    @classmethod
    def concat(cls, parts: list[Quads]) -> Quads:
        return cls(*(np.concatenate([getattr(p, f) for p in parts])
                     for f in ("origin", "edge_u", "edge_v", "normal", "texture", "offset")))


def _left_normal(heading: Array) -> Array:
    return np.column_stack([-np.sin(heading), np.cos(heading)])


def make_buildings(road: Road, textures: int, rng: np.random.Generator) -> Quads:
    """Facades along both sides: blocks 8-20 m wide, 6-22 m high, set back 2-5 m, with gaps."""
    origins, edges_u, heights, normals = [], [], [], []
    for side in (1.0, -1.0):
        s = 0.0
        while s < road.length:
            width = rng.uniform(8, 20)
            if rng.random() < 0.85:
                (p0, p1), (h0, h1) = road.at(np.array([s, min(s + width, road.length)]))
                offset = ROAD_HALF_WIDTH_M + rng.uniform(2, 5)
                a = p0 + side * offset * _left_normal(np.array([h0]))[0]
                b = p1 + side * offset * _left_normal(np.array([h1]))[0]
                if np.linalg.norm(b - a) > 2.0:
                    # Facades face the road; order corners so edge_u x edge_v points outward.
                    start, end = (a, b) if side > 0 else (b, a)
                    origins.append([*start, 0.0])
                    edges_u.append([*(end - start), 0.0])
                    heights.append(rng.uniform(6, 22))
                    normals.append([*(-side * _left_normal(np.array([(h0 + h1) / 2]))[0]), 0.0])
            s += width + (rng.uniform(3, 10) if rng.random() < 0.2 else 0.0)
    n = len(origins)
    edge_v = np.zeros((n, 3))
    edge_v[:, 2] = heights
    return Quads(origin=np.asarray(origins), edge_u=np.asarray(edges_u), edge_v=edge_v,
                 normal=np.asarray(normals), texture=rng.integers(0, textures, n),
                 offset=rng.uniform(0, 64, (n, 2)))


def make_cars(road: Road, count: int, texture: int, rng: np.random.Generator) -> Quads:
    """Parked cars: boxes 4.5 x 1.8 x 1.5 m at the kerb, on either side (5 faces each)."""
    s = rng.uniform(10, road.length - 10, count)
    side = rng.choice([-1.0, 1.0], count)
    return cars_at(road, s, side, texture, rng.uniform(0, 64, (count, 2)))


def cars_at(road: Road, s: Array, side: Array, texture: int, offset: Array) -> Quads:
    """Car boxes at arc lengths ``s`` on ``side`` (+1 left, -1 right)."""
    centre, heading = road.at(s)
    n = len(s)
    f = np.column_stack([np.cos(heading), np.sin(heading), np.zeros(n)])
    left = np.column_stack([_left_normal(heading), np.zeros(n)])
    up = np.tile([0.0, 0.0, 1.0], (n, 1))
    base = np.column_stack([centre, np.zeros(n)]) + (side * 5.5)[:, None] * left
    length, width, height = 4.5, 1.8, 1.5
    # (origin, edge_u, outward normal) of the four sides; edge_u x up points outward.
    sides = ((base + f * length / 2 - left * width / 2, left * width, f),
             (base - f * length / 2 + left * width / 2, -left * width, -f),
             (base + left * width / 2 + f * length / 2, -f * length, left),
             (base - left * width / 2 - f * length / 2, f * length, -left))
    textures = np.full(n, texture)
    parts = [Quads(origin=o, edge_u=u, edge_v=up * height, normal=normal, texture=textures,
                   offset=offset) for o, u, normal in sides]
    parts.append(Quads(origin=base - f * length / 2 - left * width / 2 + up * height,
                       edge_u=f * length, edge_v=left * width, normal=up, texture=textures,
                       offset=offset))
    return Quads.concat(parts)
