"""The worker processes behind ``sfmap serve``, seen from the server's event loop.

Each worker (:mod:`.worker`) is a process with the map open; the server sends it requests
over a pipe and a reader thread hands the answers back to the waiting coroutines. A worker
that dies (killed, out of memory) fails the requests it had, is started again, and its
generation number moves on, so that sessions pinned to the old process can be told they
ended instead of silently losing their history.
"""

from __future__ import annotations

import asyncio
import itertools
import multiprocessing
import queue
import threading
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

from ..common.errors import ToolError
from ..localize import LocalizerConfig
from .worker import RequestError, serve_worker

__all__ = ["WorkerGone", "WorkerPool", "WorkerStartError"]

#: Seconds a worker may take to open the map before the server gives up on it.
START_TIMEOUT_S = 300.0


class WorkerGone(Exception):
    """The worker died while it had the request (it is being restarted)."""


class WorkerStartError(ToolError):
    """A worker could not open the map (its reason: no descriptor set, a damaged file...)."""


@dataclass
class _Slot:
    """One worker process and the requests it has not answered yet."""

    index: int
    generation: int
    process: Any
    connection: Connection
    pending: dict[int, asyncio.Future[Any]] = field(default_factory=dict)
    #: Messages for the worker, sent in this order by the slot's sender thread (a send
    #: blocks until the worker reads, and a worker reads between requests).
    outbox: queue.SimpleQueue[Any] = field(default_factory=queue.SimpleQueue)


class WorkerPool:
    """``workers`` localizer processes over one map; requests go to a chosen worker."""

    def __init__(self, map_path: str, config: LocalizerConfig, workers: int = 1,
                 tiled: dict[str, Any] | None = None) -> None:
        self.map_path, self.config, self.tiled = map_path, config, dict(tiled or {})
        self.size = workers
        self.restarts = 0
        self._slots: list[_Slot] = []
        self._ids = itertools.count(1)
        self._context = multiprocessing.get_context("spawn")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closing = False

    @property
    def started(self) -> bool:
        return bool(self._slots)

    async def start(self) -> None:
        """Start every worker and wait until each has the map open (once; later calls do
        nothing). Raises :class:`WorkerStartError`, with no worker left running, when one
        cannot open the map."""
        if self.started:
            return
        self._loop = asyncio.get_running_loop()
        spawned = await asyncio.gather(*(asyncio.to_thread(self._spawn, k, 0)
                                         for k in range(self.size)), return_exceptions=True)
        failed = [s for s in spawned if isinstance(s, BaseException)]
        if failed:
            for slot in spawned:
                if isinstance(slot, _Slot):
                    slot.process.kill()
                    slot.connection.close()
            raise failed[0]
        self._slots = [s for s in spawned if isinstance(s, _Slot)]
        for slot in self._slots:
            self._watch(slot)

    def _spawn(self, index: int, generation: int) -> _Slot:
        ours, theirs = self._context.Pipe()
        process = self._context.Process(target=serve_worker, name=f"sfmap-serve-{index}",
                                        args=(theirs, self.map_path, self.config, self.tiled),
                                        daemon=True)
        process.start()
        theirs.close()
        if not ours.poll(START_TIMEOUT_S):
            process.kill()
            raise WorkerStartError(f"worker {index} did not open {self.map_path} in "
                                   f"{START_TIMEOUT_S:.0f} s")
        try:
            state, reason = ours.recv()
        except EOFError:
            state, reason = "failed", (f"{self.map_path}: worker {index} ended with exit code "
                                       f"{process.exitcode} while opening it")
        if state != "ready":
            process.join(5)
            raise WorkerStartError(reason)  # the localizer's own message, naming the map
        return _Slot(index, generation, process, ours)

    def _watch(self, slot: _Slot) -> None:
        threading.Thread(target=self._read, args=(slot,), name=f"sfmap-serve-read-{slot.index}",
                         daemon=True).start()
        threading.Thread(target=self._write, args=(slot,),
                         name=f"sfmap-serve-write-{slot.index}", daemon=True).start()

    def _write(self, slot: _Slot) -> None:
        """The sender thread of one worker: its outbox, first in first out, until ``None``
        or the pipe breaks (the reader then fails what is pending)."""
        while True:
            message = slot.outbox.get()
            try:
                slot.connection.send(message)
            except (OSError, ValueError):
                return
            if message is None:
                return

    def _read(self, slot: _Slot) -> None:
        """The reader thread of one worker: answers to their futures until the pipe ends."""
        assert self._loop is not None
        while True:
            try:
                request_id, ok, result = slot.connection.recv()
            except (EOFError, OSError):
                break
            future = slot.pending.pop(request_id, None)
            if future is not None:
                self._loop.call_soon_threadsafe(_settle, future, ok, result)
        for future in list(slot.pending.values()):
            self._loop.call_soon_threadsafe(_fail, future)
        slot.pending.clear()
        if not self._closing:
            self._loop.call_soon_threadsafe(lambda: asyncio.ensure_future(self._restart(slot)))

    async def _restart(self, slot: _Slot) -> None:
        slot.process.join(1)
        self.restarts += 1
        fresh = await asyncio.to_thread(self._spawn, slot.index, slot.generation + 1)
        self._slots[slot.index] = fresh
        self._watch(fresh)

    def generation(self, index: int) -> int:
        """How many times worker ``index`` was started again."""
        return self._slots[index].generation

    def alive(self, index: int) -> bool:
        return self._slots[index].process.is_alive()

    def load(self, index: int) -> int:
        return len(self._slots[index].pending)

    def pending(self) -> int:
        """Requests sent to workers and not answered yet."""
        return sum(len(slot.pending) for slot in self._slots)

    def least_loaded(self) -> int:
        return min(range(len(self._slots)), key=lambda k: (self.load(k), k))

    async def call(self, index: int, op: str, session: str | None, payload: Any = None,
                   generation: int | None = None) -> Any:
        """Send one request to worker ``index`` and wait for its answer; raises
        :class:`WorkerGone` when that worker is down or was restarted since ``generation``,
        :class:`RequestError` when the worker refused the request."""
        assert self._loop is not None
        slot = self._slots[index]
        if (generation is not None and slot.generation != generation) or \
                not slot.process.is_alive():
            raise WorkerGone(f"worker {index} restarted")
        request_id = next(self._ids)
        future: asyncio.Future[Any] = self._loop.create_future()
        slot.pending[request_id] = future
        slot.outbox.put((request_id, op, session, payload))
        return await future

    async def close(self) -> None:
        """Tell every worker to stop, then end the ones that do not."""
        self._closing = True
        for slot in self._slots:
            slot.outbox.put(None)
        for slot in self._slots:
            await asyncio.to_thread(slot.process.join, 10)
            if slot.process.is_alive():
                slot.process.kill()
            slot.connection.close()

    def pids(self) -> list[int]:
        return [int(slot.process.pid) for slot in self._slots]


def _settle(future: asyncio.Future[Any], ok: bool, result: Any) -> None:
    if future.done():
        return
    if ok:
        future.set_result(result)
    else:
        future.set_exception(RequestError(result["status"], result["field"], result["error"]))


def _fail(future: asyncio.Future[Any]) -> None:
    if not future.done():
        future.set_exception(WorkerGone("the worker ended while it had this request"))
