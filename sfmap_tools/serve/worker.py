"""A localizer worker process of ``sfmap serve``: the map opened once, one track per session.

The server talks to each worker over a pipe with ``(request_id, op, session, payload)``
messages and gets ``(request_id, ok, result)`` back, one at a time and in order, so the
requests of a session (pinned to one worker) run in the order they arrived. Nothing but
bytes, numbers and strings crosses the pipe.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import cv2
import numpy as np

from sfmap_format import Camera, FormatError
from sfmap_format.tiles import is_tileset_path

from ..common.imageio import decode_image_bytes, image_header
from ..localize import LocalizerConfig, LocalizerError, LocalizerWarning, Track, open_localizer
from .geopose import camera_geopose

__all__ = ["RequestError", "serve_worker"]


@dataclass
class RequestError(Exception):
    """A request the worker cannot serve: HTTP status, the field at fault, why."""

    status: int
    field: str | None
    message: str

    def to_dict(self) -> dict[str, Any]:
        return {"status": self.status, "field": self.field, "error": self.message}


class _Worker:
    def __init__(self, map_path: str, config: LocalizerConfig, tiled: dict[str, Any]) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", LocalizerWarning)  # said per request instead
            self.localizer = open_localizer(map_path, config, **tiled)
        self.tiled = is_tileset_path(map_path)
        self.name = map_path.rstrip("/").rsplit("/", 1)[-1]  # never the server's folders
        self.tracks: dict[str, Track] = {}
        datum = self.localizer.map.datum
        self.scale = "metric" if self.tiled or datum.is_metric else "unknown"

    def handle(self, op: str, session: str | None, payload: Any) -> Any:
        if op == "open":
            self.tracks[str(session)] = Track()
            return {}
        if op == "close":
            self.tracks.pop(str(session), None)
            return {}
        if op == "map":
            return self.describe()
        if op == "localize":
            track = Track() if session is None else self.tracks.get(session)
            if track is None:
                raise RequestError(404, "session", f"no session {session} on this worker")
            return self.localize(track, **payload)
        raise RequestError(400, None, f"unknown operation {op!r}")

    def describe(self) -> dict[str, Any]:
        """What ``GET /map`` says: datum, frames, extent, descriptor sets, image codecs."""
        localizer = self.localizer
        if self.tiled:
            tileset = localizer.tileset  # type: ignore[attr-defined]
            datum = tileset.grid.datum
            frames = sum(t.owned_count or 0 for t in tileset.tiles)
            extra: dict[str, Any] = {"tiles": len(tileset.tiles)}
        else:
            datum, frames, extra = localizer.map.datum, len(localizer.map.frames.frame_id), {}
            manifest = localizer.map.manifest  # type: ignore[attr-defined]
            extra["image_codecs"] = list(manifest.image_codecs)
            centres = localizer.map.frames.T_world_cam[:, :3, 3]
            extra["extent_enu"] = {"min": centres.min(0).tolist(), "max": centres.max(0).tolist()}
        return {"name": self.name, "datum": datum.to_dict(), "scale": self.scale,
                "frames": frames, "descriptor_sets": sorted(localizer.map.descriptor_sets),
                "descriptor_set": localizer.set_name, "features": localizer.config.features,
                **extra}

    def localize(self, track: Track, image: bytes, timestamp_ns: int,
                 odometry: list[list[float]] | None, camera: dict[str, Any] | None,
                 prior: tuple[float, float, float] | None) -> dict[str, Any]:
        config = self.localizer.config
        width, height, orientation = image_header(image)
        if width == 0:
            raise RequestError(415, "image", "not a JPEG, PNG or WebP image")
        if width * height > config.max_pixels:
            raise RequestError(413, "image", f"{width}x{height} is above the pixel budget "
                                             f"({config.max_pixels} pixels)")
        decoded = decode_image_bytes(image, cv2.IMREAD_COLOR, config.max_pixels)
        if decoded is None:
            raise RequestError(415, "image", "the image data cannot be decoded")
        rgb = np.asarray(cv2.cvtColor(np.asarray(decoded, np.uint8), cv2.COLOR_BGR2RGB), np.uint8)
        query_camera = None
        if camera is not None:
            try:
                query_camera = Camera.from_dict(camera)
            except (FormatError, KeyError, TypeError, ValueError) as exc:
                raise RequestError(422, "camera", f"not a camera ({exc})") from None
        pose = None if odometry is None else np.asarray(odometry, np.float64)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", LocalizerWarning)
            try:
                result = self.localizer.localize(rgb, timestamp_ns, pose, query_camera,
                                                 orientation=orientation, track=track,
                                                 prior=prior)
            except LocalizerError as exc:
                raise RequestError(422, "odometry" if "odometry" in str(exc) else None,
                                   str(exc)) from None
        row = {**result.to_row(), "scale": self.scale}
        geopose = (None if result.T_world_cam is None
                   else camera_geopose(result.T_world_cam, self.localizer.map.datum))
        return {"result": row, "geopose": geopose,
                "warnings": list(dict.fromkeys(str(w.message) for w in caught))}


def serve_worker(connection: Connection, map_path: str, config: LocalizerConfig,
                 tiled: dict[str, Any]) -> None:
    """A worker's life: open the map, say ready (or why not), then answer until told to
    stop (``None``) or the pipe closes."""
    try:
        worker = _Worker(map_path, config, tiled)
    except Exception as exc:  # noqa: BLE001 - reported to the server, which exits with it
        connection.send(("failed", str(exc) or type(exc).__name__))
        return
    connection.send(("ready", None))
    while True:
        try:
            message = connection.recv()
        except (EOFError, OSError):
            break
        if message is None:
            break
        request_id, op, session, payload = message
        try:
            reply = (request_id, True, worker.handle(op, session, payload))
        except RequestError as exc:
            reply = (request_id, False, exc.to_dict())
        except Exception as exc:  # noqa: BLE001 - one bad request must not end the worker
            reply = (request_id, False, {"status": 500, "field": None,
                                         "error": f"internal error: {type(exc).__name__}"})
        connection.send(reply)
    worker.localizer.close()
