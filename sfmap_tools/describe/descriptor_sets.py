"""Add a global-descriptor set to an existing map (``sfmap describe``).

The model is the built-in VLAD, fitted on the map's own images (codebook and PCA on up to
``fit_frames`` frames spread evenly over the map), or a registered ONNX model
(:mod:`sfmap_tools.describe.models`); every frame is then described in one streaming pass and
the map is written anew with the set, its parameters and a provenance entry; images, depth and
existing sets are copied unchanged.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from sfmap_format import SfMap, open_map
from sfmap_format.convert import copy_frames, refuse_same_file, writer_like

from ..common.provenance import derived_from
from . import vlad
from .features import FeatureExtractor
from .models import ModelError, OnnxDescriptor, OnnxLocalFeatures, load_model

__all__ = ["MODELS", "describe_map", "like_set"]

#: Built-in descriptor models; ONNX models registered with ``sfmap models add`` work too.
MODELS = (vlad.NAME,)


def _images(sfmap: SfMap, indices: np.ndarray) -> Iterator[np.ndarray]:
    for i in indices:
        yield sfmap.image(int(i))


def _vlad_locals(local: str) -> tuple[vlad.VladSettings, FeatureExtractor | None]:
    """VLAD settings for ``local`` (keypoints, dense, or a registered local-features model)
    and the model that extracts them."""
    if local in vlad.SIFT_LOCALS:
        return vlad.VladSettings(local=local), None
    try:
        extractor = load_model(local, kind="local-features")
    except ModelError as exc:
        raise ValueError(f"VLAD local descriptors must be keypoints, dense or a registered "
                         f"local-features model: {exc}") from None
    assert isinstance(extractor, OnnxLocalFeatures)
    return vlad.VladSettings(local=extractor.name, model_identity=extractor.identity), extractor


def like_set(path: str | os.PathLike[str], name: str | None) -> tuple[Any, dict[str, Any]]:
    """The VLAD set ``name`` (or the only one) of a map or tile set, and its parameters: what
    ``describe --like`` copies so that a new drive can join a described map."""
    from sfmap_format.tiles import TileFiles, TileSet, is_tileset_path

    path = Path(path)
    if is_tileset_path(path):
        tileset = TileSet.read(path)
        if not tileset.tiles:
            raise ValueError(f"{path}: the tile set has no tiles to take a descriptor set from")
        path = TileFiles(path).path(tileset.tiles[0])
    with open_map(path, lazy=True) as sfmap:
        sets = sfmap.descriptor_sets
        chosen = name or (next(iter(sets)) if len(sets) == 1 else None)
        if chosen is None or chosen not in sets:
            raise ValueError(f"{path}: no descriptor set {name or ''!r} to describe like (it "
                             f"has: {', '.join(sets) or 'none'}); pass --name")
        info = sets[chosen]
        if not vlad.is_vlad(info.card):
            raise ValueError(f"{path}: set {chosen!r} is not a VLAD set; --like copies fitted "
                             "VLAD parameters (an ONNX model needs no fitting: use --model)")
        return info, sfmap.descriptor_params(chosen)


def describe_map(source: str | os.PathLike[str], output: str | os.PathLike[str], *,
                 model: str = vlad.NAME, name: str | None = None, clusters: int = 64,
                 dim: int = vlad.DEFAULT_DIM, fit_frames: int = 300,
                 local: str = vlad.DEFAULT_LOCAL,
                 like: str | os.PathLike[str] | None = None, overwrite: bool = False,
                 progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Write ``output``: ``source`` plus a descriptor set computed by ``model``, or, with
    ``like`` (a map or tile set), by the VLAD set that one already has, parameters and all,
    so that the two can be merged with the set kept."""
    source, output = Path(source), Path(output)
    refuse_same_file(source, output)
    started = time.perf_counter()
    liked = like_set(like, name) if like is not None else None
    with open_map(source) as sfmap:
        set_name = name or (vlad.card_name(local.split("@")[0]) if model == vlad.NAME else model)
        if liked is not None:
            set_name = liked[0].name
        if set_name in sfmap.descriptor_sets:
            raise ValueError(f"{source}: already has a descriptor set {set_name!r}; pass "
                             "another --name")
        if liked is not None:
            info, params = liked
            copied = vlad.VladModel.from_params(info, params)
            fit = np.zeros(0, int)

            def rows(i: int) -> dict[str, np.ndarray]:
                return {set_name: copied.describe(sfmap.image(i))}
        elif len(sfmap) < 3:
            raise ValueError(f"{source}: {len(sfmap)} frames; fitting the model needs at least 3")
        elif model == vlad.NAME:
            settings, extractor = _vlad_locals(local)
            fit = np.unique(np.linspace(0, len(sfmap) - 1,
                                        min(fit_frames, len(sfmap))).astype(int))
            fitted, raw = vlad.fit_vlad(_images(sfmap, fit), _images(sfmap, fit),
                                        clusters=clusters, dim=dim, settings=settings,
                                        extractor=extractor)
            cached = {int(i): row for i, row in zip(fit, raw)}  # fit frames: described once
            info, params = fitted.descriptor_set(set_name), fitted.params()

            def rows(i: int) -> dict[str, np.ndarray]:
                vector = cached.pop(i) if i in cached else fitted.raw(sfmap.image(i))
                return {set_name: fitted.project(vector)}
        else:  # a registered ONNX model (sfmap models add)
            onnx_model = load_model(model, kind="global")
            assert isinstance(onnx_model, OnnxDescriptor)
            fit = np.zeros(0, int)
            info, params = onnx_model.descriptor_set(set_name), {}

            def rows(i: int) -> dict[str, np.ndarray]:
                return {set_name: onnx_model.describe(sfmap.image(i))}

        with writer_like(sfmap, output, overwrite=overwrite, keep_identity=False) as writer:
            writer.add_descriptor_set(info, params)
            copy_frames(sfmap, writer, progress=progress, extra_descriptors=rows)
            summary = {"output": str(output), "descriptor_set": set_name,
                       "model": info.card.to_dict(), "frames": len(sfmap),
                       "fit_frames": len(fit), "warnings": []}
            if liked is None and model == vlad.NAME and info.card.dim < dim:
                summary["warnings"].append(
                    f"asked for {dim}-D descriptors; the VLADs of the {len(fit)} fit frames "
                    f"span {info.card.dim} dimensions, so the set is {info.card.dim}-D (fit on "
                    "more, and more varied, frames, or ask for fewer dimensions with --dim)")
            writer.add_provenance(derived_from(
                "describe", source, sfmap,
                {"model": model, "name": set_name, "clusters": clusters, "dim": dim,
                 "fit_frames": fit_frames, "local": local,
                 **({"like": str(like)} if like is not None else {})},
                {"frames": len(sfmap), "dim": info.card.dim}))
    summary["seconds"] = time.perf_counter() - started
    return summary
