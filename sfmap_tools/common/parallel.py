"""Run independent tasks in this process, on Dask's local process scheduler or on a
``dask.distributed`` cluster, with a progress tick per task and results in task order.

Dask is optional (the ``scale`` extra): one process needs neither it nor ``distributed``.
Tasks and their results must pickle; the workers of a cluster need the same files at the
same paths (a shared file system).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from .errors import ToolError

__all__ = ["SchedulerError", "describe_workers", "run_tasks"]


class SchedulerError(ToolError):
    """Dask is missing, or the scheduler cannot be reached."""


def run_tasks(function: Callable[[Any], Any], tasks: Sequence[Any], workers: int,
               scheduler: str | None, progress: Callable[[int], None] | None) -> list[Any]:
    """``[function(t) for t in tasks]``, in this process, on Dask's process scheduler or on a
    ``distributed`` cluster; results in task order."""
    if not tasks:
        return []
    if scheduler is None and workers <= 1:
        out = []
        for task in tasks:
            out.append(function(task))
            if progress is not None:
                progress(1)
        return out
    try:
        import dask
    except ImportError:
        raise SchedulerError("parallel tasks need Dask: pip install 'sfmap[scale]' (or run "
                             "with --workers 1)") from None
    if scheduler is not None:
        try:
            from distributed import Client, as_completed
        except ImportError:
            raise SchedulerError("--scheduler needs dask.distributed: pip install "
                                 "'sfmap[scale]'") from None
        try:
            client = Client(scheduler, timeout=30)
        except OSError as exc:
            raise SchedulerError(f"cannot reach the Dask scheduler at {scheduler}: "
                                 f"{exc}") from None
        with client:
            futures = client.map(function, tasks, pure=False)
            for _ in as_completed(futures):
                if progress is not None:
                    progress(1)
            return client.gather(futures)
    from dask.callbacks import Callback

    class _Ticks(Callback):  # type: ignore[misc]
        def _posttask(self, key: Any, result: Any, dsk: Any, state: Any, worker_id: Any
                      ) -> None:
            if progress is not None and str(key).startswith("task-"):
                progress(1)

    delayed = [dask.delayed(function, pure=False)(t, dask_key_name=f"task-{n}")
               for n, t in enumerate(tasks)]
    with _Ticks():
        return list(dask.compute(*delayed, scheduler="processes", num_workers=workers))


def describe_workers(workers: int, scheduler: str | None) -> str:
    if scheduler is not None:
        return f"distributed {scheduler}"
    return "in-process" if workers <= 1 else f"dask processes x{workers}"
