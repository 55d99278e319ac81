"""What a localize request carries besides the image, parsed and checked field by field."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from sfmap_format.pose import is_rotation_matrix, pose_matrix, quat_xyzw_to_wxyz

from .worker import RequestError

__all__ = ["QueryInputs", "parse_inputs"]

#: The fields a localize request may carry (query parameters or multipart form fields).
FIELDS = ("timestamp_ns", "timestamp_s", "odometry", "camera", "prior", "format")


@dataclass(frozen=True)
class QueryInputs:
    timestamp_ns: int | None
    odometry: list[list[float]] | None
    camera: dict[str, Any] | None
    prior: tuple[float, float, float] | None
    geopose_only: bool

    def payload(self, image: bytes) -> dict[str, Any]:
        """The worker's ``localize`` arguments."""
        return {"image": image, "timestamp_ns": self.timestamp_ns or 0,
                "odometry": self.odometry, "camera": self.camera, "prior": self.prior}


def parse_inputs(fields: Mapping[str, str], accept: str = "") -> QueryInputs:
    """The request's fields; :class:`RequestError` (422) names the first one that is wrong."""
    unknown = sorted(set(fields) - set(FIELDS))
    if unknown:
        raise RequestError(422, unknown[0], f"unknown field; the fields are {', '.join(FIELDS)}")
    form = fields.get("format", "json")
    if form not in ("json", "geopose"):
        raise RequestError(422, "format", "json or geopose")
    return QueryInputs(_timestamp(fields), _odometry(fields.get("odometry")),
                       _camera(fields.get("camera")), _prior(fields.get("prior")),
                       form == "geopose" or "application/geopose+json" in accept)


def _numbers(text: str, name: str, counts: tuple[int, ...], what: str) -> list[float]:
    try:
        values = [float(v) for v in text.replace(" ", ",").split(",") if v]
    except ValueError:
        raise RequestError(422, name, f"expected {what}") from None
    if len(values) not in counts or not all(math.isfinite(v) for v in values):
        raise RequestError(422, name, f"expected {what}")
    return values


def _timestamp(fields: Mapping[str, str]) -> int | None:
    if "timestamp_ns" in fields and "timestamp_s" in fields:
        raise RequestError(422, "timestamp_s", "give timestamp_ns or timestamp_s, not both")
    if "timestamp_ns" in fields:
        try:
            value = int(fields["timestamp_ns"])
        except ValueError:
            raise RequestError(422, "timestamp_ns", "expected an integer (nanoseconds)") from None
    elif "timestamp_s" in fields:
        seconds = _numbers(fields["timestamp_s"], "timestamp_s", (1,), "seconds")[0]
        value = round(seconds * 1e9)
    else:
        return None
    if not 0 <= value < 2 ** 63:
        raise RequestError(422, "timestamp_ns", "outside 0 .. 2^63 - 1 nanoseconds")
    return value


def _odometry(text: str | None) -> list[list[float]] | None:
    """TUM ``x,y,z,qx,qy,qz,qw`` (camera-to-odometry) or a row-major 4 x 4 matrix."""
    if text is None:
        return None
    what = "x,y,z,qx,qy,qz,qw (TUM, camera-to-odometry) or 16 numbers of a 4 x 4 matrix"
    values = _numbers(text, "odometry", (7, 16), what)
    if len(values) == 16:
        matrix = np.array(values).reshape(4, 4)
        if not is_rotation_matrix(matrix[:3, :3], 1e-3) or \
                not np.allclose(matrix[3], [0, 0, 0, 1]):
            raise RequestError(422, "odometry", "the 4 x 4 matrix is not a rigid transform")
        return matrix.tolist()
    quaternion = np.array(values[3:])
    norm = np.linalg.norm(quaternion)
    if norm < 1e-9:
        raise RequestError(422, "odometry", "the quaternion is zero")
    return pose_matrix(values[:3], quat_xyzw_to_wxyz(quaternion / norm)).tolist()


def _camera(text: str | None) -> dict[str, Any] | None:
    if text is None:
        return None
    try:
        camera = json.loads(text)
    except (ValueError, RecursionError):
        raise RequestError(422, "camera", "not JSON (camera_id, model, width, height, "
                                          "params)") from None
    if not isinstance(camera, dict):
        raise RequestError(422, "camera", "expected a JSON object")
    camera.setdefault("camera_id", "query")
    return camera


def _prior(text: str | None) -> tuple[float, float, float] | None:
    if text is None:
        return None
    lat, lon, radius = _numbers(text, "prior", (3,), "LAT,LON,RADIUS_M")
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and radius > 0):
        raise RequestError(422, "prior", "latitude in [-90, 90], longitude in [-180, 180], "
                                         "radius > 0")
    return lat, lon, radius
