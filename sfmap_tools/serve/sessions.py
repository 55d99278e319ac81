"""Device sessions of ``sfmap serve``: which worker holds each, its order and its idle clock."""

from __future__ import annotations

import asyncio
import secrets
import time
from dataclasses import dataclass, field

__all__ = ["Session", "SessionTable"]


@dataclass
class Session:
    """One device: the worker its track lives on (and that worker's generation), the last
    query time it sent, and a lock that runs its requests one at a time, in order."""

    id: str
    worker: int
    generation: int
    last_used: float = field(default_factory=time.monotonic)
    last_timestamp_ns: int | None = None
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)


class SessionTable:
    """Sessions by id; those idle longer than ``idle_s`` are expired by :meth:`expire`."""

    def __init__(self, idle_s: float) -> None:
        self.idle_s = idle_s
        self._sessions: dict[str, Session] = {}

    def __len__(self) -> int:
        return len(self._sessions)

    def create(self, worker: int, generation: int) -> Session:
        session = Session(secrets.token_urlsafe(16), worker, generation)
        self._sessions[session.id] = session
        return session

    def get(self, session_id: str) -> Session | None:
        return self._sessions.get(session_id)

    def remove(self, session_id: str) -> Session | None:
        return self._sessions.pop(session_id, None)

    def expire(self, now: float | None = None) -> list[Session]:
        """Remove and return the sessions idle for longer than ``idle_s`` (not those with a
        request running)."""
        now = time.monotonic() if now is None else now
        gone = [s for s in self._sessions.values()
                if now - s.last_used > self.idle_s and not s.lock.locked()]
        for session in gone:
            del self._sessions[session.id]
        return gone

    def on_worker(self, worker: int) -> int:
        return sum(1 for s in self._sessions.values() if s.worker == worker)
