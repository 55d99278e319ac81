"""``sfmap merge`` and ``sfmap sparsify``: keep frames sparse by co-visibility (SF-Loc).

Frames of all inputs are taken in order (input by input, file order within each). For each
incoming frame the map frames already selected within ``radius_m`` (KD-tree over camera
centres, optional heading gate) are its candidates; its co-visibility with each
(:mod:`sfmap_tools.curate.covis`) decides:

- all below ``xi``: the frame is **added**;
- some at or above ``xi`` and the policy scores it strictly higher than every one of those:
  they are **replaced** (removed) and the frame is added (local map update);
- otherwise it is **discarded**.

Poses of every input are re-expressed in the output datum through ECEF (exact). Descriptor
sets are kept when every input has them from the same model (card identity and parameter
arrays equal); ``require_descriptors`` refuses the merge otherwise. Frames keep their session
ids; the provenance log records the operation, its parameters and the counts. Only metadata
and a bounded cache of depth grids are held in memory; images and depth are streamed from the
inputs into the output. The result is deterministic for the same inputs in the same order.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sfmap_format import Datum, ProvenanceEntry, SfMap, __version__, open_map
from sfmap_format.writer import now_utc

from ..common.errors import ToolError
from ..common.framecopy import FramePicks, write_frames
from ..common.recode import RecodeOptions
from .covis import Denominator
from .policies import FrameInfo, parse_policy
from .selection import FrameInputs, SessionCounts, policy_scores, select_frames
from .stats import coverage, trajectory_coverage

__all__ = ["MergeError", "MergeResult", "SessionCounts", "merge_maps", "shared_descriptor_sets",
           "sparsify_map", "union_by_id"]

class MergeError(ToolError):
    """The inputs cannot be merged as asked (datums, ids, cameras or descriptor sets clash)."""


@dataclass
class MergeResult:
    output: str
    operation: str
    frames_in: int
    frames_out: int
    sessions: dict[str, SessionCounts]
    inputs: list[dict[str, Any]]
    descriptor_sets: list[str]
    storage_before_bytes: int
    storage_after_bytes: int
    road_km_before: float
    road_km_after: float
    pair_checks: int
    seconds: float
    warnings: list[str] = field(default_factory=list)
    #: Frames left out because an earlier input holds the same frame (id and content).
    frames_repeated: int = 0
    #: Whether the map's unit is the metre; without it road lengths are in thousands of map
    #: units and there is no MB/km (``road_km_*`` and ``mb_per_km_*`` are None in
    #: :meth:`to_dict`, ``road_map_units_*`` given instead).
    metric: bool = True

    def to_dict(self) -> dict[str, Any]:
        def per_km(size: int, km: float) -> float | None:
            return size / 1e6 / km if km > 0 and self.metric else None
        out = asdict(self)
        out["sessions"] = {k: {**asdict(v), "kept": v.kept} for k, v in self.sessions.items()}
        out["mb_per_km_before"] = per_km(self.storage_before_bytes, self.road_km_before)
        out["mb_per_km_after"] = per_km(self.storage_after_bytes, self.road_km_after)
        if not self.metric:
            for when in ("before", "after"):
                out[f"road_map_units_{when}"] = out.pop(f"road_km_{when}") * 1000
                out[f"road_km_{when}"] = None
        return out


def _output_datum(maps: list[SfMap], datum: Datum | None) -> Datum:
    kinds = {m.datum.is_geodetic for m in maps}
    if len(kinds) > 1:
        raise MergeError("cannot merge geo-referenced maps with maps whose datum is 'local'; "
                         "geo-reference the local ones first (sfmap georef)")
    if datum is not None:
        if not datum.is_geodetic and kinds == {True}:
            raise MergeError("a local output datum cannot hold geo-referenced inputs")
        return datum
    return maps[0].datum


def union_by_id(maps: list[SfMap], attribute: str, what: str) -> list[Any]:
    """The cameras or sessions (``attribute``) of all maps, once each; the same id declared
    differently is a MergeError."""
    merged: dict[str, Any] = {}
    for sfmap in maps:
        for key, value in getattr(sfmap, attribute).items():
            if key in merged and merged[key] != value:
                how = " (rebuild one with sfmap build --camera-id NAME)" \
                    if what == "camera" else ""
                raise MergeError(f"{what} {key!r} differs between inputs ({sfmap.path}); "
                                 f"rename it in one of them{how}")
            merged[key] = value
    return list(merged.values())


def shared_descriptor_sets(maps: list[SfMap], required: Sequence[str],
                           warnings: list[str]) -> list[str]:
    """Descriptor sets every map has from the same model and parameters (the others are
    dropped with a warning); a MergeError when one of ``required`` is not among them."""
    first = maps[0]
    shared = []
    for name, info in first.descriptor_sets.items():
        params = first.descriptor_params(name)
        same = True
        for other in maps[1:]:
            theirs = other.descriptor_sets.get(name)
            if theirs is None or theirs.card.identity != info.card.identity \
                    or theirs.dtype != info.dtype:
                same = False
                break
            other_params = other.descriptor_params(name)
            if set(other_params) != set(params) or any(
                    not np.array_equal(other_params[p], params[p]) for p in params):
                same = False
                break
        if same:
            shared.append(name)
        else:
            warnings.append(f"descriptor set {name!r} is not the same in every input; dropped")
    for name in required:
        if name not in shared:
            owners = [str(m.path) for m in maps if name not in m.descriptor_sets]
            detail = (f"missing in {', '.join(owners)}" if owners
                      else "made by different models or parameters in the inputs")
            raise MergeError(f"required descriptor set {name!r} is {detail}")
    return shared


#: What merge and sparsify do with frames that have no depth grid.
WITHOUT_DEPTH = ("keep", "drop")


def check_without_depth(value: str) -> None:
    if value not in WITHOUT_DEPTH:
        raise MergeError(f"without_depth must be one of {', '.join(WITHOUT_DEPTH)}, not "
                         f"{value!r}")


def depthless_warning(kept_without_depth: int, kept: int) -> list[str]:
    """The warning for kept frames without depth (none when there are none)."""
    if not kept_without_depth:
        return []
    return [(f"{kept_without_depth} of the {kept} kept frames have no depth: they can be "
             "co-visible with nothing, so every one is kept, and the localizer has no 3-D "
             "points on them; --without-depth drop leaves them out")]


def merge_maps(inputs: Sequence[str | os.PathLike[str]], output: str | os.PathLike[str], *,
               xi: float = 0.4, policy: str | Callable[[FrameInfo], float] = "incremental",
               radius_m: float = 20.0, heading_gate_deg: float | None = 90.0,
               denominator: Denominator | str = Denominator.all,
               occlusion_tolerance: float | None = None, datum: Datum | None = None,
               require_descriptors: Sequence[str] = (), overwrite: bool = False,
               operation: str = "merge", images: RecodeOptions | None = None,
               without_depth: str = "keep",
               progress: Callable[[int], None] | None = None) -> MergeResult:
    """Merge (or, with one input, sparsify) maps into ``output``; see the module docstring.
    ``images`` stores the kept frames' images smaller, grey or at another quality, as
    ``sfmap recode`` does (depth units are recode's alone). ``without_depth``: frames
    without depth are kept ("keep", with a warning: they are never co-visible, and the
    localizer has no 3-D points on them) or left out ("drop")."""
    started = time.perf_counter()
    if not inputs:
        raise MergeError("no input maps")
    if not 0.0 < xi <= 1.0:
        raise MergeError(f"xi must be in (0, 1], got {xi}")
    check_without_depth(without_depth)
    if images is not None and images.changes_depth:
        raise MergeError("merge and sparsify recode images only; change depth grids with "
                         "sfmap recode --depth-unit / --depth-factor")
    output = Path(output)
    paths = [Path(p) for p in inputs]
    if any(output.exists() and output.resolve() == p.resolve() for p in paths):
        raise MergeError(f"{output}: the output is one of the inputs; write a new file")
    chosen = parse_policy(policy)
    denominator = Denominator(denominator)
    warnings: list[str] = []
    with ExitStack() as stack:
        maps = [stack.enter_context(open_map(p)) for p in paths]
        out_datum = _output_datum(maps, datum)
        if not out_datum.is_geodetic and len(maps) > 1:
            warnings.append("inputs have datum 'local': their world frames are assumed to be "
                            "the same")
        frames = FrameInputs(maps, out_datum)
        repeated, conflicts = frames.repeated()
        input_of = frames.owner.copy()
        if conflicts:
            raise MergeError(f"frame ids occur in more than one input with different content "
                             f"(e.g. {', '.join(conflicts[:3])}); frame ids must be unique "
                             "across a merge unless the frame is the same")
        if repeated.any():
            frames.keep(~repeated)
            warnings.append(f"{int(repeated.sum())} frames are already in an earlier input "
                            "(same id and content): kept once")
        cameras = union_by_id(maps, "cameras", "camera")
        sessions_meta = union_by_id(maps, "sessions", "session")
        shared = shared_descriptor_sets(maps, require_descriptors, warnings)
        counts_by_session = {s.session_id: SessionCounts() for s in sessions_meta}
        selected, checks = select_frames(frames, policy_scores(frames, chosen), xi, radius_m,
                                   heading_gate_deg, denominator, occlusion_tolerance,
                                   counts_by_session, progress, without_depth=without_depth)
        if not selected.any():
            raise MergeError(f"no input frame has depth: --without-depth drop would write an "
                             f"empty map ({', '.join(map(str, paths))}); add depth first "
                             "(sfmap densify) or keep them")
        warnings += depthless_warning(int((selected & ~frames.has_depth).sum()),
                                      int(selected.sum()))
        parameters = {"xi": xi, "policy": chosen.name, "radius_m": radius_m,
                      "heading_gate_deg": heading_gate_deg, "denominator": denominator.value,
                      "occlusion_tolerance": occlusion_tolerance,
                      "without_depth": without_depth,
                      "require_descriptors": list(require_descriptors),
                      **({"images": asdict(images)} if images is not None else {})}
        before = trajectory_coverage(frames.T_world_cam, frames.session_id,
                                     frames.timestamp_ns, out_datum.is_geodetic)
        per_input = [{"path": str(m.path), "map_id": m.map_id, "frames": len(m),
                      "repeated": int(repeated[input_of == k].sum()),
                      "kept": int(selected[frames.owner == k].sum())}
                     for k, m in enumerate(maps)]
        result = MergeResult(
            output=str(output), operation=operation, frames_in=len(repeated),
            frames_repeated=int(repeated.sum()),
            frames_out=int(selected.sum()), sessions=counts_by_session, inputs=per_input,
            descriptor_sets=shared,
            storage_before_bytes=sum(p.stat().st_size for p in paths),
            storage_after_bytes=0, road_km_before=before.road_length_m / 1000,
            road_km_after=0.0, pair_checks=checks, seconds=0.0, warnings=warnings,
            metric=out_datum.is_metric)
        entry = ProvenanceEntry(
            operation=operation, time_utc=now_utc(), tool=f"sfmap {operation}",
            tool_version=__version__,
            inputs=tuple({"path": str(m.path), "map_id": m.map_id} for m in maps),
            parameters=parameters,
            result={"frames_in": result.frames_in, "frames_out": result.frames_out,
                    "inputs": per_input,
                    "sessions": {k: asdict(v) for k, v in counts_by_session.items()}})
        keep = np.flatnonzero(selected)
        write_frames(output, maps, FramePicks(frames.owner[keep], frames.row[keep],
                                              frames.T_world_cam[keep]),
                     out_datum, cameras=cameras, sessions=sessions_meta,
                     descriptor_sets=shared, entry=entry, images=images, overwrite=overwrite)
    with open_map(output) as written:
        result.road_km_after = coverage(written).road_length_m / 1000
    result.storage_after_bytes = output.stat().st_size
    result.seconds = time.perf_counter() - started
    return result


def sparsify_map(source: str | os.PathLike[str], output: str | os.PathLike[str],
                 **options: Any) -> MergeResult:
    """Keep a sparse subset of one map's frames (``merge_maps`` with a single input)."""
    return merge_maps([source], output, operation="sparsify", **options)
