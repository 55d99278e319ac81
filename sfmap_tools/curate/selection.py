"""The selection steps of merge and sparsify, public so that tile-set updates
(:mod:`sfmap_tools.tiles.update`) run the very same pass: every input frame in one list with
poses in the output datum (:class:`FrameInputs`), the policy's score of each
(:func:`policy_scores`), and the paper's add / replace / discard pass by co-visibility
(:func:`select_frames`), counted per session (:class:`SessionCounts`)."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sfmap_format import Datum, SfMap

from ..common.poses import rebased_poses
from .covis import Denominator, GridPoints, Neighbours, covisibility, grid_points
from .policies import FrameInfo, Policy

__all__ = ["GRID_CACHE", "FrameInputs", "SessionCounts", "policy_scores", "select_frames"]

#: Depth grids held by :class:`FrameInputs` (least recently used dropped first).
GRID_CACHE = 4096


@dataclass
class SessionCounts:
    frames_in: int = 0
    added: int = 0
    replaced: int = 0      # added, then replaced by a later frame
    discarded: int = 0

    @property
    def kept(self) -> int:
        return self.added - self.replaced


class FrameInputs:
    """All input maps as one frame list in processing order, poses in the output datum."""

    def __init__(self, maps: list[SfMap], datum: Datum) -> None:
        self.maps = maps
        self.datum = datum
        owners, rows, poses = [], [], []
        for k, sfmap in enumerate(maps):
            table = sfmap.frames
            owners.append(np.full(len(sfmap), k))
            rows.append(np.arange(len(sfmap)))
            poses.append(rebased_poses(table.T_world_cam, sfmap.datum, self.datum))
        self.owner = np.concatenate(owners)
        self.row = np.concatenate(rows)
        self.T_world_cam = np.concatenate(poses)
        self.session_id = np.concatenate([m.frames.session_id for m in maps]).astype(str)
        self.timestamp_ns = np.concatenate([m.frames.timestamp_ns for m in maps])
        self.frame_id = np.concatenate([m.frames.frame_id for m in maps]).astype(str)
        self.has_depth = np.concatenate([m.frames.has_depth for m in maps]).astype(bool)
        self._cache: OrderedDict[int, GridPoints | None] = OrderedDict()

    def keep(self, which: NDArray[np.bool_] | NDArray[np.intp]) -> None:
        """Keep the frames ``which`` selects (a mask, or indices in their new order), before
        any grid is read."""
        for name in ("owner", "row", "T_world_cam", "session_id", "timestamp_ns", "frame_id",
                     "has_depth"):
            setattr(self, name, getattr(self, name)[which])
        self._cache.clear()

    def repeated(self) -> tuple[NDArray[np.bool_], list[str]]:
        """Frames that repeat an earlier input's frame (same id, session, time, image and
        depth digests, and pose within 1 mm / 1e-6 in the output datum), and the ids that
        occur more than once with different content (each naming both inputs)."""
        first: dict[str, int] = {}
        repeat = np.zeros(len(self), bool)
        conflicts = []
        for index, frame_id in enumerate(self.frame_id):
            earlier = first.setdefault(frame_id, index)
            if earlier == index:
                continue
            if self._same(earlier, index):
                repeat[index] = True
            else:
                a, b = (self.maps[self.owner[i]].path for i in (earlier, index))
                conflicts.append(f"{frame_id} ({a} and {b})")
        return repeat, conflicts

    def _same(self, i: int, j: int) -> bool:
        tables = [self.maps[self.owner[k]].frames for k in (i, j)]
        ri, rj = int(self.row[i]), int(self.row[j])
        a, b = tables
        return bool(self.session_id[i] == self.session_id[j]
                    and self.timestamp_ns[i] == self.timestamp_ns[j]
                    and np.array_equal(a.image_sha256[ri], b.image_sha256[rj])
                    and np.array_equal(a.depth_sha256[ri], b.depth_sha256[rj])
                    and np.abs(self.T_world_cam[i, :3, 3] - self.T_world_cam[j, :3, 3]).max()
                    <= 1e-3
                    and np.abs(self.T_world_cam[i, :3, :3] - self.T_world_cam[j, :3, :3]).max()
                    <= 1e-6)

    def __len__(self) -> int:
        return len(self.owner)

    def grid(self, index: int) -> GridPoints | None:
        """Frame ``index``'s depth grid as points (LRU-cached, bounded)."""
        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        sfmap, row = self.maps[self.owner[index]], int(self.row[index])
        depth = sfmap.depth(row)
        value = None
        if depth is not None:
            camera = sfmap.cameras[sfmap.frame(row).depth_camera_id]
            value = grid_points(depth.metres, camera)
        self._cache[index] = value
        if len(self._cache) > GRID_CACHE:
            self._cache.popitem(last=False)
        return value


def policy_scores(inputs: FrameInputs, policy: Policy) -> NDArray[np.float64]:
    """The policy's score of every frame (one :class:`FrameInfo` at a time, none kept)."""
    starts: dict[str, int] = {}
    for session, t in zip(inputs.session_id, inputs.timestamp_ns):
        starts[session] = min(starts.get(session, int(t)), int(t))
    out = np.empty(len(inputs))
    for index, (k, row) in enumerate(zip(inputs.owner.tolist(), inputs.row.tolist())):
        table = inputs.maps[k].frames
        session = str(table.session_id[row])
        out[index] = policy.score(FrameInfo(
            frame_id=str(table.frame_id[row]), session_id=session,
            timestamp_ns=int(table.timestamp_ns[row]), session_start_ns=starts[session],
            scores={n: float(v[row]) for n, v in table.scores.items()}, input_index=k))
    return out


def select_frames(inputs: FrameInputs, scores: NDArray[np.float64], xi: float, radius_m: float,
            heading_gate_deg: float | None, denominator: Denominator,
            occlusion_tolerance: float | None, sessions: dict[str, SessionCounts],
            progress: Callable[[int], None] | None, start: int = 0,
            without_depth: str = "keep") -> tuple[NDArray[np.bool_], int]:
    """The paper's add / replace / discard pass; returns the kept mask and pair checks.
    The first ``start`` frames are taken as selected (a map that others are merged into).
    A frame without depth can be co-visible with nothing: it is added (``without_depth``
    "keep") or discarded ("drop")."""
    neighbours = Neighbours(inputs.T_world_cam, radius_m, heading_gate_deg)
    selected = np.zeros(len(inputs), bool)
    selected[:start] = True
    checks = 0
    for i in range(start, len(inputs)):
        counts = sessions[inputs.session_id[i]]
        counts.frames_in += 1
        if without_depth == "drop" and not inputs.has_depth[i]:
            counts.discarded += 1
            if progress is not None:
                progress(1)
            continue
        candidates = neighbours.of(i)
        candidates = candidates[candidates < i]
        candidates = candidates[selected[candidates]]
        above = np.zeros(0, np.intp)
        grid = inputs.grid(i)
        if len(candidates) and grid is not None:
            pairs = [(j, inputs.grid(int(j))) for j in candidates]
            pairs = [(j, g) for j, g in pairs if g is not None]
            if pairs:
                js = np.array([j for j, _ in pairs], np.intp)
                cov = covisibility([grid] * len(pairs), [g for _, g in pairs],
                                   np.repeat(inputs.T_world_cam[i][None], len(pairs), 0),
                                   inputs.T_world_cam[js], denominator, occlusion_tolerance)
                checks += len(pairs)
                above = js[cov >= xi]
        if len(above) == 0:
            selected[i] = True
            counts.added += 1
        elif scores[i] > scores[above].max():
            selected[above] = False
            for j in above:
                sessions[inputs.session_id[j]].replaced += 1
            selected[i] = True
            counts.added += 1
        else:
            counts.discarded += 1
        if progress is not None:
            progress(1)
    return selected, checks
