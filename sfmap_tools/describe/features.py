"""Local features for matching: keypoints with descriptors, extractors and one matcher.

Extractors share one small interface (``name``, ``identity``, ``extract(image)``,
``match(a, b)``): OpenCV SIFT here (the no-model fallback), and ONNX feature models such as
XFeat registered with ``sfmap models export``
(:class:`sfmap_tools.describe.models.OnnxLocalFeatures`).
Matching is mutual nearest neighbours on one squared-distance matrix, with Lowe's ratio test
(SIFT) and / or a floor on the cosine similarity of unit descriptors (XFeat's rule).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["FeatureExtractor", "Features", "SiftFeatures", "match"]


@dataclass(frozen=True)
class Features:
    keypoints: NDArray[np.float32]    # (M, 2) pixels of the image they came from
    descriptors: NDArray[np.float32]  # (M, D)

    def first(self, count: int) -> Features:
        """The first ``count`` features (the strongest, for extractors that sort them)."""
        return Features(self.keypoints[:count], self.descriptors[:count])


class FeatureExtractor(Protocol):
    @property
    def name(self) -> str:
        """What the extractor is called (``sift``, a registered model's name)."""

    @property
    def sorted_by_strength(self) -> bool:
        """Whether ``extract`` returns the strongest features first (so a prefix is the best
        smaller set)."""

    @property
    def identity(self) -> str:
        """Names the extractor exactly (model, version, weights): features of two extractors
        with different identities are never matched."""

    def extract(self, image: NDArray[np.uint8]) -> Features:
        """Keypoints and descriptors of a grey or RGB image."""

    def match(self, a: Features, b: Features) -> NDArray[np.intp]:
        """Index pairs (K, 2) into ``a`` and ``b``."""


#: OpenCV's SIFT contrast threshold (its default): weaker extrema are not keypoints.
SIFT_CONTRAST = 0.04


@dataclass(frozen=True)
class SiftFeatures:
    """OpenCV SIFT, matched with the ratio test; needs no model file.

    ``contrast_threshold`` below OpenCV's 0.04 finds keypoints in weakly textured images
    (small phone photos of a table, white walls); an image rich in texture keeps the same
    ``max_features`` strongest ones."""

    max_features: int = 2048
    ratio: float = 0.8
    name: str = "sift"
    sorted_by_strength: bool = False
    contrast_threshold: float = SIFT_CONTRAST

    @property
    def identity(self) -> str:
        contrast = ("" if self.contrast_threshold == SIFT_CONTRAST
                    else f"-c{self.contrast_threshold:g}")
        return f"sift-opencv-{cv2.__version__}-n{self.max_features}{contrast}"

    def extract(self, image: NDArray[np.uint8]) -> Features:
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        keypoints, descriptors = cv2.SIFT.create(
            nfeatures=self.max_features, contrastThreshold=self.contrast_threshold) \
            .detectAndCompute(gray, None)
        if descriptors is None:
            return Features(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32))
        return Features(np.array([k.pt for k in keypoints], np.float32),
                        np.asarray(descriptors, np.float32))

    def match(self, a: Features, b: Features) -> NDArray[np.intp]:
        return match(a, b, ratio=self.ratio)


def match(a: Features, b: Features, ratio: float | None = 0.8,
          min_similarity: float | None = None) -> NDArray[np.intp]:
    """Index pairs (K, 2) of mutual nearest neighbours (Euclidean), optionally passing the
    ratio test and (for unit-norm descriptors) a cosine-similarity floor.

    Nearest neighbours come from row-wise maxima of ``a b^T - |b|^2 / 2`` (the squared
    distance less a per-row constant, halved) and of its mirror ``b a^T - |a|^2 / 2``: two
    BLAS products and contiguous reductions, with no column-wise pass or partition over the
    distance matrix.
    """
    if len(a.descriptors) < 2 or len(b.descriptors) < 2:
        return np.zeros((0, 2), np.intp)
    da = np.asarray(a.descriptors, np.float32)
    db = np.asarray(b.descriptors, np.float32)
    norm_a, norm_b = (da ** 2).sum(1), (db ** 2).sum(1)
    forward = da @ db.T
    forward -= 0.5 * norm_b
    backward = db @ da.T
    backward -= 0.5 * norm_a
    rows = np.arange(len(da))
    best = forward.argmax(axis=1)
    nearest = norm_a - 2.0 * forward[rows, best]            # squared distances
    keep = backward.argmax(axis=1)[best] == rows
    if ratio is not None:
        forward[rows, best] = -np.inf
        runner_up = norm_a - 2.0 * forward.max(axis=1)
        keep &= nearest < (ratio ** 2) * runner_up
    if min_similarity is not None:          # |a - b|^2 = 2 - 2 cos for unit vectors
        keep &= nearest <= 2.0 - 2.0 * min_similarity
    return np.column_stack([rows[keep], best[keep]]).astype(np.intp)
