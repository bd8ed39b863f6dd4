"""API latency under load: p50/p99 of GET /api/jobs and GET /api/runs/{id}/metrics with 50 clients.

Starts a real service in a temporary folder (`mhit serve --workers 0` plus one `mhit worker`), submits one
trot training job and, once it is running and has posted metrics, drives each endpoint with `--clients`
concurrent clients on loopback for at most `--requests` requests or `--seconds` seconds. The baseline is
`/healthz` measured the same way in the same run; the ratio is p99(endpoint) / p99(healthz).

  mhit bench api [--clients 50] [--requests 3000] [--seconds 20] [--think 0] [--jobs 200]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--clients", type=int, default=50, help="concurrent clients (default 50)")
    parser.add_argument("--requests", type=int, default=3000, help="requests per endpoint at most")
    parser.add_argument("--seconds", type=float, default=20.0, help="seconds per endpoint at most")
    parser.add_argument(
        "--think", type=float, default=0.0, help="pause between a client's requests (s); 0: closed loop"
    )
    parser.add_argument("--procs", type=int, default=4, help="load-generating processes")
    parser.add_argument("--jobs", type=int, default=200, help="extra queued jobs in the listing's table")
    parser.add_argument("--iterations", type=int, default=2000, help="iterations of the training job")
    parser.add_argument("--envs", type=int, default=16, help="environments of the training job")
    parser.add_argument(
        "--wait", type=float, default=180.0, help="seconds to wait for the job's first metrics"
    )


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _client_loop(url: str, clients: int, requests: int, seconds: float, think: float):
    latencies: list[float] = []
    errors = 0
    deadline = time.perf_counter() + seconds
    remaining = [requests]
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(timeout=30, limits=limits) as client:

        async def one() -> None:
            nonlocal errors
            while remaining[0] > 0 and time.perf_counter() < deadline:
                remaining[0] -= 1
                t0 = time.perf_counter()
                try:
                    r = await client.get(url)
                    ok = r.status_code == 200
                except httpx.HTTPError:
                    ok = False
                latencies.append(time.perf_counter() - t0)
                errors += not ok
                if think > 0:
                    await asyncio.sleep(think)

        await asyncio.gather(*(one() for _ in range(clients)))
    return latencies, errors


def _proc_main(url, clients, requests, seconds, think, out) -> None:
    out.put(asyncio.run(_client_loop(url, clients, requests, seconds, think)))


def _load(url: str, clients: int, requests: int, seconds: float, think: float, procs: int):
    """`clients` concurrent clients spread over `procs` processes, so the load generator is not the limit."""
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    out = ctx.Queue()
    procs = max(1, min(procs, clients))
    per = [clients // procs + (i < clients % procs) for i in range(procs)]
    ps = [
        ctx.Process(target=_proc_main, args=(url, n, max(1, requests // procs), seconds, think, out))
        for n in per
    ]
    for p in ps:
        p.start()
    results = [out.get(timeout=seconds + 120) for _ in ps]
    for p in ps:
        p.join(timeout=30)
    return [x for lat, _ in results for x in lat], sum(e for _, e in results)


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))] if xs else float("nan")


def run(args: argparse.Namespace) -> int:
    from jobs.cli import UsageError

    if args.clients <= 0 or args.requests <= 0 or args.seconds <= 0:
        raise UsageError("--clients, --requests and --seconds must be positive")
    tmp = Path(tempfile.mkdtemp(prefix="mhit-bench-api-"))
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    env = dict(os.environ, PYTHONPATH=str(ROOT), GIT_PYTHON_REFRESH="quiet")
    api = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "jobs.cli",
            "serve",
            "--port",
            str(port),
            "--data",
            str(tmp / "data"),
            "--workers",
            "0",
            "--log-level",
            "warning",
        ],
        env=env,
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=open(tmp / "api.log", "wb"),  # noqa: SIM115
    )
    worker = None
    try:
        for _ in range(300):
            try:
                if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        c = httpx.Client(base_url=base, timeout=30)
        job = c.post(
            "/api/jobs",
            json={
                "motion": "trot",
                "method": "srb",
                "iterations": args.iterations,
                "num_envs": args.envs,
                "overrides": {"eval_episodes": 1},
            },
        ).json()
        for i in range(args.jobs):
            c.post(
                "/api/jobs",
                json={
                    "motion": "backflip",
                    "method": "vanilla",
                    "seed": i,
                    "iterations": 10,
                    "num_envs": 4,
                    "priority": -1,
                },
            )
        worker = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "jobs.cli",
                "worker",
                "--api",
                base,
                "--work",
                str(tmp / "work"),
                "--slots",
                "1",
                "--threads",
                "1",
            ],
            env=env,
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=open(tmp / "worker.log", "wb"),  # noqa: SIM115
        )
        t0 = time.time()
        state = "queued"
        while time.time() - t0 < args.wait:
            j = c.get(f"/api/jobs/{job['id']}").json()
            state = j["state"]
            if j["iteration"] is not None or state in ("failed", "succeeded", "cancelled"):
                break
            time.sleep(0.5)
        training = state == "running"
        print(
            f"training job {job['id']}: {state}, iteration {j['iteration']} "
            f"({'running during the measurement' if training else 'NOT running: figures are without load'})"
        )
        targets = [
            ("/healthz", "/healthz"),
            ("GET /api/jobs", "/api/jobs?limit=50"),
            ("GET /api/runs/{id}/metrics", f"/api/runs/{job['run_id']}/metrics?max_points=500"),
        ]
        results = {}
        for name, path in targets:
            _load(base + path, min(args.clients, 10), 50, 5, 0.0, 1)  # warm-up
            lat, errors = _load(
                base + path, args.clients, args.requests, args.seconds, args.think, args.procs
            )
            results[name] = (lat, errors)
        base_p99 = _pct(results["/healthz"][0], 0.99)
        mode = "closed loop" if args.think <= 0 else f"{args.think * 1e3:.0f} ms think time"
        print(
            f"{args.clients} concurrent clients ({mode}, {args.procs} load processes), "
            f"<= {args.requests} requests or {args.seconds:.0f} s per endpoint; {os.cpu_count()} cores, "
            f"load average {os.getloadavg()[0]:.1f}"
        )
        print(f"{'endpoint':32s} {'n':>6s} {'err':>4s} {'p50 ms':>8s} {'p99 ms':>8s} {'p99/healthz':>12s}")
        for name, (lat, errors) in results.items():
            p50, p99 = _pct(lat, 0.5) * 1e3, _pct(lat, 0.99) * 1e3
            print(
                f"{name:32s} {len(lat):6d} {errors:4d} {p50:8.1f} {p99:8.1f} {p99 / (base_p99 * 1e3):12.2f}"
            )
        mean = statistics.mean(results["GET /api/jobs"][0]) * 1e3
        final = c.get(f"/api/jobs/{job['id']}").json()["state"]
        print(f"(mean GET /api/jobs {mean:.1f} ms; training job state at the end: {final})")
        c.close()
        return 0
    finally:
        for proc in (worker, api):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    proc.kill()
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
