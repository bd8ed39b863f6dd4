"""`GET /api/events`: Server-Sent Events for job changes (`job`) and new metrics (`metrics`)."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import APIRouter, Header, Query, Request
from fastapi.sse import EventSourceResponse, ServerSentEvent

from server.routers.common import ServiceDep

router = APIRouter(tags=["events"])


@router.get("/api/events", response_class=EventSourceResponse)
async def events(
    request: Request,
    svc: ServiceDep,
    run_id: Annotated[
        int | None, Query(description="only this run's metrics events (job events always)")
    ] = None,
    last_event_id: Annotated[str | None, Header(alias="Last-Event-ID")] = None,
    limit: Annotated[
        int | None, Query(ge=1, description="close after this many events (scripts, tests)")
    ] = None,
) -> AsyncIterator[ServerSentEvent]:
    """Each event has an id; a client reconnecting with `Last-Event-ID` gets the events it missed (from a
    buffer of the latest 2000). FastAPI sends a keep-alive comment every 15 s of silence."""
    sub, backlog = svc.bus.subscribe(last_event_id)
    sent = 0
    try:
        yield ServerSentEvent(comment="connected", retry=2000)
        pending = list(backlog)
        while True:
            if pending:
                ev = pending.pop(0)
            else:
                try:
                    ev = await asyncio.wait_for(sub.queue.get(), timeout=5.0)
                except TimeoutError:
                    if await request.is_disconnected():
                        return
                    continue
            if ev is None:
                return
            if ev.event == "metrics" and run_id is not None and ev.data.get("run_id") != run_id:
                continue
            yield ServerSentEvent(data=ev.data, event=ev.event, id=ev.id)
            sent += 1
            if limit is not None and sent >= limit:
                return
    finally:
        svc.bus.unsubscribe(sub)
