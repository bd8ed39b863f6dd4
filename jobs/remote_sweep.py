"""`mhit sweep --api URL`: the sweep as one experiment of a running service, then its progress.

The plan is the local sweep's (`jobs.commands.sweep.build_plan`, checked here first so a typo costs no
round trip), but what runs it is the service: one `POST /api/experiments` (server/routers/experiments.py)
makes the SRB pretraining per seed and every method x seed job with its dependency, and the service's
workers (or its Ray or Slurm executor) train them wherever they are. The route validates the body as it
does for the dashboard, so its 422 is shown as one line naming the field, the same message a dashboard
user sees. Following the experiment is read-only polling of `GET /api/jobs?experiment_id=`: stopping it
(Ctrl-C, or `--detach`) leaves the experiment running in the service.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import httpx

from jobs.cli import UsageError
from jobs.replies import error_detail

TERMINAL = ("succeeded", "failed", "cancelled")
POLL_S = 2.0
GIVE_UP_S = 300.0  # following: an API away this long in a row ends the command (the experiment goes on)


class ApiError(Exception):
    """The API could not be reached or refused the request for a reason other than its input; one line."""


def experiment_body(args: argparse.Namespace, plan: dict[str, Any]) -> dict[str, Any]:
    """The `POST /api/experiments` body of a sweep's plan. The service's experiments number their seeds
    0..N-1 and train on the workers' threads, so a seed list that is not 0..N-1, --threads and --parallel
    have no meaning there and are refused rather than silently dropped."""
    from mhit_core.training.config import parse_value

    seeds = plan["seeds"]
    if seeds != list(range(len(seeds))):
        raise UsageError(
            f"--seeds {args.seeds}: a service's experiment runs seeds 0..N-1; give a count (--seeds {len(seeds)})"
        )
    if args.threads is not None or args.parallel != 1:
        raise UsageError(
            "--threads/--parallel: with --api the service's workers choose (mhit worker --threads, --slots)"
        )
    overrides: dict[str, Any] = {}
    for item in plan["overrides"]:  # each KEY=VALUE already passed apply_overrides in build_plan
        key, _, raw = item.partition("=")
        overrides[key.strip()] = parse_value(raw.strip())
    body: dict[str, Any] = {
        "name": args.name or f"{plan['motion']} sweep: {','.join(plan['methods'])} x {len(seeds)} seeds",
        "motion": plan["motion"],
        "methods": plan["methods"],
        "seeds": len(seeds),
        "overrides": overrides,
    }
    if plan["iterations"] is not None:
        body["iterations"] = plan["iterations"]
    if plan["srb_iterations"] is not None:
        body["srb_iterations"] = plan["srb_iterations"]
    if plan["envs"] is not None:
        body["num_envs"] = plan["envs"]
    if args.priority is not None:
        body["priority"] = args.priority
    return body


def _refusal(r: httpx.Response) -> str:
    """A refusal as one line: FastAPI's validation detail names the field."""
    return error_detail(r) or f"HTTP {r.status_code}"


def _request(client: httpx.Client, method: str, path: str, **kwargs: Any) -> httpx.Response:
    try:
        return client.request(method, path, **kwargs)
    except httpx.HTTPError as exc:
        raise ApiError(f"cannot reach the API at {client.base_url} ({type(exc).__name__}: {exc})") from None


def submit(client: httpx.Client, body: dict[str, Any]) -> dict[str, Any]:
    """Create the experiment; a refused body is a UsageError (exit 2), any other failure an ApiError."""
    r = _request(client, "POST", "/api/experiments", json=body)
    if r.status_code == 201:
        return r.json()
    if r.status_code in (400, 413, 422):
        raise UsageError(f"the service refused the sweep: {_refusal(r)}")
    if r.status_code == 401:  # a wrong --token is bad input too
        raise UsageError(f"the API at {client.base_url} refused the token (--token or $MHIT_TOKEN)")
    raise ApiError(f"the API at {client.base_url} answered {r.status_code}: {_refusal(r)}")


def _jobs(client: httpx.Client, exp_id: int) -> list[dict[str, Any]]:
    r = _request(client, "GET", "/api/jobs", params={"experiment_id": exp_id, "limit": 1000})
    if r.status_code != 200:
        raise ApiError(f"GET /api/jobs answered {r.status_code}: {_refusal(r)}")
    return sorted(r.json()["items"], key=lambda j: j["id"])


def _done_iterations(job: dict[str, Any]) -> int:
    if job["state"] in TERMINAL:
        return int(job["iterations"])
    return 0 if job["iteration"] is None else min(int(job["iteration"]) + 1, int(job["iterations"]))


def _tag(job: dict[str, Any]) -> str:
    return f"job {job['id']} {job['method']} seed {job['seed']}"


def follow(client: httpx.Client, exp: dict[str, Any], url: str, progress: bool) -> int:
    """Poll the experiment's jobs until each has ended: a bar of iterations over the whole experiment on
    stderr naming the running jobs, a line per job that did not succeed, then the tally. Exit 0 when every
    job succeeded, 1 otherwise."""
    bar = None
    reported: set[int] = set()
    away_since: float | None = None
    try:
        while True:
            try:
                jobs = _jobs(client, exp["id"])
                away_since = None
            except ApiError as exc:
                # an API restart is routine (the service recovers its jobs): wait for it, within reason
                away_since = away_since or time.monotonic()
                if time.monotonic() - away_since > GIVE_UP_S:
                    raise ApiError(f"{exc}; the experiment goes on in the service: {url}") from None
                time.sleep(POLL_S)
                continue
            total = sum(int(j["iterations"]) for j in jobs)
            if progress and bar is None:
                from tqdm import tqdm

                bar = tqdm(total=total, file=sys.stderr, unit="it", dynamic_ncols=True, desc="experiment")
            for j in jobs:
                if j["state"] in ("failed", "cancelled") and j["id"] not in reported:
                    reported.add(j["id"])
                    line = f"{_tag(j)}: {j['state']}: {j['message']}"
                    if bar is not None:
                        bar.write(line, file=sys.stderr)
                    else:
                        sys.stderr.write(line + "\n")
            if bar is not None:
                running = [
                    f"{_tag(j)} it {_done_iterations(j)}/{j['iterations']}"
                    for j in jobs
                    if j["state"] in ("running", "cancelling")
                ]
                idle = (
                    "experiment: done" if all(j["state"] in TERMINAL for j in jobs) else "experiment: queued"
                )
                bar.set_description_str("; ".join(running) or idle, refresh=False)
                bar.update(max(0, sum(_done_iterations(j) for j in jobs) - bar.n))
            if jobs and all(j["state"] in TERMINAL for j in jobs):
                break
            time.sleep(POLL_S)
    finally:
        if bar is not None:
            bar.close()
    ok = sum(j["state"] == "succeeded" for j in jobs)
    sys.stderr.write(f"mhit sweep: {ok}/{len(jobs)} jobs succeeded, {len(jobs) - ok} did not; see {url}\n")
    return 0 if ok == len(jobs) else 1


def run(args: argparse.Namespace, plan: dict[str, Any]) -> int:
    api = args.api.rstrip("/")
    if not api.startswith(("http://", "https://")):
        raise UsageError(f"--api must be an http(s) URL, got {args.api!r}")
    body = experiment_body(args, plan)
    headers = {"Authorization": f"Bearer {args.token}"} if args.token else {}
    with httpx.Client(base_url=api, headers=headers, timeout=60) as client:
        try:
            exp = submit(client, body)
            url = f"{api}/#/experiments/{exp['id']}"
            print(
                f"mhit sweep: experiment {exp['id']} ({len(exp['job_ids'])} jobs) submitted: {url}",
                flush=True,
            )
            if args.detach:
                return 0
            try:
                return follow(client, exp, url, progress=not args.no_progress)
            except KeyboardInterrupt:
                sys.stderr.write(
                    f"mhit sweep: stopped following; the experiment goes on in the service: {url}\n"
                )
                return 130
        except ApiError as exc:
            sys.stderr.write(f"mhit sweep: error: {exc}\n")
            return 1
