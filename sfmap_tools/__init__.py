"""sfmap_tools: everything built on the sfmap format, in layers (each imports only those below):

- ``cli``: the ``sfmap`` command (nothing imports it);
- ``evaluate``, ``localize``, ``query``, ``synth``: what apps and users run;
- ``tiles``: ENU tile sets; ``curate``: merge, sparsify, statistics; ``describe``: features,
  models, descriptor sets, retrieval;
- ``build``: maps from mapping output; ``importers``: one module per source format;
- ``depth``, ``georef``: depth grids and dense depth; GNSS and geo-referencing;
- ``common``: image reading, times, tables, provenance, pose re-basing, frame copying.

The rule is checked by import-linter (``[tool.importlinter]`` in pyproject.toml) in the test
run. Importing the package is cheap (the format and its libraries load on first use), so the
``sfmap`` launcher can set up its signal handling before anything heavy is imported. Modules
that moved into the layers still import under their old names (``sfmap_tools.merge``), with a
DeprecationWarning, until the next minor release.
"""

from __future__ import annotations

import importlib
import sys
import warnings
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import types
    from collections.abc import Sequence
    from importlib.machinery import ModuleSpec

__all__ = ["MOVED", "__version__"]

#: Old module name -> where it lives now (moved into the layers).
MOVED = {f"sfmap_tools.{old}": f"sfmap_tools.{new}" for old, new in {
    "imageio": "common.imageio", "timeconv": "common.timeconv", "parallel": "common.parallel",
    "provenance": "common.provenance", "table": "common.table", "geojson": "common.geojson",
    "framecopy": "common.framecopy", "recode": "common.recode",
    "importers.textio": "common.textio", "gnss": "georef.gnss",
    "fix_geometry": "georef.fix_geometry", "horizontal": "georef.horizontal",
    "planesweep": "depth.planesweep", "densify": "depth.densify",
    "importers.depth": "depth.grids", "covis": "curate.covis", "policies": "curate.policies",
    "merge": "curate.merge", "stats": "curate.stats", "tiling": "tiles.write",
    "tile_update": "tiles.update", "features": "describe.features", "models": "describe.models",
    "model_export": "describe.model_export", "retrieve": "describe.retrieve",
    "descriptors": "describe", "descriptors.describe": "describe.descriptor_sets",
    "descriptors.vlad": "describe.vlad", "extract": "query.extract",
    "plots": "evaluate.plots"}.items()}


class _MovedModules:
    """Imports a moved module's old name as the module at its new place (one object): a
    meta-path finder and its loader (duck-typed: importlib.abc costs 18 ms at start-up)."""

    def find_spec(self, fullname: str, path: Sequence[str] | None,
                  target: types.ModuleType | None = None) -> ModuleSpec | None:
        if fullname not in MOVED:
            return None
        from importlib.machinery import ModuleSpec

        return ModuleSpec(fullname, self)

    def create_module(self, spec: ModuleSpec) -> types.ModuleType:
        warnings.warn(f"{spec.name} moved to {MOVED[spec.name]}; the old name goes in the next "
                      "minor release", DeprecationWarning, stacklevel=2)
        return importlib.import_module(MOVED[spec.name])

    def exec_module(self, module: types.ModuleType) -> None:
        """Nothing to run: the module at the new place is already imported."""


if not any(isinstance(finder, _MovedModules) for finder in sys.meta_path):
    sys.meta_path.insert(0, _MovedModules())


def __getattr__(name: str) -> object:
    if name == "__version__":
        from sfmap_format import __version__

        return __version__
    raise AttributeError(f"module 'sfmap_tools' has no attribute {name!r}")
