"""A ready localization case from a rendered street: the map and the queries.

Session A of :func:`sfmap_tools.synth.generate`, with its true poses (so that a measurement
is of the localizer, not of geo-referencing), is built, sparsified and described (VLAD);
session B's folder is the queries (images, ``images.txt``, odometry in ``poses.txt``, truth in
``groundtruth.txt``). The serve tests and ``benchmarks/serve_bench.py`` start from it.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from sfmap_format import Datum

from ..build import build
from ..curate.merge import sparsify_map
from ..describe.descriptor_sets import describe_map
from . import SynthConfig, generate

__all__ = ["localization_scene"]


def localization_scene(root: Path, config: SynthConfig, xi: float = 0.5, dim: int = 64
                       ) -> tuple[Path, Path]:
    """Render ``config`` (two sessions or more) into ``root / "scene"`` and build
    ``root / "map.sfmap.h5"`` from session A (Xi ``xi``, VLAD of ``dim``); returns the map and
    session B's folder."""
    described = generate(root / "scene", config)
    datum = Datum(**{k: described["datum"][k] for k in ("origin_lat_deg", "origin_lon_deg",
                                                        "origin_height_m")})
    mapping = root / "scene" / "session-a"
    shutil.copy(mapping / "groundtruth.txt", mapping / "poses.txt")
    build(mapping, root / "a.sfmap.h5", datum=datum)
    sparsify_map(root / "a.sfmap.h5", root / "sparse.sfmap.h5", xi=xi)
    describe_map(root / "sparse.sfmap.h5", root / "map.sfmap.h5", dim=dim)
    return root / "map.sfmap.h5", root / "scene" / "session-b"
