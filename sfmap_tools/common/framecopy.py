"""Write chosen frames of several open maps into one new map, streaming images and depth.

``merge``, ``sparsify`` and ``tile`` all end the same way: a list of (input, row, pose) picks
becomes a map file with the inputs' images, depth, sigma and descriptor rows byte for byte
(images optionally recoded), the union of the cameras and sessions they use, the descriptor
sets every input shares, and one provenance entry. The file is written atomically.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sfmap_format import Datum, DescriptorSetInfo, MapWriter, ProvenanceEntry, SfMap
from sfmap_format.redaction import merge_redactions

from .poses import moved_frame
from .recode import ImageRecoder, RecodeOptions

__all__ = ["FramePicks", "write_frames"]


@dataclass(frozen=True)
class FramePicks:
    """Frames to write, in output order: input index, row in that input, pose in the output
    datum ``(N, 4, 4)``."""

    source: NDArray[np.intp]
    row: NDArray[np.intp]
    T_world_cam: NDArray[np.float64]

    def __len__(self) -> int:
        return len(self.source)


def write_frames(output: str | os.PathLike[str], maps: Sequence[SfMap], picks: FramePicks,
                 datum: Datum, *, cameras: Sequence[object], sessions: Sequence[object],
                 descriptor_sets: Sequence[str], entry: ProvenanceEntry,
                 images: RecodeOptions | None = None, overwrite: bool = False,
                 map_id: str | None = None,
                 progress: Callable[[int], None] | None = None) -> None:
    """Write ``picks`` of ``maps`` to ``output`` (see the module docstring). ``cameras`` and
    ``sessions`` are declared as given; ``descriptor_sets`` must be the same in every input
    (see :func:`sfmap_tools.curate.merge.shared_descriptor_sets`)."""
    used: set[str] = set()
    for k, sfmap in enumerate(maps):
        # Only the picked rows: a lazily opened input of millions of frames is not read whole.
        rows = np.unique(picks.row[picks.source == k])
        used.update(str(c) for c in set(sfmap.frame_table(rows).camera_id))
    recoder = ImageRecoder(cameras, used, images or RecodeOptions())  # type: ignore[arg-type]
    score_names = sorted({n for m in maps for n in m.manifest.score_names})
    with MapWriter(output, datum=datum, cameras=recoder.cameras, sessions=sessions,  # type: ignore[arg-type]
                   overwrite=overwrite, provenance=maps[0].provenance, map_id=map_id,
                   score_names=score_names,
                   pose_covariance=any(m.manifest.has_pose_covariance for m in maps),
                   redaction=merge_redactions(m.manifest.redaction for m in maps)) as writer:
        for name in descriptor_sets:
            info: DescriptorSetInfo = maps[0].descriptor_sets[name]
            writer.add_descriptor_set(info, maps[0].descriptor_params(name))
        if recoder.redaction is not None:
            writer.add_redaction(recoder.redaction)
        matrices = [{n: m.descriptors(n) for n in descriptor_sets} for m in maps]
        for k, row, pose in zip(picks.source.tolist(), picks.row.tolist(), picks.T_world_cam):
            sfmap = maps[k]
            frame = sfmap.frame(row)
            if not np.array_equal(frame.T_world_cam, pose):  # another datum, or a new pose
                frame = moved_frame(frame, pose)
            frame, image = recoder.recode(frame, sfmap.image_bytes(row), sfmap.path)
            writer.add_frame(frame, image=image,
                             depth=sfmap.depth_bytes(row) or None,
                             depth_sigma=sfmap.depth_sigma_bytes(row) or None,
                             descriptors={n: matrices[k][n][row] for n in descriptor_sets})
            if progress is not None:
                progress(1)
        writer.add_provenance(entry)
