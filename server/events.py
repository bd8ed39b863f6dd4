"""Live updates: an in-process event bus behind `GET /api/events` (Server-Sent Events).

Only the API process writes the database, so it sees every change and can publish it here. Publishers run
in request threads; each subscriber is an asyncio queue fed with `call_soon_threadsafe`. A ring buffer keeps
the latest events so a reconnecting browser that sends `Last-Event-ID` gets what it missed. Ids are
`<boot>-<n>`: after an API restart old ids no longer match and the client simply refetches its lists.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Event:
    id: str
    seq: int
    event: str  # "job" | "metrics"
    data: dict[str, Any]


class _Subscriber:
    def __init__(self, loop: asyncio.AbstractEventLoop, maxsize: int) -> None:
        self.loop = loop
        self.queue: asyncio.Queue[Event | None] = asyncio.Queue(maxsize=maxsize)

    def offer(self, ev: Event) -> None:
        # A stalled client: drop rather than grow without bound.
        with contextlib.suppress(asyncio.QueueFull):
            self.queue.put_nowait(ev)


class EventBus:
    def __init__(self, buffer: int = 2000, queue_size: int = 5000) -> None:
        self.boot = str(int(time.time()))
        self._seq = 0
        self._lock = threading.Lock()
        self._buffer: deque[Event] = deque(maxlen=buffer)
        self._subs: set[_Subscriber] = set()
        self._queue_size = queue_size

    def publish(self, event: str, data: dict[str, Any]) -> Event:
        with self._lock:
            self._seq += 1
            ev = Event(f"{self.boot}-{self._seq}", self._seq, event, data)
            self._buffer.append(ev)
            subs = list(self._subs)
        for sub in subs:
            try:
                sub.loop.call_soon_threadsafe(sub.offer, ev)
            except RuntimeError:  # loop closed
                self._subs.discard(sub)
        return ev

    def subscribe(self, last_event_id: str | None = None) -> tuple[_Subscriber, list[Event]]:
        """Register a subscriber; return it with the buffered events after `last_event_id` (same boot)."""
        sub = _Subscriber(asyncio.get_running_loop(), self._queue_size)
        with self._lock:
            self._subs.add(sub)
            backlog: list[Event] = []
            if last_event_id and "-" in last_event_id:
                boot, _, seq = last_event_id.partition("-")
                if boot == self.boot and seq.isdigit():
                    backlog = [e for e in self._buffer if e.seq > int(seq)]
        return sub, backlog

    def unsubscribe(self, sub: _Subscriber) -> None:
        with self._lock:
            self._subs.discard(sub)

    def close(self) -> None:
        with self._lock:
            subs = list(self._subs)
        for sub in subs:
            with contextlib.suppress(RuntimeError):
                sub.loop.call_soon_threadsafe(sub.offer, None)
