"""The house rules (issue 27): the import contract of pyproject.toml holds, no private name
crosses a module, old module names still import, and every tool error has one root."""

from __future__ import annotations

import ast
import importlib
import re
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

import sfmap_tools
from sfmap_tools.common.errors import SourceError, ToolError, ToolUsageError

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("sfmap_format", "sfmap_tools")


def test_the_import_contract_holds():
    """import-linter (the dev extra) checks the layers of sfmap_tools, that sfmap_format
    imports none of them, and that no tool imports a private module of the format."""
    lint = Path(sys.executable).with_name("lint-imports")
    assert lint.exists(), "import-linter is in the dev extra: pip install -e '.[dev]'"
    result = subprocess.run([str(lint), "--no-cache"], cwd=REPO, capture_output=True,
                            text=True, timeout=300, check=False)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    assert "3 kept, 0 broken" in result.stdout


def test_the_lint_holds():
    """ruff (pinned in the dev extra) with the rules pyproject.toml selects, on every Python
    file of the repository."""
    ruff = Path(sys.executable).with_name("ruff")
    assert ruff.exists(), "ruff is in the dev extra: pip install -e '.[dev]'"
    result = subprocess.run([str(ruff), "check", "--no-cache", "--output-format", "concise",
                             "."], cwd=REPO, capture_output=True, text=True, timeout=300,
                            check=False)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]


def test_the_embedded_api_type_checks():
    """mypy (pinned in the dev extra) on the packages apps embed (both ship ``py.typed``;
    ``files`` in pyproject.toml names them): their annotations must be what their code does.
    .ci/run runs the same check before the suite, so here it reads a warm cache."""
    mypy = Path(sys.executable).with_name("mypy")
    assert mypy.exists(), "mypy is in the dev extra: pip install -e '.[dev]'"
    result = subprocess.run([str(mypy)], cwd=REPO, capture_output=True, text=True,
                            timeout=300, check=False)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    checked = re.search(r"no issues found in (\d+) source files", result.stdout)
    assert checked and int(checked.group(1)) >= 40, result.stdout  # the four packages


def _modules() -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in (REPO / package).rglob("*.py"):
            name = ".".join(path.relative_to(REPO).with_suffix("").parts)
            found[name.removesuffix(".__init__")] = path
    return found


def test_no_private_name_is_imported_from_another_module():
    modules = _modules()
    crossing = []
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.ImportFrom):
                continue
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*parts, *([base] if base else [])])
            if not base.startswith(PACKAGES):
                continue
            for alias in node.names:
                private = alias.name.startswith("_") and not alias.name.startswith("__")
                if private and f"{base}.{alias.name}" not in modules and base != name:
                    crossing.append(f"{name} <- {base}.{alias.name}")
    assert crossing == []


@pytest.mark.parametrize("old", sorted(sfmap_tools.MOVED))
def test_a_moved_module_still_imports_under_its_old_name(old, monkeypatch):
    monkeypatch.delitem(sys.modules, old, raising=False)  # imported afresh, and put back
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        module = importlib.import_module(old)
    assert module is importlib.import_module(sfmap_tools.MOVED[old])
    assert any(issubclass(w.category, DeprecationWarning) and sfmap_tools.MOVED[old]
               in str(w.message) for w in caught)


def test_every_tool_error_has_the_one_root():
    from sfmap_format import SfmapError
    from sfmap_tools.curate.merge import MergeError
    from sfmap_tools.describe.models import ModelError
    from sfmap_tools.evaluate.plots import PlotUnavailableError
    from sfmap_tools.georef.estimate import GeorefError
    from sfmap_tools.georef.fix_geometry import UnobservableError
    from sfmap_tools.georef.gnss import GnssReadError
    from sfmap_tools.importers.base import MissingDatumError
    from sfmap_tools.localize import LocalizerError
    from sfmap_tools.query import QueryError
    from sfmap_tools.tiles.write import TilingError

    for error in (MergeError, ModelError, PlotUnavailableError, GeorefError, UnobservableError,
                  GnssReadError, MissingDatumError, LocalizerError, QueryError, TilingError,
                  SourceError):
        assert issubclass(error, ToolError) and issubclass(error, SfmapError)
        assert issubclass(error, ValueError)
    assert issubclass(MissingDatumError, ToolUsageError) and issubclass(QueryError, ToolUsageError)
    assert str(SourceError("a", "b")) == "('a', 'b')" and str(SourceError("plain")) == "plain"


def test_the_cli_maps_the_root_to_its_exit_codes(tmp_path):
    """Handlers no command repeats: a ToolError is exit 1, a usage error exit 2, each one
    error line, also where no command catches it."""
    from typer.testing import CliRunner

    from sfmap_tools.cli.app import app, exit_code

    assert exit_code(SourceError("x")) == 1 and exit_code(ToolUsageError("x")) == 2
    assert exit_code(KeyError("a bug")) is None
    source = tmp_path / "src"
    source.mkdir()
    (source / "sfmap-import.json").write_text('{"layout": "sfmap-import/1"}')
    result = CliRunner().invoke(app, ["build", str(source), "-o", str(tmp_path / "m.sfmap.h5"),
                                      "--local"])
    assert result.exit_code == 1 and result.output.count("error:") == 1, result.output
    assert "camera" in result.output and "Traceback" not in result.output


def test_every_importer_keeps_the_contract_and_its_options_are_checked(tmp_path):
    """Each format module has typed Options, detect and load (the Importer protocol); build
    takes the dataclass or a mapping of its fields, and names the fields on a typo."""
    from dataclasses import fields

    from sfmap_tools.build import build
    from sfmap_tools.importers import IMPORTERS, importer_options
    from sfmap_tools.importers.colmap import Options as ColmapOptions

    for name, module in IMPORTERS.items():
        assert callable(module.detect) and callable(module.load), name
        assert fields(module.Options) and importer_options(name) == module.Options()
    assert importer_options("colmap", {"images": tmp_path}) == ColmapOptions(images=tmp_path)
    with pytest.raises(ToolUsageError, match="the colmap importer takes images, session_id; "
                                             "not imges"):
        importer_options("colmap", {"imges": tmp_path})
    with pytest.raises(ToolUsageError, match="takes images, session_id"):
        build(tmp_path, tmp_path / "m.sfmap.h5", format="colmap",
              importer_options={"imges": tmp_path})
    assert not (tmp_path / "m.sfmap.h5").exists()


def test_the_cli_starts_without_the_format_library_and_names_every_codec():
    """Importing the command (its shared options included) leaves sfmap_format and its
    libraries unloaded (start-up, signal handling); the codec help still names the registry."""
    from sfmap_format.codecs import IMAGE_CODECS
    from sfmap_tools.cli.options import CODEC

    loaded = subprocess.run([sys.executable, "-c", "import sys, sfmap_tools.cli.app; "
                             "print(sorted(m for m in sys.modules if m.startswith(('sfmap_format', "
                             "'h5py'))))"], capture_output=True, text=True, timeout=60, check=True)
    assert loaded.stdout.strip() == "[]"
    help_text = CODEC.__metadata__[0].help
    assert all(codec in help_text for codec in IMAGE_CODECS)
