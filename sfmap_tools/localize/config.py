"""What a localizer is configured with, and what it needs from a map to run: the settings
(:class:`LocalizerConfig`, checked by :func:`check_config`), the statuses and errors it
reports, :func:`check_prior` for a caller's position prior, and :func:`query_side`, the
query model, descriptor set, feature extractor and matcher a map (or one tile of a set)
calls for."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from sfmap_format import SfMap
from sfmap_format.codecs import undecodable_codecs

from ..common.errors import ToolError
from ..describe.features import SIFT_CONTRAST, FeatureExtractor, SiftFeatures
from ..describe.models import ModelError, OnnxLocalFeatures, OnnxMatcher, load_model
from ..describe.vlad import VladModel, is_vlad
from .geometry import PNP_SOLVERS

__all__ = ["ASPECT_TOLERANCE", "MAX_PRIOR_M", "STATUSES", "LocalizerConfig", "LocalizerError",
           "LocalizerWarning", "check_config", "check_prior", "query_side"]


#: Result statuses. ``ok``: pose from this frame's matches (and the factor graph);
#: ``propagated``: no usable matches in this frame, pose carried from the last visually fixed
#: frames through odometry by the factor graph (covariance says how far); every other status
#: has no pose and says why.
STATUSES = ("ok", "propagated", "bad_image", "too_few_matches", "not_converged")


class LocalizerError(ToolError):
    """The map or the configuration cannot be used for localization."""


class LocalizerWarning(UserWarning):
    """The localizer runs, but not as configured or not at its best (said once per cause)."""


#: Query images whose aspect ratio is within this of the map camera's may use its intrinsics
#: scaled to their size (with a warning); others need their own camera.
ASPECT_TOLERANCE = 0.01


@dataclass(frozen=True)
class LocalizerConfig:
    retrieval: str = "sas"                  # sas, single or naive
    descriptor_set: str | None = None       # default: the map's only usable set
    sas_length: int = 10
    sas_candidates: int = 20
    yaw_offsets_deg: tuple[float, ...] = (0.0, 30.0, -30.0)
    distance_gate_m: float = 10.0
    heading_gate_deg: float = 45.0
    history_spacing_m: float = 2.0
    features: str = "sift"                  # sift, or a registered local-features model
    matcher: str | None = None              # a registered matcher for them (e.g. lighterglue)
    max_features: int = 2048                # matched per image (sift: detected)
    ratio: float = 0.8                      # sift only
    sift_contrast: float = SIFT_CONTRAST    # sift only: lower finds more in weak texture
    min_inliers: int = 15
    pnp_threshold_px: float = 3.0
    pnp_solver: str = "usac"                # usac, opencv (classic RANSAC) or pycolmap (peer)
    ransac_iterations: int = 1000           # opencv: 200 saves ~15 ms per query, see RESULTS
    fgo_window: int = 10                    # 1 (or less) disables the factor graph
    fgo_landmarks: int = 80                 # PnP inliers per frame kept for the graph
    max_depth_sigma: float = 0.15           # map points with a larger relative depth sigma
    #                                         (maps with depth sigmas) are not used
    match_candidates: int = 3               # map frames tried (retrieved, then neighbours)
    #: Map frames tried for a query without odometry (a photo), which has no time budget
    #: and nothing to carry it: in a photo set each map photo sees part of the query's view,
    #: and the more are pooled, the more of it has depth (the instant-ngp fruit set: 8 of
    #: 13 photos right with 3, 10 with 5 to 8; benchmarks/RESULTS.md).
    photo_match_candidates: int = 6
    #: A photo's pose comes from the matches of all its candidate frames pooled, not from the
    #: first frame that gives one alone: a pose from one frame's few inliers must then agree
    #: with what the others see (the Meshroom set: 11 of 12 photos right and no wrong ``ok``,
    #: against 10 and one 1.6 units off; benchmarks/RESULTS.md). False: the first frame's.
    photo_pool: bool = True
    max_propagated: int = 3                 # frames carried by odometry alone in a row
    feature_cache: int = 64
    #: Local features (query and map frames) are extracted from the image scaled by
    #: ``feature_scale`` (never below 384 px on the longer side: smaller images keep their
    #: size) and to at most ``feature_max_side`` pixels on its longer side (None:
    #: no cap), keypoints mapped back to full-size pixels, PnP's threshold and the graph's
    #: pixel sigma scaled with them; 1.0 and None extract at full size. SIFT's cost grows with
    #: the pixels (a KITTI frame: 85 ms at 1226 px, 34 ms at 720) and its first octave doubles
    #: the image, so at 3/4 the finest octave still has 1.5 x the image's resolution
    #: (benchmarks/RESULTS.md "Real time").
    feature_scale: float = 0.75
    feature_max_side: int | None = 720
    #: A query without odometry (a photo: a stream propagates through such frames and keeps
    #: its time budget) that gives no pose and fewer features than this is extracted again
    #: at full size and, with SIFT, at ``weak_sift_contrast``, and matched again against its
    #: candidates extracted the same way where theirs are as few: small, weakly textured
    #: phone photos give SIFT 160-330 features at 640 px and 3/4, 1,400-2,048 so; KITTI
    #: frames give 1,000-1,500. 0: never.
    weak_texture_features: int = 512
    weak_sift_contrast: float = 0.02
    #: Map frames ahead whose features a background thread computes after each query (0:
    #: none; each is computed when first matched instead).
    prefetch: int = 3
    max_pixels: int = 50_000_000            # query images above this are refused (bad_image)
    model_dir: str | None = None            # registry of ONNX models (default: see models)



def check_config(config: LocalizerConfig) -> None:
    """Refuse settings the localizer cannot run with (a :class:`LocalizerError`)."""
    if config.retrieval not in ("sas", "single", "naive"):
        raise LocalizerError(f"retrieval must be sas, single or naive, not "
                             f"{config.retrieval!r}")
    for name in ("match_candidates", "photo_match_candidates"):
        if getattr(config, name) < 1:
            raise LocalizerError(f"{name} must be at least 1, not {getattr(config, name)}")
    if config.ransac_iterations < 1:
        raise LocalizerError(f"ransac_iterations must be at least 1, not "
                             f"{config.ransac_iterations}")
    if not 0.1 <= config.feature_scale <= 1.0:
        raise LocalizerError(f"feature_scale must be in [0.1, 1], not {config.feature_scale}")
    for name in ("sift_contrast", "weak_sift_contrast"):
        if not 0 < getattr(config, name) <= 0.2:
            raise LocalizerError(f"{name} must be in (0, 0.2], not {getattr(config, name)}")
    if config.weak_texture_features < 0:
        raise LocalizerError(f"weak_texture_features must be 0 or more, not "
                             f"{config.weak_texture_features}")
    if not 0 < config.ratio <= 1:
        raise LocalizerError(f"ratio must be in (0, 1], not {config.ratio}")
    if config.feature_max_side is not None and config.feature_max_side < 64:
        raise LocalizerError(f"feature_max_side must be at least 64 pixels, not "
                             f"{config.feature_max_side}")
    if config.pnp_solver not in PNP_SOLVERS:
        raise LocalizerError(f"pnp_solver must be one of {', '.join(PNP_SOLVERS)}, not "
                             f"{config.pnp_solver!r}")


def query_side(sfmap: SfMap, config: LocalizerConfig, path: Any
                ) -> tuple[Any, str, FeatureExtractor, OnnxMatcher | None]:
    """The query model, descriptor set name, extractor and matcher for a map (or tile)."""
    missing = undecodable_codecs(sfmap.manifest.image_codecs)
    if missing:
        raise LocalizerError(f"{path}: the map's images are {', '.join(c.upper() for c in missing)}"
                             ", which this installation cannot decode; install a Pillow built "
                             "with it, or convert the map with 'sfmap recode MAP -o OUT "
                             "--codec jpeg'")
    if not sfmap.frames.has_depth.any():
        raise LocalizerError(f"{path}: no frame has depth; the localizer lifts map "
                             "keypoints with it")
    name = config.descriptor_set or (next(iter(sfmap.descriptor_sets))
                                     if len(sfmap.descriptor_sets) == 1 else None)
    if name is None or name not in sfmap.descriptor_sets:
        found = ", ".join(f"{n} ({s.card.describe()})"
                          for n, s in sfmap.descriptor_sets.items()) or "none"
        raise LocalizerError(
            f"{path}: no usable descriptor set (found: {found}); add one with "
            f"'sfmap describe {path} -o OUT' or choose one (descriptor_set, "
            "sfmap localize --descriptor-set)")
    info = sfmap.descriptor_sets[name]
    extractor = _extractor(config)
    model = _query_model(path, name, info, sfmap, config.model_dir, extractor)
    return model, name, extractor, _matcher(config, extractor)


def _query_model(path: Any, name: str, info: Any, sfmap: SfMap, directory: Any,
                 extractor: FeatureExtractor) -> Any:
    """The model that describes queries exactly as the set's rows were made, or an error
    naming both models: descriptors of different models are never compared."""
    try:
        if is_vlad(info.card):
            return VladModel.from_params(info, sfmap.descriptor_params(name), directory,
                                         extractor)
        model = load_model(info.card.name, info.card.version, directory, kind="global")
    except ModelError as exc:
        raise LocalizerError(f"{path}: descriptor set {name!r} was made by "
                             f"{info.card.describe()}: {exc}") from None
    if model.card.identity != info.card.identity:
        raise LocalizerError(f"{path}: descriptor set {name!r} was made by "
                             f"{info.card.describe()}, the registered model is "
                             f"{model.card.describe()}; refusing to compare them")
    return model


def _registered(config: LocalizerConfig, name: str, kind: str, role: str) -> Any:
    """A registered model of ``kind``, or a LocalizerError that says which role it had."""
    try:
        return load_model(name, directory=config.model_dir, kind=kind)
    except ModelError as exc:
        raise LocalizerError(f"{role} {name!r}: {exc}") from None


def _extractor(config: LocalizerConfig) -> FeatureExtractor:
    """The configured local-feature extractor: SIFT, or a registered ONNX model."""
    if config.features == "sift":
        return sift_extractor(config)
    model: OnnxLocalFeatures = _registered(config, config.features, "local-features",
                                           "local features")
    return model


def sift_extractor(config: LocalizerConfig) -> SiftFeatures:
    """SIFT as the configuration asks for it."""
    return SiftFeatures(config.max_features, config.ratio,
                        contrast_threshold=config.sift_contrast)


def _matcher(config: LocalizerConfig, extractor: FeatureExtractor) -> OnnxMatcher | None:
    """The configured learned matcher, which must be made for the configured features."""
    if config.matcher is None:
        return None
    matcher: OnnxMatcher = _registered(config, config.matcher, "matcher", "matcher")
    if matcher.features != extractor.name:
        raise LocalizerError(f"matcher {config.matcher!r} matches {matcher.features} "
                             f"features; the localizer's features are {extractor.name} "
                             f"(features={matcher.features!r})")
    return matcher


#: The largest prior radius (metres): beyond it a prior says nothing about where to look.
MAX_PRIOR_M = 100_000.0


def check_prior(prior: tuple[float, float, float]) -> tuple[float, float, float]:
    """``prior`` as (latitude, longitude, radius in metres), refused (LocalizerError) unless
    a place on Earth and a radius of 0..MAX_PRIOR_M: a caller's mistake either way, whether
    a tile set or a map file is asked."""
    lat, lon, radius = (float(v) for v in prior)
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and 0 <= radius <= MAX_PRIOR_M):
        raise LocalizerError(f"prior ({lat}, {lon}, {radius}) is not a latitude, longitude "
                             f"and radius of 0..{MAX_PRIOR_M:g} m")
    return lat, lon, radius
