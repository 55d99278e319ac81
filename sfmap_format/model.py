"""The logical sfmap model: frozen, keyword-only metadata objects and the frame record.

Each metadata class parses and checks its fields in ``from_dict`` (raising
:class:`~sfmap_format.errors.FormatError` that names the field and the spec requirement) and
writes the same JSON back with ``to_dict``. Both encodings (HDF5 and zip) store exactly these
dictionaries, so a conversion is lossless by construction.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from . import camera_models
from ._json import Fields, brief
from .errors import FormatError
from .pose import QUAT_NORM_TOLERANCE

__all__ = [
    "CAMERA_MODELS",
    "EXTENSION_NAME_PATTERN",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "ID_PATTERN",
    "TIME_SYSTEMS",
    "WELL_KNOWN_SCORES",
    "Camera",
    "Datum",
    "DescriptorSetInfo",
    "Extension",
    "Frame",
    "ModelCard",
    "ProvenanceEntry",
    "Session",
    "check_id",
]

FORMAT_NAME = "sfmap"
#: The (major, minor) version this library reads and writes.
FORMAT_VERSION = (1, 5)
#: Largest camera width or height (CAM-3): the largest side a baseline JPEG can have.
MAX_CAMERA_SIDE = 65535
#: Identifiers of frames, sessions, cameras and descriptor sets (also zip member names).
ID_PATTERN = re.compile(r"\A[A-Za-z0-9][A-Za-z0-9._-]{0,127}\Z")
#: Extensions are namespaced: reverse-DNS or ``sfmap.`` prefixed, e.g. ``org.example.lidar``.
EXTENSION_NAME_PATTERN = re.compile(r"^[a-z0-9-]+(\.[a-z0-9_-]+)+$")
#: COLMAP camera model names and their parameter counts (spec CAM-2).
CAMERA_MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
    "OPENCV_FISHEYE": ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"),
    "FULL_OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
    "FOV": ("fx", "fy", "cx", "cy", "omega"),
    "SIMPLE_RADIAL_FISHEYE": ("f", "cx", "cy", "k"),
    "RADIAL_FISHEYE": ("f", "cx", "cy", "k1", "k2"),
    "THIN_PRISM_FISHEYE": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "sx1",
                           "sy1"),
}
#: Models with one focal length (``f``) as their first parameter.
SINGLE_FOCAL_MODELS = frozenset({"SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL",
                                 "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE"})
TIME_SYSTEMS = ("UTC", "GPS", "TAI", "unknown")
#: Scores with a meaning fixed by the spec (SCORE-2); any other ``[a-z0-9_]`` name is free-form.
WELL_KNOWN_SCORES = {
    "freshness": "larger is more recent; compared across sessions by merge policies",
    "uncertainty": "1-sigma position uncertainty of the pose, metres; smaller is better",
    "dynamic_ratio": "fraction of the image covered by movable objects, 0..1",
}
#: Accepted deviation of a stored descriptor row's norm from 1 (float16 rounding included).
DESCRIPTOR_NORM_TOLERANCE = 1e-2
SCORE_NAME_PATTERN = re.compile(r"^[a-z][a-z0-9_]{0,63}$")


def check_id(value: str, what: str, location: str, requirement: str = "CORE-5") -> str:
    if not isinstance(value, str) or not ID_PATTERN.match(value):
        raise FormatError(f"{what} {brief(value)} does not match {ID_PATTERN.pattern}",
                          requirement=requirement, location=location)
    return value


@dataclass(frozen=True, kw_only=True)
class Datum:
    """Geodetic anchor of the map's world frame (spec GEO).

    ``kind="geodetic"``: world = East-North-Up at ``(origin_lat_deg, origin_lon_deg,
    origin_height_m)`` in ``crs`` (a 3-D geographic CRS, default EPSG:4979).
    ``kind="local"``: an explicit marker for maps without geo-reference; ``scale`` says
    whether its units are metres (``"metric"``: stereo, RGB-D, VIO) or arbitrary
    (``"unknown"``, the default: SfM and monocular SLAM).
    """

    kind: Literal["geodetic", "local"] = "geodetic"
    crs: str = "EPSG:4979"
    origin_lat_deg: float = 0.0
    origin_lon_deg: float = 0.0
    origin_height_m: float = 0.0
    height_reference: str = "ellipsoid"
    #: Local datums only: whether the world frame's unit is the metre (spec GEO-1, 1.1).
    scale: Literal["metric", "unknown"] = "unknown"

    def __post_init__(self) -> None:
        if self.kind not in ("geodetic", "local"):
            raise FormatError(f"unknown datum kind {self.kind!r}", requirement="GEO-1",
                              location="datum.kind")
        if self.scale not in ("metric", "unknown"):
            raise FormatError(f"local datum scale {self.scale!r} is neither metric nor unknown",
                              requirement="GEO-1", location="datum.scale")
        if self.kind == "geodetic":
            if not (math.isfinite(self.origin_lat_deg) and -90 <= self.origin_lat_deg <= 90):
                raise FormatError(f"latitude {self.origin_lat_deg} outside [-90, 90]",
                                  requirement="GEO-2", location="datum.origin_lat_deg")
            if not (math.isfinite(self.origin_lon_deg) and -180 <= self.origin_lon_deg <= 180):
                raise FormatError(f"longitude {self.origin_lon_deg} outside [-180, 180]",
                                  requirement="GEO-2", location="datum.origin_lon_deg")
            if not (math.isfinite(self.origin_height_m) and abs(self.origin_height_m) < 1e5):
                raise FormatError(f"height {self.origin_height_m} is not plausible",
                                  requirement="GEO-2", location="datum.origin_height_m")
            if self.crs != "EPSG:4979":  # the default needs no look-up
                _check_crs(self.crs)  # a writer can never make a map readers refuse

    @property
    def is_geodetic(self) -> bool:
        return self.kind == "geodetic"

    @property
    def origin(self) -> tuple[float, float, float]:
        return (self.origin_lat_deg, self.origin_lon_deg, self.origin_height_m)

    @property
    def is_metric(self) -> bool:
        """Whether world units are metres (always for geodetic datums)."""
        return self.is_geodetic or self.scale == "metric"

    @classmethod
    def local(cls, scale: Literal["metric", "unknown"] = "unknown") -> Datum:
        return cls(kind="local", scale=scale)

    def to_dict(self) -> dict[str, Any]:
        if self.kind == "local":
            return {"kind": "local", **({"scale": "metric"} if self.scale == "metric" else {})}
        return {"kind": "geodetic", "crs": self.crs, "origin_lat_deg": self.origin_lat_deg,
                "origin_lon_deg": self.origin_lon_deg, "origin_height_m": self.origin_height_m,
                "height_reference": self.height_reference}

    @classmethod
    def from_dict(cls, data: Any, strict: bool = True) -> Datum:
        f = Fields(data, "datum", "GEO-1", strict)
        kind = f.str("kind", choices=("geodetic", "local"))
        if kind == "local":
            scale = f.str("scale", "unknown", choices=("metric", "unknown"))
            f.done()
            return cls.local(scale)  # type: ignore[arg-type]
        datum = cls(kind="geodetic", crs=f.str("crs"), origin_lat_deg=f.float("origin_lat_deg"),
                    origin_lon_deg=f.float("origin_lon_deg"),
                    origin_height_m=f.float("origin_height_m"),
                    height_reference=f.str("height_reference", "ellipsoid"))
        f.done()
        return datum


def _check_crs(crs: str) -> None:
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    try:
        parsed = CRS.from_user_input(crs)
    except CRSError as exc:
        raise FormatError(f"unknown CRS {crs!r}: {exc}", requirement="GEO-3",
                          location="datum.crs") from None
    if not parsed.is_geographic or len(parsed.axis_info) != 3:
        raise FormatError(f"CRS {crs!r} is not a 3-D geographic CRS", requirement="GEO-3",
                          location="datum.crs")


@dataclass(frozen=True, kw_only=True)
class Camera:
    """A camera model (spec CAM): COLMAP model name, image size and parameters.

    Pixel convention: integer coordinates are pixel centres (OpenCV), so for an ideal camera
    the principal point of a W-wide image is ``(W - 1) / 2``.
    """

    camera_id: str
    model: str
    width: int
    height: int
    params: tuple[float, ...]

    def __post_init__(self) -> None:
        location = f"cameras[{self.camera_id}]"
        check_id(self.camera_id, "camera id", location)
        if self.model not in CAMERA_MODELS:
            raise FormatError(f"unknown camera model {self.model!r}", requirement="CAM-1",
                              location=f"{location}.model")
        expected = len(CAMERA_MODELS[self.model])
        if len(self.params) != expected:
            raise FormatError(f"{self.model} takes {expected} parameters "
                              f"({', '.join(CAMERA_MODELS[self.model])}), got {len(self.params)}",
                              requirement="CAM-2", location=f"{location}.params")
        if not all(math.isfinite(p) for p in self.params):
            raise FormatError("parameters must be finite", requirement="CAM-2",
                              location=f"{location}.params")
        if not (1 <= self.width <= MAX_CAMERA_SIDE and 1 <= self.height <= MAX_CAMERA_SIDE):
            raise FormatError(f"size {self.width}x{self.height} must be 1..{MAX_CAMERA_SIDE} "
                              "pixels a side (a JPEG cannot be larger)", requirement="CAM-3",
                              location=f"{location}.width")
        if self.focal[0] <= 0 or self.focal[1] <= 0:
            raise FormatError("focal length must be positive", requirement="CAM-2",
                              location=f"{location}.params")

    @property
    def focal(self) -> tuple[float, float]:
        if self.model in SINGLE_FOCAL_MODELS:
            return (self.params[0], self.params[0])
        return (self.params[0], self.params[1])

    @property
    def principal_point(self) -> tuple[float, float]:
        offset = 1 if self.model in SINGLE_FOCAL_MODELS else 2
        return (self.params[offset], self.params[offset + 1])

    @property
    def K(self) -> NDArray[np.float64]:
        """3x3 intrinsic matrix; distortion, if any, is applied by :meth:`project`."""
        (fx, fy), (cx, cy) = self.focal, self.principal_point
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    @property
    def is_distorted(self) -> bool:
        """Whether pixels differ from a pinhole with the same focal and centre."""
        return camera_models.is_distorted(self.model, self.params)

    def project(self, points: NDArray[np.floating]
                ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """Pixels (M, 2) of camera-frame points (M, 3), and which of them project
        (:mod:`sfmap_format.camera_models`)."""
        return camera_models.project(self.model, self.params, points)

    def unproject(self, pixels: NDArray[np.floating]
                  ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """Unit camera-frame rays (M, 3) through pixels (M, 2), and which are valid."""
        return camera_models.unproject(self.model, self.params, pixels)

    def normalised_rays(self, pixels: NDArray[np.floating]) -> NDArray[np.float64]:
        """``(x / z, y / z)`` of the rays through pixels (M, 2); NaN where a ray is invalid
        or does not point forward."""
        return camera_models.normalised_rays(self.model, self.params, pixels)

    def ideal_pinhole(self) -> Camera:
        """The distortion-free pinhole with this camera's focal lengths, centre and size."""
        (fx, fy), (cx, cy) = self.focal, self.principal_point
        return Camera.pinhole(self.camera_id, self.width, self.height, fx, fy, cx, cy)

    def ideal_pixels(self, pixels: NDArray[np.floating]
                     ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """Pixels (M, 2) moved to :meth:`ideal_pinhole` (distortion removed), and which
        could be (forward rays); pinhole pixels come back unchanged."""
        pixels = np.asarray(pixels, np.float64).reshape(-1, 2)
        if not self.is_distorted:
            return pixels.copy(), np.ones(len(pixels), bool)
        rays = self.normalised_rays(pixels)
        (fx, fy), (cx, cy) = self.focal, self.principal_point
        return rays * [fx, fy] + [cx, cy], np.asarray(np.isfinite(rays).all(axis=1))

    @classmethod
    def pinhole(cls, camera_id: str, width: int, height: int, fx: float, fy: float, cx: float,
                cy: float) -> Camera:
        return cls(camera_id=camera_id, model="PINHOLE", width=width, height=height,
                   params=(float(fx), float(fy), float(cx), float(cy)))

    def resized(self, width: int, height: int) -> Camera:
        """This camera (same model and distortion) for its images resized to ``width x
        height``: focal lengths and principal point scaled, pixel centres kept at integers.
        Single-focal models take the mean of the two scale factors."""
        sx, sy = width / self.width, height / self.height
        params = list(self.params)
        if self.model in SINGLE_FOCAL_MODELS:
            params[0] *= (sx + sy) / 2
            c = 1
        else:
            params[0] *= sx
            params[1] *= sy
            c = 2
        params[c] = (params[c] + 0.5) * sx - 0.5
        params[c + 1] = (params[c + 1] + 0.5) * sy - 0.5
        return Camera(camera_id=self.camera_id, model=self.model, width=width, height=height,
                      params=tuple(params))

    def scaled(self, camera_id: str, width: int, height: int) -> Camera:
        """Pinhole camera for the same view resampled to ``width x height`` (e.g. a depth grid).

        With pixel centres at integers, a pixel ``u`` maps to ``(u + 0.5) * s - 0.5``.
        """
        sx, sy = width / self.width, height / self.height
        (fx, fy), (cx, cy) = self.focal, self.principal_point
        return Camera.pinhole(camera_id, width, height, fx * sx, fy * sy,
                              (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5)

    def to_dict(self) -> dict[str, Any]:
        return {"camera_id": self.camera_id, "model": self.model, "width": self.width,
                "height": self.height, "params": list(self.params)}

    @classmethod
    def from_dict(cls, data: Any, index: int = 0, strict: bool = True) -> Camera:
        f = Fields(data, f"cameras[{index}]", "CAM-1", strict)
        params = f.list("params")
        if not all(isinstance(p, (int, float)) and not isinstance(p, bool) for p in params):
            raise f.error("params", "parameters must be numbers", "CAM-2")
        camera = cls(camera_id=f.str("camera_id"), model=f.str("model"),
                     width=f.int("width"), height=f.int("height"),
                     params=tuple(float(p) for p in params))
        f.done()
        return camera


@dataclass(frozen=True, kw_only=True)
class Session:
    """One recording (spec SESS): who recorded what, when, with which sensors."""

    session_id: str
    name: str = ""
    sensor: str = ""
    source: str = ""
    time_start_ns: int | None = None
    time_end_ns: int | None = None
    time_system: str = "unknown"

    def __post_init__(self) -> None:
        check_id(self.session_id, "session id", f"sessions[{self.session_id}]")
        if self.time_system not in TIME_SYSTEMS:
            raise FormatError(f"time system {self.time_system!r} is not one of "
                              f"{', '.join(TIME_SYSTEMS)}", requirement="TIME-1",
                              location=f"sessions[{self.session_id}].time_system")
        if (self.time_start_ns is not None and self.time_end_ns is not None
                and self.time_end_ns < self.time_start_ns):
            raise FormatError("time_end_ns is before time_start_ns", requirement="SESS-2",
                              location=f"sessions[{self.session_id}].time_end_ns")

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"session_id": self.session_id, "name": self.name,
                               "sensor": self.sensor, "source": self.source,
                               "time_system": self.time_system}
        if self.time_start_ns is not None:
            out["time_start_ns"] = self.time_start_ns
        if self.time_end_ns is not None:
            out["time_end_ns"] = self.time_end_ns
        return out

    @classmethod
    def from_dict(cls, data: Any, index: int = 0, strict: bool = True) -> Session:
        f = Fields(data, f"sessions[{index}]", "SESS-1", strict)
        session = cls(session_id=f.str("session_id"), name=f.str("name", ""),
                      sensor=f.str("sensor", ""), source=f.str("source", ""),
                      time_start_ns=f.int("time_start_ns", required=False),
                      time_end_ns=f.int("time_end_ns", required=False),
                      time_system=f.str("time_system", "unknown"))
        f.done()
        return session


@dataclass(frozen=True, kw_only=True)
class ModelCard:
    """Identity of the model that produced a descriptor set (spec DESC-3).

    Two sets are comparable only when ``name``, ``version``, ``dim`` and ``weights_sha256``
    agree; ``preprocessing`` records input size, mean/std and colour order.
    """

    name: str
    version: str
    dim: int
    metric: Literal["cosine", "l2", "inner_product"] = "cosine"
    normalization: Literal["l2", "none"] = "l2"
    preprocessing: dict[str, Any] = field(default_factory=dict)
    weights_sha256: str = ""
    description: str = ""

    def __post_init__(self) -> None:
        if self.dim < 1:
            raise FormatError(f"descriptor dim must be positive, got {self.dim}",
                              requirement="DESC-3", location="model_card.dim")
        if self.metric not in ("cosine", "l2", "inner_product"):
            raise FormatError(f"unknown metric {self.metric!r}", requirement="DESC-3",
                              location="model_card.metric")
        if self.normalization not in ("l2", "none"):
            raise FormatError(f"unknown normalization {self.normalization!r}",
                              requirement="DESC-3", location="model_card.normalization")

    @property
    def identity(self) -> tuple[str, str, int, str]:
        return (self.name, self.version, self.dim, self.weights_sha256)

    def describe(self) -> str:
        digest = self.weights_sha256[:12] or "no digest"
        return f"{self.name} {self.version} ({self.dim}-D, weights {digest})"

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "version": self.version, "dim": self.dim,
                "metric": self.metric, "normalization": self.normalization,
                "preprocessing": dict(self.preprocessing), "weights_sha256": self.weights_sha256,
                "description": self.description}

    @classmethod
    def from_dict(cls, data: Any, location: str = "model_card", strict: bool = True) -> ModelCard:
        f = Fields(data, location, "DESC-3", strict)
        card = cls(name=f.str("name"), version=f.str("version"), dim=f.int("dim"),
                   metric=f.str("metric", "cosine"), normalization=f.str("normalization", "l2"),
                   preprocessing=f.object("preprocessing", required=False),
                   weights_sha256=f.str("weights_sha256", ""),
                   description=f.str("description", ""))
        f.done()
        return card


@dataclass(frozen=True, kw_only=True)
class DescriptorSetInfo:
    """One descriptor set: an N x D matrix, row i for frame i, plus query-time parameters."""

    name: str
    card: ModelCard
    dtype: Literal["float16", "float32"] = "float16"
    params: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        check_id(self.name, "descriptor set name", f"descriptor_sets[{self.name}]", "DESC-1")
        if self.dtype not in ("float16", "float32"):
            raise FormatError(f"descriptor dtype must be float16 or float32, got {self.dtype}",
                              requirement="DESC-2", location=f"descriptor_sets[{self.name}].dtype")
        for param in self.params:
            check_id(param, "descriptor parameter", f"descriptor_sets[{self.name}].params",
                     "DESC-4")

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "model_card": self.card.to_dict(), "dtype": self.dtype,
                "params": list(self.params)}

    @classmethod
    def from_dict(cls, data: Any, index: int = 0, strict: bool = True) -> DescriptorSetInfo:
        location = f"descriptor_sets[{index}]"
        f = Fields(data, location, "DESC-1", strict)
        info = cls(name=f.str("name"),
                   card=ModelCard.from_dict(f.object("model_card"), f"{location}.model_card",
                                            strict),
                   dtype=f.str("dtype", "float16"),
                   params=tuple(f.str_list("params", required=False)))
        f.done()
        return info


@dataclass(frozen=True, kw_only=True)
class ProvenanceEntry:
    """One operation in the map's append-only history (spec PROV)."""

    operation: str
    time_utc: str
    tool: str
    tool_version: str
    parameters: dict[str, Any] = field(default_factory=dict)
    inputs: tuple[dict[str, Any], ...] = ()
    result: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"operation": self.operation, "time_utc": self.time_utc, "tool": self.tool,
                "tool_version": self.tool_version, "parameters": dict(self.parameters),
                "inputs": [dict(i) for i in self.inputs], "result": dict(self.result)}

    @classmethod
    def from_dict(cls, data: Any, index: int = 0, strict: bool = True) -> ProvenanceEntry:
        f = Fields(data, f"provenance[{index}]", "PROV-1", strict)
        inputs = f.list("inputs", required=False)
        if not all(isinstance(i, dict) for i in inputs):
            raise f.error("inputs", "inputs must be objects")
        entry = cls(operation=f.str("operation"), time_utc=f.str("time_utc"), tool=f.str("tool"),
                    tool_version=f.str("tool_version"),
                    parameters=f.object("parameters", required=False),
                    inputs=tuple(inputs), result=f.object("result", required=False))
        f.done()
        return entry


@dataclass(frozen=True, kw_only=True)
class Extension:
    """A namespaced extension group (spec EXT): JSON ``data`` plus named arrays.

    A reader that does not know ``name`` refuses the file when ``must_understand`` is true and
    otherwise keeps the group, copying it through unchanged when it rewrites the map.
    """

    name: str
    version: str = "1"
    must_understand: bool = False
    data: dict[str, Any] = field(default_factory=dict)
    arrays: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not EXTENSION_NAME_PATTERN.match(self.name):
            raise FormatError(f"extension name {self.name!r} is not namespaced "
                              "(e.g. org.example.name)", requirement="EXT-1",
                              location=f"extensions[{self.name}]")
        for array in self.arrays:
            check_id(array, "extension array", f"extensions[{self.name}].arrays", "EXT-1")

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "version": self.version,
                "must_understand": self.must_understand, "data": dict(self.data),
                "arrays": list(self.arrays)}

    @classmethod
    def from_dict(cls, data: Any, index: int = 0, strict: bool = True) -> Extension:
        f = Fields(data, f"extensions[{index}]", "EXT-1", strict)
        ext = cls(name=f.str("name"), version=f.str("version", "1"),
                  must_understand=f.bool("must_understand"),
                  data=f.object("data", required=False),
                  arrays=tuple(f.str_list("arrays", required=False)))
        f.done()
        return ext


@dataclass(frozen=True, kw_only=True)
class Frame:
    """Metadata of one structure frame, as passed to a writer or returned by a reader.

    ``t_world_cam`` (3,) and ``q_world_cam`` (4, w x y z) give ``T_world_cam``;
    ``pose_covariance`` is 6x6 over (tx, ty, tz, rx, ry, rz) with the rotation as a small
    rotation vector applied on the left, in the world frame (metres, radians), or None.
    """

    frame_id: str
    session_id: str
    camera_id: str
    timestamp_ns: int
    t_world_cam: NDArray[np.float64]
    q_world_cam: NDArray[np.float64]
    time_system: str = "unknown"
    pose_covariance: NDArray[np.float64] | None = None
    scores: dict[str, float] = field(default_factory=dict)
    image_quality: int = -1
    depth_camera_id: str | None = None
    depth_unit_m: float | None = None
    #: Regions replaced in the image per redaction class (spec REDACT, since 1.5); a class
    #: the image was not examined for is absent.
    redaction: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        location = f"frames[{self.frame_id}]"
        check_id(self.frame_id, "frame id", location)
        t = np.asarray(self.t_world_cam, dtype=np.float64).reshape(-1)
        q = np.asarray(self.q_world_cam, dtype=np.float64).reshape(-1)
        if t.shape != (3,) or q.shape != (4,):
            raise FormatError("t_world_cam must have 3 values and q_world_cam 4",
                              requirement="POSE-1", location=location)
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
            raise FormatError("pose contains NaN or infinity", requirement="POSE-1",
                              location=f"{location}.t_world_cam")
        if abs(np.linalg.norm(q) - 1.0) > QUAT_NORM_TOLERANCE:
            raise FormatError(f"q_world_cam has norm {np.linalg.norm(q):.9f}, expected 1",
                              requirement="POSE-2", location=f"{location}.q_world_cam")
        object.__setattr__(self, "t_world_cam", t)
        object.__setattr__(self, "q_world_cam", q)
        if self.time_system not in TIME_SYSTEMS:
            raise FormatError(f"time system {self.time_system!r} is not one of "
                              f"{', '.join(TIME_SYSTEMS)}", requirement="TIME-1",
                              location=f"{location}.time_system")
        if self.pose_covariance is not None:
            cov = np.asarray(self.pose_covariance, dtype=np.float64)
            if cov.shape != (6, 6) or not np.all(np.isfinite(cov)) or not np.allclose(
                    cov, cov.T, rtol=1e-9, atol=1e-12):
                raise FormatError("pose_covariance must be a finite symmetric 6x6 matrix",
                                  requirement="POSE-3", location=f"{location}.pose_covariance")
            object.__setattr__(self, "pose_covariance", cov)
        for name, value in self.scores.items():
            if not SCORE_NAME_PATTERN.match(name):
                raise FormatError(f"score name {name!r} does not match "
                                  f"{SCORE_NAME_PATTERN.pattern}", requirement="SCORE-1",
                                  location=f"{location}.scores")
            if not isinstance(value, (int, float)):
                raise FormatError(f"score {name} must be a number", requirement="SCORE-1",
                                  location=f"{location}.scores.{name}")
        for name, count in self.redaction.items():
            if isinstance(count, bool) or not isinstance(count, int) or count < 0:
                raise FormatError(f"redaction count {name} must be an integer >= 0 (a class "
                                  "the image was not examined for is left out)",
                                  requirement="REDACT-3", location=f"{location}.redaction")
        if (self.depth_camera_id is None) != (self.depth_unit_m is None):
            raise FormatError("depth_camera_id and depth_unit_m go together",
                              requirement="DEPTH-3", location=location)
        if self.depth_unit_m is not None and not (
                math.isfinite(self.depth_unit_m) and self.depth_unit_m > 0):
            raise FormatError(f"depth_unit_m must be positive, got {self.depth_unit_m}",
                              requirement="DEPTH-3", location=f"{location}.depth_unit_m")

    @property
    def T_world_cam(self) -> NDArray[np.float64]:
        from .pose import pose_matrix
        return pose_matrix(self.t_world_cam, self.q_world_cam)
