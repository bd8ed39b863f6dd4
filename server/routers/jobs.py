"""Jobs: submit, list with filters and pagination, read, cancel."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Response, status
from sqlalchemy import func, select
from starlette.concurrency import run_in_threadpool

from mhit_core.names import METHODS_FROM_SRB
from server import queue
from server.models import Job, Run
from server.routers.common import (
    Authorized,
    JobId,
    ResponseCache,
    ServiceDep,
    field_error,
    job_or_404,
    job_out,
    jobs_out,
    json_response,
    publish_jobs,
)
from server.schemas import JobCreate, JobList, JobOut, JobState, MethodName, MotionName

router = APIRouter(prefix="/api/jobs", tags=["jobs"])


@router.post("", status_code=status.HTTP_201_CREATED, dependencies=Authorized)
def submit_job(body: JobCreate, svc: ServiceDep) -> JobOut:
    """Queue one training job. mhit/dt/it start from an SRB run (`from_run_id`) and wait until it succeeds."""
    if body.method in METHODS_FROM_SRB and body.from_run_id is None:
        raise field_error("from_run_id", f"method {body.method!r} starts from an SRB run: give from_run_id")
    with svc.db.write() as s:
        if body.from_run_id is not None:
            src = s.get(Run, body.from_run_id)
            if src is None:
                raise field_error("from_run_id", f"run {body.from_run_id} does not exist")
            if src.job is not None and src.job.state in ("failed", "cancelled"):
                raise field_error("from_run_id", f"run {body.from_run_id} did not succeed ({src.job.state})")
        job = queue.create_job(
            s,
            motion=body.motion,
            method=body.method,
            seed=body.seed,
            iterations=body.iterations,
            num_envs=body.num_envs,
            priority=body.priority,
            overrides=body.overrides,
            from_run_id=body.from_run_id,
            max_attempts=body.max_attempts or svc.settings.max_attempts,
            runs_dir=svc.settings.runs_dir,
        )
        job_id = job.id
    publish_jobs(svc, [job_id])
    return get_job(job_id, svc)


@router.get("", response_model=JobList)
async def list_jobs(
    svc: ServiceDep,
    state: JobState | None = None,
    motion: MotionName | None = None,
    method: MethodName | None = None,
    experiment_id: Annotated[int | None, Query(ge=1, le=2**53)] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=2**53)] = 0,
) -> Response:
    """Newest first. Answers come from a cache keyed by the job table's version (bumped on every change)."""
    key = ("jobs", svc.cache.version(ResponseCache.JOBS), state, motion, method, experiment_id, limit, offset)
    cached = svc.cache.get(key)
    if cached is None:
        cached = await run_in_threadpool(_list_jobs, svc, state, motion, method, experiment_id, limit, offset)
        svc.cache.put(key, cached)
    return cached


def _list_jobs(svc, state, motion, method, experiment_id, limit: int, offset: int) -> Response:
    filters = []
    if state is not None:
        filters.append(Job.state == state)
    if motion is not None:
        filters.append(Job.motion == motion)
    if method is not None:
        filters.append(Job.method == method)
    if experiment_id is not None:
        filters.append(Job.experiment_id == experiment_id)
    with svc.db.read() as s:
        total = s.scalar(select(func.count(Job.id)).where(*filters)) or 0
        jobs = list(
            s.scalars(
                select(Job).where(*filters).order_by(Job.id.desc()).limit(limit).offset(offset)
            ).unique()
        )
        return json_response(JobList(items=jobs_out(s, jobs, svc.settings), total=total))


@router.get("/{job_id}")
def get_job(job_id: JobId, svc: ServiceDep) -> JobOut:
    with svc.db.read() as s:
        job = job_or_404(s, job_id)
        return job_out(job, queue.dependencies(s, [job.id])[job.id], svc.settings)


@router.post("/{job_id}/cancel", dependencies=Authorized)
def cancel_job(job_id: JobId, svc: ServiceDep) -> JobOut:
    """Queued: cancelled at once. Running: cancelling until the trainer checkpoints and exits (SIGTERM),
    or SIGKILL after the grace period. A finished job is left as it is (409)."""
    with svc.db.write() as s:
        job = job_or_404(s, job_id)
        if job.state in ("succeeded", "failed", "cancelled"):
            raise HTTPException(status.HTTP_409_CONFLICT, detail=f"job {job_id} already {job.state}")
        changed = [j.id for j in queue.request_cancel(s, job)]
    publish_jobs(svc, changed)
    return get_job(job_id, svc)
