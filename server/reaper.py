"""The reaper: a task in the API's lifespan that requeues jobs whose lease expired (their worker died)."""

from __future__ import annotations

import asyncio
import logging

from starlette.concurrency import run_in_threadpool

from server import queue
from server.routers.common import Service, publish_jobs

log = logging.getLogger("mhit.reaper")


def reap_once(svc: Service) -> list[int]:
    with svc.db.write() as s:
        changed = [j.id for j in queue.reap(s)]
    if changed:
        log.warning("reaper: requeued or failed jobs %s (lease expired)", changed)
        publish_jobs(svc, changed)
    return changed


async def reaper_loop(svc: Service) -> None:
    while True:
        await asyncio.sleep(svc.settings.reaper_s)
        try:
            await run_in_threadpool(reap_once, svc)
        except asyncio.CancelledError:
            raise
        except Exception:  # a locked database must not kill the reaper; try again next round
            log.exception("reaper round failed")
