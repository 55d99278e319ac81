"""Training-free global descriptor: VLAD over local descriptors (after DenseVLAD, Torii et al.).

Local descriptors: SIFT (OpenCV, no model), either the detected keypoints (``keypoints``,
default: the same features the localizer matches, so a query costs one feature pass) or a
regular grid of the image resized to a fixed width (``dense``), mapped to RootSIFT
(L1-normalise, square root): card ``vlad-rootsift``. Or the descriptors of a registered
local-features model (``local="xfeat"`` after ``sfmap models export xfeat``): card
``vlad-xfeat``, whose preprocessing records the model's identity, so a query is only described
with the very model the map was. Aggregation: a ``k``-word
codebook (k-means on the map's own images), residuals summed per word, each word's block
L2-normalised (intra-normalisation), the whole vector L2-normalised, then PCA-whitened to
at most ``dim`` dimensions (regularised: :func:`whitening`) and L2-normalised again. The
codebook and PCA are the model's parameters; they are stored with the descriptor set, so a
query is always described exactly as the map.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.cluster.vq import kmeans2

from sfmap_format import DescriptorSetInfo, ModelCard

from .features import FeatureExtractor, SiftFeatures
from .models import load_by_identity

__all__ = ["DEFAULT_LOCAL", "NAME", "SIFT_LOCALS", "VladModel", "VladSettings", "card_name",
           "dense_rootsift", "fit_vlad", "is_vlad", "local_descriptors", "rootsift", "whitening"]

NAME = "vlad-rootsift"
#: Model card version: "2" stores the projection as int8 rows with a float32 scale each
#: (half of version 1's float16 matrix, the largest fixed cost of a small map); sets of
#: version 1 keep reading.
VERSION = "2"
PARAMS = ("codebook", "pca_mean", "pca_components_int8", "pca_scale")
#: Version 1's parameters (float16 projection).
PARAMS_V1 = ("codebook", "pca_mean", "pca_components")
SIFT_LOCALS = ("keypoints", "dense")
#: What ``sfmap describe`` aggregates unless told otherwise: dense RootSIFT. Across seasons
#: (GRIEF, all session pairs) it ranks the right place first for about 0.85 of queries
#: against 0.556 for the keypoints, with the same localization on the synthetic street,
#: KITTI 06/07 and TUM (benchmarks/RESULTS.md); it costs the localizer a second feature pass
#: per query (about 40 ms at 512x384 with a 16-pixel grid).
#: Dimension after whitening. 32 keeps the projection (the map's largest fixed cost: clusters x
#: 128 x dim float16, 0.5 MB) small and ranks better across seasons than 128 (GRIEF R@1 0.695
#: against 0.658; 16 gives 0.853) with the same localization on the synthetic street and KITTI
#: (RESULTS "Storage curve").
DEFAULT_DIM = 32
DEFAULT_LOCAL = "dense"


def card_name(local: str) -> str:
    """The card name of a VLAD over ``local`` descriptors (names starting ``vlad-`` are
    reserved for the built-in model)."""
    return NAME if local in SIFT_LOCALS else f"vlad-{local}"


def is_vlad(card: ModelCard) -> bool:
    return card.name.startswith("vlad-")


@dataclass(frozen=True)
class VladSettings:
    #: ``keypoints``: RootSIFT of the SIFT keypoints the localizer detects anyway for matching
    #: (one feature pass per query); ``dense``: RootSIFT on a regular grid (DenseVLAD); else
    #: the name of a registered local-features model (its descriptors as they are).
    local: str = DEFAULT_LOCAL
    model_identity: str = ""  # the local-features model's identity (model locals only)
    features: int = 2048      # keypoints: SIFT features per image
    width: int = 320          # dense: images are resized to this width (aspect kept) first
    step: int = 16            # dense: grid step of the keypoints, pixels (16: 35-40 ms per
    #                           512x384 query, GRIEF R@1 0.848; 8: 0.854 at three times the cost)
    patch: float = 16.0       # dense: SIFT keypoint size, pixels

    def to_dict(self) -> dict[str, int | float | str]:
        if self.local not in SIFT_LOCALS:
            return {"local": self.local, "local_model": self.model_identity}
        return {"local": self.local, "features": self.features, "width": self.width,
                "step": self.step, "patch": self.patch, "colour": "gray"}


def rootsift(descriptors: NDArray[np.float32]) -> NDArray[np.float32]:
    """RootSIFT (Arandjelovic and Zisserman): L1-normalise, then square root."""
    d = np.asarray(descriptors, np.float32)
    d = d / np.maximum(d.sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(d)


def local_descriptors(image: NDArray[np.uint8], settings: VladSettings,
                      extractor: FeatureExtractor | None = None) -> NDArray[np.float32]:
    """The descriptors VLAD aggregates for ``image``, as ``settings.local`` says (model
    locals come from ``extractor``)."""
    if settings.local not in SIFT_LOCALS:
        if extractor is None:
            raise ValueError(f"VLAD over {settings.local!r} descriptors needs that model")
        return np.asarray(extractor.extract(image).descriptors, np.float32)
    if settings.local == "dense":
        return dense_rootsift(image, settings)
    return rootsift(SiftFeatures(settings.features).extract(image).descriptors)


def dense_rootsift(image: NDArray[np.uint8], settings: VladSettings = VladSettings()
                   ) -> NDArray[np.float32]:
    """RootSIFT descriptors (M, 128) on a regular grid of ``image`` (grey or RGB)."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    scale = settings.width / gray.shape[1]
    gray = cv2.resize(gray, (settings.width, max(round(gray.shape[0] * scale), 1)),
                      interpolation=cv2.INTER_AREA)
    half = int(settings.patch // 2)
    keypoints = [cv2.KeyPoint(float(x), float(y), settings.patch)
                 for y in range(half, gray.shape[0] - half, settings.step)
                 for x in range(half, gray.shape[1] - half, settings.step)]
    _, descriptors = cv2.SIFT.create().compute(gray, keypoints)
    if descriptors is None:
        return np.zeros((0, 128), np.float32)
    return rootsift(np.asarray(descriptors, np.float32))


def _vlad(local: NDArray[np.float32], codebook: NDArray[np.float32]) -> NDArray[np.float32]:
    """Intra-normalised, L2-normalised VLAD (k * d,) of local descriptors."""
    k, d = codebook.shape
    distances = ((local ** 2).sum(1)[:, None] - 2 * local @ codebook.T
                 + (codebook ** 2).sum(1)[None])
    word = np.argmin(distances, axis=1)
    residual = np.zeros_like(codebook)
    np.add.at(residual, word, local - codebook[word])
    norms = np.linalg.norm(residual, axis=1, keepdims=True)
    residual /= np.maximum(norms, 1e-12)
    flat = residual.reshape(-1)
    return (flat / max(float(np.linalg.norm(flat)), 1e-12)).astype(np.float32).reshape(k * d)


@dataclass(frozen=True)
class VladModel:
    codebook: NDArray[np.float32]         # (k, d)
    pca_mean: NDArray[np.float32]         # (k * d,)
    pca_components: NDArray[np.float32]   # (dim, k * d), regularised whitening (see whitening)
    settings: VladSettings = VladSettings()
    extractor: FeatureExtractor | None = field(default=None, compare=False)  # model locals

    @property
    def dim(self) -> int:
        return int(self.pca_components.shape[0])

    def raw(self, image: NDArray[np.uint8]) -> NDArray[np.float32]:
        """The image's VLAD before PCA (k * d,)."""
        return _vlad(local_descriptors(image, self.settings, self.extractor), self.codebook)

    def shares(self, extractor: FeatureExtractor) -> bool:
        """Whether the localizer's matching features are the ones this VLAD aggregates, so a
        query is described from them without a second feature pass."""
        if self.settings.local == "keypoints":
            return isinstance(extractor, SiftFeatures) and \
                extractor.max_features == self.settings.features
        return self.settings.local not in SIFT_LOCALS and \
            extractor.identity == self.settings.model_identity

    def describe_features(self, descriptors: NDArray[np.float32]) -> NDArray[np.float32]:
        """The descriptor from local descriptors already extracted (see :meth:`shares`)."""
        local = rootsift(descriptors) if self.settings.local in SIFT_LOCALS else \
            np.asarray(descriptors, np.float32)
        return self.project(_vlad(local, self.codebook))

    def project(self, raw: NDArray[np.float32]) -> NDArray[np.float32]:
        """PCA-whitened, unit-norm descriptor (dim,) of a raw VLAD."""
        projected = self.pca_components @ (raw - self.pca_mean)
        return (projected / max(float(np.linalg.norm(projected)), 1e-12)).astype(np.float32)

    def describe(self, image: NDArray[np.uint8]) -> NDArray[np.float32]:
        """The unit-norm global descriptor (dim,) of one image."""
        return self.project(self.raw(image))

    def params(self) -> dict[str, NDArray[np.generic]]:
        rows, scale = quantise_rows(self.pca_components)
        return {"codebook": self.codebook, "pca_mean": self.pca_mean,
                "pca_components_int8": rows, "pca_scale": scale}

    def descriptor_set(self, name: str = NAME) -> DescriptorSetInfo:
        digest = hashlib.sha256()
        for key in PARAMS:
            digest.update(np.ascontiguousarray(self.params()[key]).tobytes())
        what = "RootSIFT" if self.settings.local in SIFT_LOCALS else "descriptors"
        card = ModelCard(name=card_name(self.settings.local), version=VERSION, dim=self.dim,
                         metric="cosine",
                         normalization="l2",
                         preprocessing={**self.settings.to_dict(), "clusters":
                                        len(self.codebook)},
                         weights_sha256=digest.hexdigest(),
                         description=f"VLAD of {self.settings.local} {what}; codebook and "
                                     "PCA fitted on the map's own images and stored as "
                                     "parameters")
        return DescriptorSetInfo(name=name, card=card, dtype="float16", params=PARAMS)

    @classmethod
    def from_params(cls, info: DescriptorSetInfo, params: dict[str, NDArray[np.generic]],
                    model_dir: str | os.PathLike[str] | None = None,
                    loaded: FeatureExtractor | None = None) -> VladModel:
        """The model a map's set was made with; model locals come from ``loaded`` when it is
        the model the set records (the localizer's own extractor: one session, not two),
        else from the registry by that identity (a ModelError naming both otherwise)."""
        pre = info.card.preprocessing
        settings = VladSettings(local=str(pre.get("local", "keypoints")),
                                model_identity=str(pre.get("local_model", "")),
                                features=int(pre.get("features", 2048)),
                                width=int(pre.get("width", 320)), step=int(pre.get("step", 8)),
                                patch=float(pre.get("patch", 16.0)))
        extractor = None
        if settings.local not in SIFT_LOCALS:
            extractor = loaded if loaded is not None and \
                loaded.identity == settings.model_identity else \
                load_by_identity(settings.local, settings.model_identity, "local-features",
                                 model_dir)
        if "pca_components_int8" in params:
            components = dequantise_rows(params["pca_components_int8"], params["pca_scale"])
        else:  # a version 1 set
            components = np.asarray(params["pca_components"], np.float32)
        return cls(np.asarray(params["codebook"], np.float32),
                   np.asarray(params["pca_mean"], np.float32), components, settings,
                   extractor)  # type: ignore[arg-type]


def quantise_rows(matrix: NDArray[np.float32]) -> tuple[NDArray[np.int8], NDArray[np.float32]]:
    """Each row as int8 times a float32 scale (its largest magnitude / 127)."""
    scale = np.abs(matrix).max(axis=1) / 127.0
    scale = np.where(scale > 0, scale, 1.0).astype(np.float32)
    return np.rint(matrix / scale[:, None]).astype(np.int8), scale


def dequantise_rows(rows: NDArray[np.generic], scale: NDArray[np.generic]
                    ) -> NDArray[np.float32]:
    return np.asarray(rows, np.float32) * np.asarray(scale, np.float32)[:, None]


#: Whitening shrinkage: each eigenvalue is raised by this times their mean before it is
#: inverted, so directions of (numerically) no variance are not blown up. Measured on the
#: GRIEF seasons (``benchmarks/retrieval_bench.py``): no shrinkage at 119-D gave R@1 0.09,
#: 1.0 gives 0.57 (0.64 at 16-D).
WHITENING_SHRINKAGE = 1.0
#: Components whose eigenvalue is below this share of the largest carry no variance (the
#: rank of the fit set) and are left out, whatever ``dim`` asks for.
RANK_TOLERANCE = 1e-6


def whitening(raw: NDArray[np.float32], dim: int,
              shrinkage: float = WHITENING_SHRINKAGE) -> tuple[NDArray[np.float32],
                                                              NDArray[np.float32]]:
    """The mean and the regularised PCA-whitening matrix (rows) of raw VLADs.

    At most ``dim`` components, and only those with variance (the data's rank, below N - 1
    for near-duplicate images). Rows are scaled by ``1 / sqrt(eigenvalue + shrinkage *
    mean eigenvalue)``, divided by the largest such scale: the descriptor is L2-normalised
    afterwards, so only the ratios matter, and every entry then fits float16 (the stored
    type) without overflow.
    """
    if len(raw) < 2:
        raise ValueError("PCA whitening needs the VLADs of at least two images")
    mean = raw.mean(axis=0, dtype=np.float64)
    _, singular, vt = np.linalg.svd(raw - mean, full_matrices=False)
    eigen = singular ** 2 / (len(raw) - 1)
    rank = int(np.sum(eigen > RANK_TOLERANCE * eigen[0])) if eigen[0] > 0 else 0
    dim = min(dim, rank, len(raw) - 1)
    if dim < 1:
        raise ValueError("the fit images' VLADs are all identical: no direction to whiten "
                         "(fit on more varied frames)")
    scale = 1.0 / np.sqrt(eigen[:dim] + shrinkage * eigen[:dim].mean())
    components = vt[:dim] * (scale / scale.max())[:, None]
    return mean.astype(np.float32), components.astype(np.float32)


def fit_vlad(images: Iterable[NDArray[np.uint8]], pca_images: Iterable[NDArray[np.uint8]],
             clusters: int = 64, dim: int = DEFAULT_DIM, per_image: int = 400, seed: int = 0,
             settings: VladSettings = VladSettings(),
             extractor: FeatureExtractor | None = None
             ) -> tuple[VladModel, NDArray[np.float32]]:
    """Fit the codebook on descriptors sampled from ``images``, then the regularised PCA
    whitening (:func:`whitening`) on the VLADs of ``pca_images`` (``dim`` is capped by their
    rank). Returns the model and those raw VLADs (in order), which callers may reuse instead
    of describing the images again."""
    rng = np.random.default_rng(seed)
    samples = []
    for image in images:
        local = local_descriptors(image, settings, extractor)
        if len(local):
            samples.append(local[rng.choice(len(local), min(per_image, len(local)),
                                            replace=False)])
    if not samples:
        raise ValueError("no image gave local descriptors to fit a codebook")
    data = np.concatenate(samples).astype(np.float64)
    clusters = min(clusters, len(data))
    codebook, _ = kmeans2(data, clusters, minit="++", seed=int(rng.integers(1 << 31)))
    codebook = codebook.astype(np.float32)
    raw = np.stack([_vlad(local_descriptors(image, settings, extractor), codebook)
                    for image in pca_images])
    mean, components = whitening(raw, dim)
    # Stored as int8 rows (the matrix dominates a small map's descriptor bytes); the map's rows
    # are computed with the rounded matrix too, so queries and map agree exactly.
    components = dequantise_rows(*quantise_rows(components))
    model = VladModel(codebook, mean, components, settings, extractor)
    return model, raw
