"""How an exporter writes its folder: beside the target, renamed into place when complete."""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from ..common.errors import ToolUsageError

__all__ = ["write_export_folder"]

Report = TypeVar("Report")


def write_export_folder(output: Path, overwrite: bool, entries: frozenset[str], kind: str,
                        write: Callable[[Path], Report]) -> Report:
    """``write(folder)`` into a new folder beside ``output``, then the folder renamed to
    ``output``; a failure leaves ``output`` as it was. ``overwrite`` replaces only a folder of
    an earlier export (holding nothing but ``entries``), never one with other files."""
    if output.exists() and not overwrite:
        raise ToolUsageError(f"{output}: output exists; pass --overwrite to replace it")
    if output.exists() and not (output.is_dir()
                                and {p.name for p in output.iterdir()} <= entries):
        raise ToolUsageError(f"{output}: not a {kind} export (it holds other files); "
                             "--overwrite replaces only an earlier export")
    output.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{output.name}.", dir=output.parent))
    try:
        report = write(work)
        if output.exists():
            shutil.rmtree(output)
        work.rename(output)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return report
