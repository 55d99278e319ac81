"""The localizer an app embeds: query image (+ odometry) in, geo-pose with a status out.

``Localizer.from_map(path, config)`` opens a map that has depth and a descriptor set from a
built-in model (``vlad-rootsift``, see ``sfmap describe``); ``localize(image, timestamp_ns,
odometry)`` runs coarse retrieval (SAS over the query history when odometry is given, else
single-frame), local feature matching against the retrieved frame, PnP, and the multi-frame
factor graph, and returns a :class:`LocalizationResult`. Every failure is a status with no
pose; nothing is shared between two localizers, so several maps can be used in one process.
"""

from __future__ import annotations

import os
import time
import warnings
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Self

import cv2
import numpy as np
from numpy.typing import NDArray

from sfmap_format import Camera, open_map
from sfmap_format.geodesy import enu2geodetic
from sfmap_format.pose import is_rotation_matrix, pose_parts
from sfmap_format.tiles import is_tileset_path

from ..common.orientation import turned_pose
from ..describe.features import FeatureExtractor, Features, SiftFeatures
from ..describe.models import OnnxMatcher
from ..describe.vlad import VladModel
from .config import (
    ASPECT_TOLERANCE,
    STATUSES,
    LocalizerConfig,
    LocalizerError,
    LocalizerWarning,
    check_config,
    check_prior,
    query_side,
    sift_extractor,
)
from .fgo import PIXEL_SIGMA, WindowFrame, optimise_window
from .geometry import PnPResult, lift, solve_pnp
from .mapview import MapView
from .retrieval import MapIndex, naive_multiframe, sas, top_k

__all__ = ["STATUSES", "LocalizationResult", "Localizer", "LocalizerConfig", "LocalizerError",
           "Track"]

Array = NDArray[np.float64]
#: A map frame's features, their 3-D points in its camera, which could be lifted, and the
#: relative depth sigma of each (NaN unknown).
MapFeatures = tuple[Features, Array, NDArray[np.bool_], Array]
#: ``feature_scale`` takes no image below this many pixels on its longer side (a 256 px image
#: keeps its size; 512 x 384 is extracted at 384 px, where it still localizes as well).
MIN_FEATURE_SIDE = 384

@dataclass
class LocalizationResult:
    status: str
    timestamp_ns: int
    T_world_cam: Array | None = None
    lat_deg: float | None = None
    lon_deg: float | None = None
    height_m: float | None = None
    heading_deg: float | None = None
    inliers: int = 0
    covariance: Array | None = None
    retrieved_frame_id: str | None = None
    retrieval_method: str = ""
    retrieval_score: float | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    #: Why the status is what it is, for statuses that refuse the input (e.g. bad_image).
    detail: str = ""

    def to_row(self) -> dict[str, Any]:
        """A flat record (CSV / JSON) of the result."""
        row: dict[str, Any] = {"timestamp_ns": self.timestamp_ns, "status": self.status,
                               "detail": self.detail,
                               "retrieved_frame_id": self.retrieved_frame_id or "",
                               "retrieval": self.retrieval_method,
                               "retrieval_score": self.retrieval_score, "inliers": self.inliers,
                               "lat_deg": self.lat_deg, "lon_deg": self.lon_deg,
                               "height_m": self.height_m, "heading_deg": self.heading_deg}
        t, q = (None, None) if self.T_world_cam is None else pose_parts(self.T_world_cam)
        for k, axis in enumerate("xyz"):
            row[f"t_{axis}"] = None if t is None else float(t[k])
        for k, axis in enumerate("wxyz"):
            row[f"q_{axis}"] = None if q is None else float(q[k])
        row["sigma_xy_m"] = (None if self.covariance is None
                             else float(np.sqrt(self.covariance[0, 0] + self.covariance[1, 1])))
        for stage, ms in self.timings_ms.items():
            row[f"ms_{stage}"] = round(ms, 2)
        return row


@dataclass
class _Query:
    descriptor: NDArray[np.float32]
    odometry: Array | None
    window: WindowFrame | None


@dataclass(frozen=True)
class _Attempt:
    """PnP of a query against map frame ``frame`` (or several pooled, ``frames``): the
    query pixels (ideal pinhole) matched to map points with depth, those points in their map
    camera (``local``, with the camera's pose per point) and in the world, their depth
    sigmas, and the counts at each step."""

    frame: int
    pnp: PnPResult
    pixels: NDArray[np.floating]
    local: Array
    world: Array
    sigmas: Array
    T_world_maps: Array
    counts: str
    frames: int = 1


@dataclass
class Track:
    """What makes a query depend on the ones before it: the query history (SAS), the
    factor-graph window and the last fix (where a tiled localizer looks). A localizer keeps
    its own (``Localizer.track``); a server keeps one per device and passes it to
    :meth:`Localizer.localize`, so that devices share the map and its feature cache, never
    their histories."""

    history: list[_Query] = field(default_factory=list)
    window: list[_Query] = field(default_factory=list)
    #: The last fix and the odometry it came with.
    last_fix: tuple[Array, Array | None] | None = None


class Localizer:
    """Localizes query images against one map (see the module docstring)."""

    def __init__(self, sfmap: MapView, config: LocalizerConfig, model: Any,
                 set_name: str, extractor: FeatureExtractor | None = None,
                 matcher: OnnxMatcher | None = None) -> None:
        self.map = sfmap
        self.config = config
        self.model = model
        self.extractor = extractor or sift_extractor(config)
        #: What extracts an image with too few features again (see :meth:`_again_if_weak`).
        self._weak_extractor: FeatureExtractor = self.extractor
        if isinstance(self.extractor, SiftFeatures):
            self._weak_extractor = replace(self.extractor, contrast_threshold=min(
                self.extractor.contrast_threshold, config.weak_sift_contrast))
        self.matcher = matcher
        self.set_name = set_name
        table = sfmap.frames
        self.index = MapIndex(sfmap.descriptors(set_name), table.T_world_cam)
        self._features: OrderedDict[str, MapFeatures] = OrderedDict()
        #: Map frames whose features a background thread is computing (see _prefetch).
        self._pending: dict[str, Future[MapFeatures]] = {}
        self._prefetcher: ThreadPoolExecutor | None = None
        self.track = Track()
        self._said: set[str] = set()
        self._scaled: dict[tuple[int, int], Camera] = {}
        self._check_model_fit()

    @classmethod
    def from_map(cls, path: str | os.PathLike[str], config: LocalizerConfig = LocalizerConfig()
                 ) -> Localizer:
        """Open a map file (a tile-set manifest: :func:`sfmap_tools.localize.open_localizer`,
        which opens either)."""
        check_config(config)
        if is_tileset_path(path):  # the old way to open a tile set: see open_localizer
            import importlib

            warnings.warn("Localizer.from_map of a tile set is deprecated (removed in the next "
                          "minor release): use sfmap_tools.localize.open_localizer",
                          DeprecationWarning, stacklevel=2)
            tiles = importlib.import_module("sfmap_tools.localize.tiles")
            return tiles.TiledLocalizer.open(path, config)  # type: ignore[no-any-return]
        sfmap = open_map(Path(path))
        try:
            model, name, extractor, matcher = query_side(sfmap, config, path)
        except BaseException:
            sfmap.close()
            raise
        return cls(sfmap, config, model, name, extractor, matcher)

    def close(self) -> None:
        if self._prefetcher is not None:
            self._prefetcher.shutdown(wait=True, cancel_futures=True)
            self._prefetcher = None
        self.map.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def default_camera(self) -> Camera:
        return self.map.cameras[str(self.map.frames.camera_id[0])]

    def _warn_once(self, key: str, message: str) -> None:
        if key not in self._said:
            self._said.add(key)
            warnings.warn(message, LocalizerWarning, stacklevel=3)

    def _check_model_fit(self) -> None:
        """Warn about configurations that run but waste time or accuracy."""
        if self.config.features != "sift" and not (
                isinstance(self.model, VladModel) and self.model.shares(self.extractor)):
            self._warn_once("two-extractions", (
                f"features {self.config.features!r} with descriptor set {self.set_name!r} "
                f"({self.map.descriptor_sets[self.set_name].card.describe()}): each query is "
                "also run through the set's own model, two extractions per query; add a set "
                f"made from the same features (sfmap describe --local {self.config.features})"))

    def _check_input_aspect(self, camera: Camera) -> None:
        """A model with a fixed input size stretches images of another aspect ratio."""
        spec = getattr(self.extractor, "input", None)
        if not isinstance(spec, dict) or "width" not in spec:
            return
        graph = int(spec["width"]) / int(spec["height"])
        if abs(graph / (camera.width / camera.height) - 1) > ASPECT_TOLERANCE:
            self._warn_once(f"aspect-{camera.width}x{camera.height}", (
                f"{self.extractor.name} was exported at {spec['width']}x{spec['height']}; "
                f"{camera.width}x{camera.height} queries are stretched to it, which costs "
                "matches: export it at the query aspect (sfmap models export "
                f"{self.extractor.name} --width W --height H, multiples of 32)"))

    def query_camera(self, height: int, width: int) -> Camera:
        """The camera of a query image of this size when the caller gives none: the map's
        camera, or its intrinsics scaled to the size when the aspect ratio agrees within
        ``ASPECT_TOLERANCE`` (warned once); raises :class:`LocalizerError` otherwise."""
        camera = self.default_camera
        if (height, width) == (camera.height, camera.width):
            return camera
        if (height, width) in self._scaled:
            return self._scaled[(height, width)]
        ratio = (width / height) / (camera.width / camera.height)
        if abs(ratio - 1) > ASPECT_TOLERANCE:
            raise LocalizerError(
                f"query image is {width}x{height}, the map camera {camera.camera_id} is "
                f"{camera.width}x{camera.height} with another aspect ratio: give the query "
                "camera (Localizer.localize(camera=...), sfmap localize --camera FILE)")
        scaled = camera.resized(width, height)
        self._warn_once(f"scaled-{width}x{height}", (
            f"query images are {width}x{height}, the map camera {camera.camera_id} is "
            f"{camera.width}x{camera.height}: using its intrinsics scaled to the query size; "
            "give the query camera (--camera FILE) if it is another camera"))
        self._scaled[(height, width)] = scaled
        return scaled

    # -- map side ---------------------------------------------------------------------
    def _map_features(self, i: int, weak: bool = False) -> MapFeatures:
        """A map frame's features, their lifted 3-D points, which lifted, and the relative
        depth sigma of each (NaN unknown) (LRU cache; a prefetched frame's are waited for).
        ``weak``: as a weakly textured query's retry wants them (:meth:`_again_if_weak`)."""
        key = str(self.map.frames.frame_id[i])  # ids survive a change of map (tile window)
        if weak:
            found = self._features.get(key)
            if found is not None and not self._weak(found[0]):
                return found  # enough features already: the same ones
            key += "#weak"
        if key in self._features:
            self._features.move_to_end(key)
            return self._features[key]
        pending = None if weak else self._pending.pop(key, None)
        entry = pending.result() if pending is not None else self._lift_features(
            *self._map_inputs(i), weak=weak)
        self._remember_features(key, entry)
        return entry

    def _remember_features(self, key: str, entry: MapFeatures) -> None:
        self._features[key] = entry
        if len(self._features) > self.config.feature_cache:
            self._features.popitem(last=False)

    def _map_inputs(self, i: int) -> tuple[NDArray[np.uint8], Camera, Any, Camera | None,
                                            Any]:
        """What lifting frame ``i``'s features needs, read from the map (on the caller's
        thread: the map's file handles are not shared with the prefetch thread)."""
        frame = self.map.frame(i)
        depth = self.map.depth(i)
        grid = None if depth is None else self.map.cameras[str(frame.depth_camera_id)]
        return (self.map.image(i), self.map.cameras[frame.camera_id],
                None if depth is None else depth.metres, grid,
                None if depth is None else self.map.depth_sigma(i))

    def _lift_features(self, image: NDArray[np.uint8], camera: Camera, depth_m: Any,
                       grid: Camera | None, sigma: Any, weak: bool = False) -> MapFeatures:
        """Features of a map image (``weak``: see :meth:`_map_features`) and their 3-D
        points from its depth (thread-safe: it reads nothing from the map)."""
        features, scale = self._extract(image)
        if weak:
            features, _ = self._again_if_weak(image, features, scale)
        features = self._matchable(features)
        if depth_m is None or grid is None:
            count = len(features.keypoints)
            return (features, np.full((count, 3), np.nan), np.zeros(count, bool),
                    np.full(count, np.nan))
        points, valid, sigmas = lift(features.keypoints, camera, depth_m, grid, sigma=sigma)
        with np.errstate(invalid="ignore"):
            valid &= ~(sigmas > self.config.max_depth_sigma)
        return features, points, valid, sigmas

    def _prefetch(self, around: int) -> None:
        """Start computing, on a background thread, the features of the map frames the next
        query will most likely be matched against (those nearest ``around`` facing its way)
        that are neither cached nor under way: at a 10 Hz camera the thread works while the
        caller waits for the next image, so a frame met for the first time costs no SIFT."""
        if self.config.prefetch <= 0:
            return
        for key, done in [(k, f) for k, f in self._pending.items() if f.done()]:
            del self._pending[key]
            if done.exception() is None:  # a failure is met again, and said, when matched
                self._remember_features(key, done.result())
        ahead = self._match_candidates(around, self.config.match_candidates
                                       + self.config.prefetch)
        ids = self.map.frames.frame_id
        todo = [j for j in ahead if str(ids[j]) not in self._features
                and str(ids[j]) not in self._pending][:self.config.prefetch]
        if not todo:
            return
        if self._prefetcher is None:
            self._prefetcher = ThreadPoolExecutor(max_workers=1,
                                                  thread_name_prefix="sfmap-prefetch")
        for j in todo:
            self._pending[str(ids[j])] = self._prefetcher.submit(self._lift_features,
                                                                *self._map_inputs(j))

    # -- query side -------------------------------------------------------------------
    def _remember(self, track: Track, query: _Query) -> None:
        """Append the query to the history. Entries before the newest stay at least
        ``history_spacing_m`` apart in odometry: a newest entry that came closer than that to
        its predecessor is replaced by the next query."""
        history = track.history
        if len(history) >= 2 and _spacing(history[-1], history[-2]) < \
                self.config.history_spacing_m:
            history.pop()
        history.append(query)
        del history[:-self.config.sas_length]

    def _retrieve(self, track: Track, query: _Query) -> tuple[int, str, float]:
        config = self.config
        with_odometry = [q for q in track.history if q.odometry is not None]
        if config.retrieval == "sas" and len(with_odometry) >= 2 and query.odometry is not None:
            poses = np.stack([np.asarray(q.odometry) for q in with_odometry])
            result = sas(self.index, [q.descriptor for q in with_odometry], poses,
                         config.sas_candidates, config.yaw_offsets_deg,
                         config.distance_gate_m, config.heading_gate_deg)
            return result.frame_index, "sas", result.score
        if config.retrieval == "naive" and len(track.history) >= 2:
            result = naive_multiframe(self.index, [q.descriptor for q in track.history])
            return result.frame_index, "naive", result.score
        best = int(top_k(self.index, query.descriptor, 1)[0])
        cos = float(np.asarray(self.index.descriptors[best], np.float32) @ query.descriptor)
        return best, "single", float(np.sqrt(max(2 - 2 * cos, 0.0)))

    def localize(self, image: NDArray[np.uint8], timestamp_ns: int,
                 odometry: Array | None = None, camera: Camera | None = None,
                 orientation: int = 1, track: Track | None = None, *,
                 prior: tuple[float, float, float] | None = None) -> LocalizationResult:
        """Localize one query image (RGB, H x W x 3 uint8, or grey) taken at ``timestamp_ns``;
        ``odometry`` is its camera-to-odometry pose in any local frame (relative use only).

        Without ``camera``, an image of the map camera's shape turned a quarter (a phone held
        the other way) is turned back, localized, and its pose turned with it; ``orientation``
        (the EXIF tag the displayed image was read with: 6 or 8) says which way, 6 when
        unknown. ``track`` is the device's history (default: the localizer's own).
        ``prior`` (latitude, longitude, radius in metres: a GNSS fix) is where to look: a
        tile set opens the tiles within it (:class:`~.tiles.TiledLocalizer`); a map file is
        searched whole, so it changes nothing here, and one call serves both."""
        if prior is not None:
            check_prior(prior)
        track = self.track if track is None else track
        image = np.asarray(image)
        turns = 0 if camera is not None else self._quarter_turns(image.shape, orientation)
        if not turns:
            return self._localize(image, timestamp_ns, odometry, camera, track)
        if odometry is not None and np.shape(odometry) == (4, 4):
            odometry = turned_pose(np.asarray(odometry, np.float64), -turns)
        result = self._localize(np.ascontiguousarray(np.rot90(image, k=turns)), timestamp_ns,
                                odometry, None, track)
        if result.T_world_cam is not None:
            result.T_world_cam = turned_pose(result.T_world_cam, turns)
            self._geo(result)
        result.detail = "; ".join(filter(None, [result.detail, (
            f"query turned {90 * turns} degrees clockwise from the map camera "
            f"({image.shape[1]}x{image.shape[0]}), localized turned back")]))
        return result

    def _quarter_turns(self, shape: tuple[int, ...], orientation: int) -> int:
        """Clockwise quarter turns from the map camera to a query of ``shape`` (0 unless it
        has the camera's aspect ratio only once turned)."""
        if len(shape) < 2 or min(shape[:2]) < 1:
            return 0
        camera, (height, width) = self.default_camera, shape[:2]
        aspect = camera.width / camera.height
        if abs((width / height) / aspect - 1) <= ASPECT_TOLERANCE or \
                abs((height / width) / aspect - 1) > ASPECT_TOLERANCE:
            return 0
        return 3 if orientation == 8 else 1

    def _localize(self, image: NDArray[np.uint8], timestamp_ns: int, odometry: Array | None,
                  camera: Camera | None, track: Track) -> LocalizationResult:
        timings: dict[str, float] = {}
        start = time.perf_counter()
        image = np.asarray(image)
        if image.ndim == 3 and image.shape[2] in (1, 4):  # grey with a channel axis, RGBA
            image = image[..., 0] if image.shape[2] == 1 else image[..., :3]
        if image.dtype != np.uint8 or image.ndim not in (2, 3) or (
                image.ndim == 3 and image.shape[2] != 3) or min(image.shape[:2]) < 8:
            return LocalizationResult("bad_image", timestamp_ns, timings_ms=timings,
                                      detail=f"expected a uint8 H x W grey or H x W x 3 RGB "
                                             f"image, got {image.dtype} of shape {image.shape}")
        if image.shape[0] * image.shape[1] > self.config.max_pixels:
            return LocalizationResult("bad_image", timestamp_ns, timings_ms=timings,
                                      detail=f"{image.shape[1]}x{image.shape[0]} is above the "
                                             f"pixel budget ({self.config.max_pixels})")
        if odometry is not None:
            odometry = np.asarray(odometry, np.float64)
            if odometry.shape != (4, 4) or not np.isfinite(odometry).all() or \
                    not is_rotation_matrix(odometry[:3, :3], 1e-3):
                raise LocalizerError(f"odometry must be a finite 4 x 4 rigid transform "
                                     f"(camera-to-odometry), got shape {odometry.shape}")
        try:
            camera = camera or self.query_camera(*image.shape[:2])
        except LocalizerError as exc:
            return LocalizationResult("bad_image", timestamp_ns, timings_ms=timings,
                                      detail=str(exc))
        if image.shape[:2] != (camera.height, camera.width):
            return LocalizationResult("bad_image", timestamp_ns, timings_ms=timings,
                                      detail=f"image is {image.shape[1]}x{image.shape[0]}, "
                                             f"its camera {camera.width}x{camera.height}")
        odometry = None if odometry is None else np.asarray(odometry, np.float64)
        self._check_input_aspect(camera)
        if odometry is None and self.config.retrieval == "sas":
            self._warn_once("sas-without-odometry", (
                "retrieval 'sas' needs odometry: queries without it use single-frame "
                "retrieval (give --odometry, or choose --retrieval single)"))
        found, scale = self._extract(image)
        coarser = 1.0 / scale  # keypoints' pixels per feature-image pixel
        timings["features"] = _ms(start)
        mark = time.perf_counter()
        if isinstance(self.model, VladModel) and self.model.shares(self.extractor):
            descriptor = self.model.describe_features(found.descriptors)  # one pass
        else:
            descriptor = self.model.describe(image)
        features = self._matchable(found)
        query = _Query(descriptor, odometry, None)
        timings["descriptor"] = _ms(mark)
        mark = time.perf_counter()
        self._remember(track, query)
        best, method, score = self._retrieve(track, query)
        timings["retrieval"] = _ms(mark)
        mark = time.perf_counter()
        photo = odometry is None  # a stream has odometry and a time budget
        candidates = (self.config.photo_match_candidates if photo
                      else self.config.match_candidates)
        pool = photo and self.config.photo_pool
        attempts = self._attempts(best, candidates, features, camera, coarser, pool=pool)
        if photo and attempts and attempts[-1].pnp.T_world_cam is None and self._weak(found):
            again, scale = self._again_if_weak(image, found, scale)
            if again is not found:  # weak texture: more features, against the map frames'
                coarser = 1.0 / scale
                attempts += [replace(a, counts=f"again at full size: {a.counts}") for a in
                             self._attempts(best, candidates, self._matchable(again), camera,
                                            coarser, weak=True, pool=pool)]
        attempt = attempts[-1] if attempts else None
        used = best if attempt is None else attempt.frame
        pnp = None if attempt is None else attempt.pnp
        timings["matching_pnp"] = _ms(mark)
        result = LocalizationResult("too_few_matches", timestamp_ns,
                                    retrieved_frame_id=str(self.map.frames.frame_id[used]),
                                    retrieval_method=method, retrieval_score=score,
                                    timings_ms=timings)
        mark = time.perf_counter()
        T, covariance, status = None, None, "too_few_matches"
        if pnp is not None and pnp.T_world_cam is not None:
            T, status = pnp.T_world_cam, "ok"
            assert attempt is not None
            inl = pnp.inliers[:self.config.fgo_landmarks]  # bounds the factor graph's size
            query.window = WindowFrame(T, odometry, camera.ideal_pinhole(),
                                       attempt.pixels[inl], attempt.local[inl],
                                       attempt.T_world_maps[inl],
                                       depth_sigmas=attempt.sigmas[inl])
            result.inliers = len(pnp.inliers)
        elif self._can_propagate(track, odometry):
            last = track.window[-1].window
            assert last is not None and last.odometry is not None and odometry is not None
            T = last.T_world_cam @ np.linalg.inv(last.odometry) @ odometry
            query.window = WindowFrame(T, odometry, camera.ideal_pinhole(),
                                       np.zeros((0, 2), np.float32),
                                       np.zeros((0, 3)), np.zeros((0, 4, 4)))
            status = "propagated"
        if query.window is not None and self.config.fgo_window > 1 and odometry is not None:
            track.window.append(query)
            del track.window[:-self.config.fgo_window]
            frames = [q.window for q in track.window if q.window is not None]
            if not any(len(f.pixels) for f in frames):
                T, status = None, "too_few_matches"  # nothing visual left in the window
            elif len(frames) >= 2:
                solution = optimise_window(frames, pixel_sigma=PIXEL_SIGMA * coarser)
                for frame, pose in zip(frames, solution.poses):
                    frame.T_world_cam = pose  # the next solve starts from here
                T, covariance = solution.poses[-1], solution.covariance
                if not solution.converged:
                    status = "not_converged"
        elif odometry is None:
            track.window.clear()
        timings["fgo"] = _ms(mark)
        mark = time.perf_counter()
        self._prefetch(used)  # reads the frames to prefetch here: the caller waits for it
        timings["prefetch"] = _ms(mark)
        timings["total"] = _ms(start)
        result.status = status
        if status == "too_few_matches" and attempts:
            result.detail = (f"fewer than {self.config.min_inliers} PnP inliers against each "
                             f"map frame tried ({'; '.join(a.counts for a in attempts)})")
        elif status == "ok" and attempt is not None and attempt.frames > 1:
            # the pool follows the attempts it pooled (a retry's come after the first's)
            alone = sum(a.pnp.T_world_cam is not None for a in attempts[-1 - attempt.frames:-1])
            result.detail = (f"the matches of {attempt.frames} frames pooled ("
                             f"{alone or 'none'} of them gave a pose alone)")
        if status in ("ok", "propagated"):
            result.T_world_cam, result.covariance = T, covariance
            self._geo(result)
        return result

    def _feature_scale(self, shape: tuple[int, ...]) -> float:
        """The scale local features of an image of ``shape`` are extracted at (<= 1):
        ``feature_scale``, but not below ``MIN_FEATURE_SIDE`` pixels on the longer side, and
        at most ``feature_max_side`` pixels."""
        limit = self.config.feature_max_side
        longest = max(shape[:2])
        relative = max(self.config.feature_scale, min(1.0, MIN_FEATURE_SIDE / longest))
        return min(1.0, relative, np.inf if limit is None else limit / longest)

    def _extract(self, image: NDArray[np.uint8]) -> tuple[Features, float]:
        """Local features of ``image`` extracted at :meth:`_feature_scale`, and that scale.
        Keypoints are in the pixels of ``image`` (pixel centres kept); one pixel of the
        feature image spans ``1 / scale`` of them, and PnP's inlier threshold and the
        graph's pixel sigma grow by that."""
        scale = self._feature_scale(image.shape)
        return self._extract_at(image, scale, self.extractor), scale

    def _weak(self, features: Features) -> bool:
        """Whether ``features`` are too few (``weak_texture_features``): weak texture."""
        return len(features.keypoints) < self.config.weak_texture_features

    def _again_if_weak(self, image: NDArray[np.uint8], found: Features, scale: float
                       ) -> tuple[Features, float]:
        """``found`` (extracted at ``scale``) or, where they are too few (:meth:`_weak`), the
        image extracted again at full size by :attr:`_weak_extractor` when that finds more,
        and the scale of the features returned. A query without odometry whose features give
        no pose is matched again this way (small, weakly textured phone photos; a stream
        with odometry propagates through such frames and keeps its time budget)."""
        if not self._weak(found) or (scale >= 1.0 and self._weak_extractor is self.extractor):
            return found, scale
        again = self._extract_at(image, 1.0, self._weak_extractor)
        return (again, 1.0) if len(again.keypoints) > len(found.keypoints) else (found, scale)

    @staticmethod
    def _extract_at(image: NDArray[np.uint8], scale: float,
                    extractor: FeatureExtractor) -> Features:
        """``extractor``'s features of ``image`` resized by ``scale`` (<= 1), keypoints in
        the pixels of ``image``."""
        if scale >= 1.0:
            return extractor.extract(image)
        height, width = image.shape[:2]
        size = (max(round(width * scale), 1), max(round(height * scale), 1))
        found = extractor.extract(np.asarray(cv2.resize(image, size, interpolation=cv2.INTER_AREA),
                                             np.uint8))
        factor = np.array([width / size[0], height / size[1]], np.float32)
        keypoints = np.asarray(found.keypoints, np.float32).reshape(-1, 2)
        return Features(np.asarray((keypoints + 0.5) * factor - 0.5, np.float32),
                        found.descriptors)

    def _matchable(self, features: Features) -> Features:
        """The features matched: the strongest ``max_features`` of an extractor that sorts
        them (a global descriptor may still aggregate them all)."""
        if self.extractor.sorted_by_strength:
            return features.first(self.config.max_features)
        return features

    def _match_candidates(self, best: int, count: int) -> list[int]:
        """The retrieved frame, then its nearest map neighbours facing the same way: up to
        ``count`` frames."""
        _, near = self.index.tree.query(self.index.centres[best], k=min(4 * count,
                                                                        len(self.index)))
        near = np.atleast_1d(near)
        facing = self.index.axes[near] @ self.index.axes[best] > np.cos(np.radians(45))
        ordered = [best] + [int(j) for j in near[facing] if j != best]
        return ordered[:count]

    def _attempts(self, best: int, candidates: int, features: Features, camera: Camera,
                  coarser: float, weak: bool = False, pool: bool = False) -> list[_Attempt]:
        """PnP against up to ``candidates`` match candidates of ``best`` until one gives a
        pose, else against their matches pooled; ``pool``: against every candidate, and the
        pose from their matches pooled (``weak``: the map frames' features for a weak
        query). The pose is that of the last attempt."""
        attempts: list[_Attempt] = []
        for candidate in self._match_candidates(best, candidates):
            attempts.append(self._pnp_against(candidate, features, camera, coarser, weak))
            if attempts[-1].pnp.T_world_cam is not None and not pool:
                return attempts
        if len(attempts) > 1:  # the frames' matches together
            attempts.append(self._pooled(attempts, camera, coarser))
        return attempts

    def _pnp_against(self, frame: int, features: Features, camera: Camera, coarser: float = 1.0,
                     weak: bool = False) -> _Attempt:
        """PnP of the query against one map frame (``weak``: see :meth:`_map_features`),
        with what it used and the counts at each step (why a frame gave no pose)."""
        map_features, map_points, lifted, map_sigmas = self._map_features(frame, weak)
        if self.matcher is None:
            pairs = self.extractor.match(features, map_features)
        else:
            map_camera = self.map.cameras[str(self.map.frames.camera_id[frame])]
            pairs = self.matcher.match(features, map_features, (camera.width, camera.height),
                                       (map_camera.width, map_camera.height))
        matched = len(pairs)
        pairs = pairs[lifted[pairs[:, 1]]] if len(pairs) else pairs
        T_world_map = self.map.frame(frame).T_world_cam
        local = map_points[pairs[:, 1]] if len(pairs) else np.zeros((0, 3))
        sigmas = map_sigmas[pairs[:, 1]] if len(pairs) else np.zeros(0)
        world = local @ T_world_map[:3, :3].T + T_world_map[:3, 3]
        keypoints = features.keypoints[pairs[:, 0]] if len(pairs) else np.zeros((0, 2), np.float32)
        # Distortion (any camera model) is removed once: PnP and the graph see a pinhole.
        pixels, forward = camera.ideal_pixels(keypoints)
        world, local, pixels = world[forward], local[forward], pixels[forward]
        sigmas = sigmas[forward]
        pnp = self._solve(world, pixels, camera, coarser)
        counts = (f"{self.map.frames.frame_id[frame]}: {len(features.keypoints)} query and "
                  f"{len(map_features.keypoints)} map features, {matched} matches, "
                  f"{len(pixels)} with map depth, {self._solved(pnp, len(pixels))}")
        return _Attempt(frame, pnp, pixels, local, world, sigmas,
                        np.repeat(T_world_map[None], len(pixels), axis=0), counts)

    def _solve(self, world: Array, pixels: NDArray[np.floating], camera: Camera,
               coarser: float) -> PnPResult:
        return solve_pnp(world, pixels, camera.ideal_pinhole(), self.config.min_inliers,
                         self.config.pnp_threshold_px * coarser, self.config.pnp_solver,
                         self.config.ransac_iterations)

    def _solved(self, pnp: PnPResult, correspondences: int) -> str:
        return (f"{pnp.consensus} PnP inliers" if correspondences >= self.config.min_inliers
                else "too few for PnP")

    def _pooled(self, attempts: list[_Attempt], camera: Camera, coarser: float) -> _Attempt:
        """PnP on the matches of all ``attempts`` together (each map point in the world):
        in a photo set each map frame may see only part of what the query sees."""
        pixels = np.concatenate([a.pixels for a in attempts])
        world = np.concatenate([a.world for a in attempts])
        pnp = self._solve(world, pixels, camera, coarser)
        counts = (f"{len(attempts)} frames pooled: {len(pixels)} with map depth, "
                  f"{self._solved(pnp, len(pixels))}")
        return _Attempt(attempts[0].frame, pnp, pixels,
                        np.concatenate([a.local for a in attempts]), world,
                        np.concatenate([a.sigmas for a in attempts]),
                        np.concatenate([a.T_world_maps for a in attempts]), counts,
                        frames=len(attempts))

    def _can_propagate(self, track: Track, odometry: Array | None) -> bool:
        """Whether the window can carry a pose through odometry alone: it has a recent
        visually fixed frame and no more than ``max_propagated`` frames since."""
        if odometry is None or self.config.fgo_window <= 1 or not track.window:
            return False
        recent = track.window[-(self.config.max_propagated + 1):]
        last = track.window[-1].window
        return any(len(q.window.pixels) for q in recent if q.window is not None) and \
            last is not None and last.odometry is not None

    def _geo(self, result: LocalizationResult) -> None:
        """Latitude, longitude, height and heading (camera axis, degrees from north) of a pose
        in a geo-referenced map; left None for a local datum."""
        T = result.T_world_cam
        if T is None or not self.map.datum.is_geodetic:
            return
        lat, lon, h = enu2geodetic(T[:3, 3], *self.map.datum.origin, crs=self.map.datum.crs)
        result.lat_deg, result.lon_deg, result.height_m = float(lat), float(lon), float(h)
        axis = T[:3, 2]
        result.heading_deg = float((np.degrees(np.arctan2(axis[0], axis[1])) + 360) % 360)


def _spacing(a: _Query, b: _Query) -> float:
    """Odometry distance between two history entries (infinite without odometry)."""
    if a.odometry is None or b.odometry is None:
        return float("inf")
    return float(np.linalg.norm(a.odometry[:3, 3] - b.odometry[:3, 3]))


def _ms(since: float) -> float:
    return (time.perf_counter() - since) * 1e3
