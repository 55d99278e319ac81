"""Copying maps: lossless re-encoding (HDF5 <-> zip) and the frame-streaming helper it uses.

Blobs are copied byte for byte, descriptor rows keep their stored dtype, and the manifest
(identity, datum, sessions, history, extensions, optional ones included) is carried over, so a
converted map is the same logical map in another encoding.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from .model import Camera, Datum, Frame, Session
from .reader import SfMap, open_map
from .writer import MapWriter

__all__ = ["DepthBlobs", "convert", "copy_frames", "refuse_same_file", "writer_like"]

#: A frame's metadata with its depth PNG and depth-sigma PNG (either may be None).
DepthBlobs = tuple[Frame, bytes | None, bytes | None]


def refuse_same_file(source: str | os.PathLike[str], output: str | os.PathLike[str]) -> None:
    """``ValueError`` when ``output`` is the file ``source`` (a map is never rewritten in
    place: tools derive a new one, and a crash must leave the input intact)."""
    output = Path(output)
    if output.exists() and output.resolve() == Path(source).resolve():
        raise ValueError(f"{output}: input and output are the same file; write a new map")


def writer_like(source: SfMap, path: str | os.PathLike[str], *, overwrite: bool = False,
                encoding: str | None = None, keep_identity: bool = True,
                descriptor_sets: Iterable[str] | None = None,
                datum: Datum | None = None,
                extra_cameras: Iterable[Camera] = (),
                sessions: Iterable[Session] | None = None,
                cameras: Iterable[Camera] | None = None) -> MapWriter:
    """A :class:`MapWriter` declared with ``source``'s datum, cameras, sessions, descriptor
    sets (all, or the names given), extensions and history.

    ``keep_identity`` keeps the map id and creation time (a re-encoding); tools that make a
    new map (merge, sparsify) pass False and append their own provenance entry. ``datum``
    replaces the source's (for tools that re-express the poses, such as geo-referencing);
    ``extra_cameras`` are declared beside the source's (new depth grids, say); ``sessions``
    replaces the source's sessions (a subset keeping only those it has frames of), and
    ``cameras`` its cameras (images stored at another size).
    """
    manifest = source.manifest
    declared = list(manifest.cameras if cameras is None else cameras)
    known = {c.camera_id for c in declared}
    declared += [c for c in extra_cameras if c.camera_id not in known]
    writer = MapWriter(path, datum=datum or manifest.datum, cameras=declared,
                       sessions=manifest.sessions if sessions is None else sessions,
                       overwrite=overwrite, encoding=encoding,
                       map_id=manifest.map_id if keep_identity else None,
                       created_utc=manifest.created_utc if keep_identity else None,
                       provenance=manifest.provenance, score_names=manifest.score_names,
                       pose_covariance=manifest.has_pose_covariance,
                       redaction=manifest.redaction)
    names = list(source.descriptor_sets) if descriptor_sets is None else list(descriptor_sets)
    try:
        for name in names:
            writer.add_descriptor_set(source.descriptor_sets[name], source.descriptor_params(name))
        for name, ext in source.extensions.items():
            writer.add_extension(ext, source.extension_arrays(name))
    except BaseException:
        writer.abort()
        raise
    return writer


def copy_frames(source: SfMap, writer: MapWriter, indices: Iterable[int] | None = None,
                progress: Callable[[int], None] | None = None,
                edit: Callable[[int, Frame], Frame] | None = None,
                extra_descriptors: Callable[[int], dict[str, Any]] | None = None,
                depth: Callable[[int, Frame], DepthBlobs] | None = None,
                image: Callable[[int, Frame, bytes], tuple[Frame, bytes]] | None = None
                ) -> int:
    """Stream frames (all, or ``indices`` in the order given) from ``source`` into ``writer``.

    Descriptor rows are copied for the sets the writer declares that the source has;
    ``extra_descriptors(index)`` gives the rows of new sets; ``edit(index, frame)`` may return
    changed metadata (a new pose, say); ``depth(index, frame)`` may replace the depth: it
    returns the frame's metadata (depth camera and unit) with its depth and depth-sigma PNGs;
    ``image(index, frame, data)`` may replace the image bytes (re-encoded) and the frame's
    metadata that describes them (its image quality). Returns the number copied.
    """
    matrices = {name: source.descriptors(name) for name in writer.descriptor_sets
                if name in source.descriptor_sets}
    order = range(len(source)) if indices is None else indices
    copied = 0
    for i in order:
        frame = source.frame(i) if edit is None else edit(i, source.frame(i))
        if depth is None:
            png, sigma = source.depth_bytes(i) or None, source.depth_sigma_bytes(i) or None
        else:
            frame, png, sigma = depth(i, frame)
        rows = {name: matrix[i] for name, matrix in matrices.items()}
        if extra_descriptors is not None:
            rows.update(extra_descriptors(i))
        data = source.image_bytes(i)
        if image is not None:
            frame, data = image(i, frame, data)
        writer.add_frame(frame, image=data, depth=png, descriptors=rows, depth_sigma=sigma)
        copied += 1
        if progress is not None:
            progress(1)
    return copied


def convert(source_path: str | os.PathLike[str], target_path: str | os.PathLike[str], *,
            overwrite: bool = False, encoding: str | None = None,
            progress: Callable[[int], None] | None = None) -> Path:
    """Re-encode a map (encoding chosen from the target's suffix unless given); returns it."""
    source_path, target_path = Path(source_path), Path(target_path)
    refuse_same_file(source_path, target_path)
    with open_map(source_path) as source:
        with writer_like(source, target_path, overwrite=overwrite, encoding=encoding) as writer:
            copy_frames(source, writer, progress=progress)
    return target_path
