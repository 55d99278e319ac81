"""Run independent tasks in this process, on Dask's local process scheduler or on a
``dask.distributed`` cluster, with a progress tick per task and results in task order.

Dask is optional (the ``scale`` extra): one process needs neither it nor ``distributed``.
Tasks and their results must pickle; the workers of a cluster need the same files at the
same paths (a shared file system).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from contextlib import ExitStack
from typing import Any, Self

from .errors import ToolError

__all__ = ["SchedulerError", "TaskRunner", "describe_workers", "run_tasks"]


class SchedulerError(ToolError):
    """Dask is missing, or the scheduler cannot be reached."""


class TaskRunner:
    """Runs batches of independent tasks on one set of workers: the process pool or the
    cluster client is made at the first batch and kept for the others, so a job of several
    passes (a tile-set update decides, then writes) starts its worker processes, which
    import the tools afresh, once.

    Use as a context manager; :meth:`run` gives ``[function(t) for t in tasks]`` in task
    order, ticking ``progress`` once per finished task.
    """

    def __init__(self, workers: int, scheduler: str | None) -> None:
        self.workers = workers
        self.scheduler = scheduler
        self._stack = ExitStack()
        self._pool: Any = None
        self._client: Any = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    def run(self, function: Callable[[Any], Any], tasks: Sequence[Any],
            progress: Callable[[int], None] | None) -> list[Any]:
        if not tasks:
            return []
        if self.scheduler is None and self.workers <= 1:
            out = []
            for task in tasks:
                out.append(function(task))
                if progress is not None:
                    progress(1)
            return out
        if self.scheduler is not None:
            return self._on_cluster(function, tasks, progress)
        return self._on_processes(function, tasks, progress)

    def _on_cluster(self, function: Callable[[Any], Any], tasks: Sequence[Any],
                    progress: Callable[[int], None] | None) -> list[Any]:
        _dask()
        try:
            from distributed import Client, as_completed
        except ImportError:
            raise SchedulerError("--scheduler needs dask.distributed: pip install "
                                 "'sfmap[scale]'") from None
        if self._client is None:
            try:
                client = Client(self.scheduler, timeout=30)
            except OSError as exc:
                raise SchedulerError(f"cannot reach the Dask scheduler at {self.scheduler}: "
                                     f"{exc}") from None
            self._client = self._stack.enter_context(client)
        futures = self._client.map(function, tasks, pure=False)
        for _ in as_completed(futures):
            if progress is not None:
                progress(1)
        return list(self._client.gather(futures))

    def _on_processes(self, function: Callable[[Any], Any], tasks: Sequence[Any],
                      progress: Callable[[int], None] | None) -> list[Any]:
        dask = _dask()
        from dask.callbacks import Callback

        if self._pool is None:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            from dask.multiprocessing import initialize_worker_process

            context = multiprocessing.get_context(dask.config.get("multiprocessing.context",
                                                                  "spawn"))
            self._pool = self._stack.enter_context(ProcessPoolExecutor(
                self.workers, mp_context=context, initializer=initialize_worker_process))

        class _Ticks(Callback):  # type: ignore[misc]
            def _posttask(self, key: Any, result: Any, dsk: Any, state: Any, worker_id: Any
                          ) -> None:
                if progress is not None and str(key).startswith("task-"):
                    progress(1)

        delayed = [dask.delayed(function, pure=False)(t, dask_key_name=f"task-{n}")
                   for n, t in enumerate(tasks)]
        with _Ticks():
            # one task per dispatch: tile tasks are few and uneven, batches would idle workers
            return list(dask.compute(*delayed, scheduler="processes", pool=self._pool,
                                     chunksize=1))


def _dask() -> Any:
    try:
        import dask
    except ImportError:
        raise SchedulerError("parallel tasks need Dask: pip install 'sfmap[scale]' (or run "
                             "with --workers 1)") from None
    return dask


def run_tasks(function: Callable[[Any], Any], tasks: Sequence[Any], workers: int,
              scheduler: str | None, progress: Callable[[int], None] | None) -> list[Any]:
    """``[function(t) for t in tasks]`` as one batch of a :class:`TaskRunner`: in this
    process, on Dask's process scheduler or on a ``distributed`` cluster."""
    with TaskRunner(workers, scheduler) as runner:
        return runner.run(function, tasks, progress)


def describe_workers(workers: int, scheduler: str | None) -> str:
    if scheduler is not None:
        return f"distributed {scheduler}"
    return "in-process" if workers <= 1 else f"dask processes x{workers}"
