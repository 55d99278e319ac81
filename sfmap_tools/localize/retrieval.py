"""Coarse localization: single-frame retrieval, SAS multi-frame place recognition, and the naive
multi-frame baseline.

Descriptors are unit vectors; the distance of a query to a map frame is the L2 distance
``sqrt(2 - 2 cos)``, in [0, 2] (lower is more similar).

**SAS** (spatiotemporally associated similarity, SF-Loc): for each candidate map frame *m* and
yaw offset *psi*, hypothesise that the current query sits at *m*'s pose turned by *psi* about
the map's up axis; carry the last L query frames' relative odometry through that hypothesis to
get virtual poses; find each virtual pose's nearest map frame (KD-tree) within a distance and a
heading gate; ``sigma_k`` is query k's descriptor distance to that frame (2, the largest, when
none passes the gates), and ``SAS = ||sigma|| / sqrt(L)``. The lowest SAS wins. Candidates are
the top-k map frames by the current query's similarity, so the cost does not grow with the
map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

__all__ = ["MapIndex", "RetrievalResult", "naive_multiframe", "sas", "top_k"]

Array = NDArray[np.float64]
MAX_DISTANCE = 2.0


@dataclass(frozen=True)
class RetrievalResult:
    frame_index: int
    score: float            # descriptor distance (single) or SAS value, lower is better
    method: str
    yaw_offset_deg: float = 0.0


class MapIndex:
    """The map side of retrieval: descriptor matrix, camera centres and axes, a KD-tree."""

    def __init__(self, descriptors: NDArray[np.generic], T_world_cam: Array) -> None:
        # Held in memory as float32 (512 MB for a million 128-D rows; 51 MB for 100,000), so
        # a query is one BLAS product, not a re-read and conversion of the stored float16.
        self.descriptors = np.asarray(descriptors, dtype=np.float32)
        self.T_world_cam = T_world_cam
        self.centres = T_world_cam[:, :3, 3]
        self.axes = T_world_cam[:, :3, 2]
        up = -T_world_cam[:, :3, 1].mean(axis=0)  # camera y points down
        self.up = up / max(float(np.linalg.norm(up)), 1e-12)
        self.tree = cKDTree(self.centres)

    def __len__(self) -> int:
        return len(self.centres)

    def similarities(self, query: NDArray[np.float32]) -> NDArray[np.float32]:
        """Cosine similarity of the query to every map frame."""
        return self.descriptors @ np.asarray(query, np.float32)


def top_k(index: MapIndex, query: NDArray[np.float32], k: int = 10) -> NDArray[np.intp]:
    """Indices of the k most similar map frames, best first."""
    sims = index.similarities(query)
    k = min(k, len(sims))
    best = np.argpartition(-sims, k - 1)[:k]
    return best[np.argsort(-sims[best], kind="stable")]


def _distance(index: MapIndex, frames: NDArray[np.intp], query: NDArray[np.float32]
              ) -> Array:
    cos = index.descriptors[frames] @ np.asarray(query, np.float32)
    return np.sqrt(np.clip(2.0 - 2.0 * cos, 0.0, 4.0))


def sas(index: MapIndex, history_descriptors: list[NDArray[np.float32]],
        history_odometry: Array, candidates: int = 20,
        yaw_offsets_deg: tuple[float, ...] = (0.0, 30.0, -30.0), distance_gate_m: float = 10.0,
        heading_gate_deg: float = 45.0) -> RetrievalResult:
    """SAS over a query history (oldest first; the last entry is the current query).

    ``history_odometry`` (L, 4, 4) are the queries' camera-to-odometry poses; only their
    relative motion is used.
    """
    L = len(history_descriptors)
    history = np.stack(history_descriptors).astype(np.float32)
    anchors = top_k(index, history[-1], candidates)
    relative = np.linalg.inv(history_odometry[-1]) @ history_odometry  # T_t_k, (L, 4, 4)
    # Every hypothesis at once: (yaw, anchor) pairs x L virtual poses.
    turns = Rotation.from_rotvec(np.radians(np.asarray(yaw_offsets_deg))[:, None]
                                 * index.up[None]).as_matrix()              # (Y, 3, 3)
    hypotheses = np.tile(index.T_world_cam[anchors][None], (len(turns), 1, 1, 1))
    hypotheses[..., :3, :3] = turns[:, None] @ hypotheses[..., :3, :3]      # (Y, A, 4, 4)
    virtual = hypotheses[:, :, None] @ relative[None, None]               # (Y, A, L, 4, 4)
    positions = virtual[..., :3, 3].reshape(-1, 3)
    axes = virtual[..., :3, 2].reshape(-1, 3)
    distance, nearest = index.tree.query(positions, k=4, distance_upper_bound=distance_gate_m)
    found = np.isfinite(distance)
    nearest = np.where(found, nearest, 0)
    facing = np.einsum("nkj,nj->nk", index.axes[nearest], axes) >= np.cos(
        np.radians(heading_gate_deg))
    ok = found & facing
    has = ok.any(axis=1)
    chosen = nearest[np.arange(len(nearest)), np.argmax(ok, axis=1)]
    frames, slot = np.unique(chosen, return_inverse=True)
    cos = index.descriptors[frames] @ history.T                           # (U, L)
    k = np.tile(np.arange(L), len(positions) // L)
    sigma = np.where(has, np.sqrt(np.clip(2.0 - 2.0 * cos[slot.ravel(), k], 0.0, 4.0)),
                     MAX_DISTANCE).reshape(len(turns), len(anchors), L)
    value = np.linalg.norm(sigma, axis=2) / np.sqrt(L)                     # (Y, A)
    y, a = np.unravel_index(int(np.argmin(value)), value.shape)
    return RetrievalResult(int(anchors[a]), float(value[y, a]), "sas",
                           float(yaw_offsets_deg[y]))


def naive_multiframe(index: MapIndex, history_descriptors: list[NDArray[np.float32]],
                     per_frame: int = 10, cluster_radius_m: float = 15.0) -> RetrievalResult:
    """Baseline: top-10 of every history frame pooled, clustered by position (greedy, radius),
    the largest cluster's best-scoring frame among the current query's candidates wins."""
    pooled = np.concatenate([top_k(index, d, per_frame) for d in history_descriptors])
    centres = index.centres[pooled]
    counts = np.array([(np.linalg.norm(centres - c, axis=1) <= cluster_radius_m).sum()
                       for c in centres])
    seed = centres[int(np.argmax(counts))]
    members = np.unique(pooled[np.linalg.norm(centres - seed, axis=1) <= cluster_radius_m])
    distances = _distance(index, members, history_descriptors[-1])
    best = int(np.argmin(distances))
    return RetrievalResult(int(members[best]), float(distances[best]), "naive")
