"""Local feature matching: the one-matrix matcher agrees with OpenCV's brute-force matcher."""

import cv2
import numpy as np
import pytest

from sfmap_tools.describe.features import Features, SiftFeatures, match

from .conftest import SHARED_DATA


def _pair() -> tuple[Features, Features]:
    """SIFT of a real KITTI frame and of its neighbour when present, else of a texture and a
    shifted copy."""
    folder = SHARED_DATA / "kitti" / "seq06_frames000-050_stereo" / "image_l"
    if folder.is_dir():
        first, second = (cv2.imread(str(folder / f"{i:06d}.png"), 0) for i in (10, 11))
    else:
        first = cv2.GaussianBlur(np.random.default_rng(1).integers(0, 256, (240, 320),
                                                                    dtype=np.uint8), (5, 5), 2)
        second = np.roll(first, 7, axis=1)
    sift = SiftFeatures(max_features=1500)
    return sift.extract(first), sift.extract(second)


def test_mutual_nearest_neighbours_equal_opencv_cross_check():
    a, b = _pair()
    ours = {tuple(p) for p in match(a, b, ratio=None)}
    theirs = {(m.queryIdx, m.trainIdx) for m in
              cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(a.descriptors, b.descriptors)}
    assert len(ours) > 200
    assert len(ours ^ theirs) <= 0.01 * len(ours)     # ties in float rounding only


def test_ratio_test_equals_opencv_knn_with_cross_check():
    a, b = _pair()
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(a.descriptors, b.descriptors, k=2)
    mutual = {(m.queryIdx, m.trainIdx) for m in
              cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(a.descriptors, b.descriptors)}
    theirs = {(m.queryIdx, m.trainIdx) for m, n in knn if m.distance < 0.8 * n.distance} & mutual
    ours = {tuple(p) for p in match(a, b, ratio=0.8)}
    assert len(ours) > 100
    assert len(ours ^ theirs) <= 0.01 * len(ours)


def test_similarity_floor_keeps_only_close_unit_descriptors():
    rng = np.random.default_rng(0)
    base = rng.normal(size=(50, 64)).astype(np.float32)
    base /= np.linalg.norm(base, axis=1, keepdims=True)
    noisy = base + rng.normal(scale=0.02, size=base.shape).astype(np.float32)
    noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
    far = rng.normal(size=(50, 64)).astype(np.float32)
    far /= np.linalg.norm(far, axis=1, keepdims=True)
    keypoints = np.zeros((100, 2), np.float32)
    a = Features(keypoints[:50], base)
    b = Features(keypoints, np.concatenate([noisy, far]))
    pairs = match(a, b, ratio=None, min_similarity=0.9)
    np.testing.assert_array_equal(pairs, np.column_stack([np.arange(50), np.arange(50)]))
    assert len(match(Features(keypoints[:50], far), Features(keypoints[:50], base), ratio=None,
                     min_similarity=0.9)) == 0


def test_a_lower_sift_contrast_finds_features_in_weak_texture():
    """A dim, low-contrast texture (a table top in a phone photo): OpenCV's default threshold
    finds few keypoints, 0.02 several times more; the identity (feature caches, the model a
    VLAD set shares) says which threshold made them, the default's as before."""
    from sfmap_tools.localize import LocalizerConfig
    from sfmap_tools.localize.config import LocalizerError, check_config, sift_extractor

    noise = np.random.default_rng(3).random((480, 640)).astype(np.float32)
    weak = cv2.normalize(cv2.GaussianBlur(noise, (0, 0), 2), None, 98, 158,
                         cv2.NORM_MINMAX).astype(np.uint8)
    default = SiftFeatures().extract(weak)
    lower = sift_extractor(LocalizerConfig(sift_contrast=0.02)).extract(weak)
    assert len(default.keypoints) < 100 and len(lower.keypoints) > 1000
    assert SiftFeatures().identity == f"sift-opencv-{cv2.__version__}-n2048"
    assert SiftFeatures(contrast_threshold=0.02).identity.endswith("-n2048-c0.02")
    with pytest.raises(LocalizerError, match="sift_contrast"):
        check_config(LocalizerConfig(sift_contrast=0.0))
