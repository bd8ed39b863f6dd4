"""API latency under load: p50/p95/p99 of GET /api/jobs and GET /api/runs/{id}/metrics with 50 clients.

Starts a real service in a temporary folder (`mhit serve --workers 0` plus one `mhit worker`, the worker's
local executor running the trainer at its default lower CPU priority), queues `--jobs` extra jobs so the
listing reads a real table, submits one trot SRB training job and, once it is running and posting metrics,
drives each endpoint with `--clients` concurrent keep-alive connections on loopback.

Client models (both are run unless `--model` picks one):
- `dashboard`: each client sends a request, waits for the whole answer, then thinks for a time drawn
  uniformly from [0.5, 1.5] x `--think` (default 0.5 s) and starts at a random phase, like 50 open
  dashboards polling. Offered load ~= clients / think (100 req/s by default). This is the bar's model.
- `closed`: zero think time; every client sends its next request as soon as the last answer arrived. On
  2 cores (one of them training) this is a throughput test: latency = clients / throughput.

The load generator is one asyncio process (uvloop when installed) writing raw HTTP/1.1 on keep-alive
sockets (~tens of microseconds per request), separate from the API process; its CPU still shares the
machine. Each endpoint runs for at most `--seconds` seconds or `--requests` requests per model. The
baseline is `/healthz` measured the same way in the same run (ratio p99(endpoint) / p99(healthz)); the
bar's ratio is p99 / 50 ms. `vers` counts distinct answers seen: the caches were invalidated by the
training job's writes during the measurement, not served from one frozen entry. `api us` and `gen us` are
the CPU microseconds per answered request of the API process and of the load generator (from /proc).

  mhit bench api [--clients 50] [--seconds 10] [--requests 20000] [--think 0.5] [--model both]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent
BAR_MS = 50.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--clients", type=int, default=50, help="concurrent clients (default 50)")
    parser.add_argument("--requests", type=int, default=20000, help="requests per endpoint and model at most")
    parser.add_argument("--seconds", type=float, default=10.0, help="seconds per endpoint and model at most")
    parser.add_argument(
        "--think", type=float, default=0.5, help="dashboard model: mean think time between requests (s)"
    )
    parser.add_argument("--model", choices=("both", "dashboard", "closed"), default="both")
    parser.add_argument("--jobs", type=int, default=200, help="extra queued jobs in the listing's table")
    parser.add_argument("--iterations", type=int, default=2000, help="iterations of the training job")
    parser.add_argument("--envs", type=int, default=16, help="environments of the training job")
    parser.add_argument(
        "--wait", type=float, default=180.0, help="seconds to wait for the job's first metrics"
    )
    parser.add_argument(
        "--api-log-level",
        default="warning",
        help="mhit serve --log-level (info: uvicorn's access log on, a line per request; default warning)",
    )
    parser.add_argument(
        "--history",
        type=int,
        default=2000,
        help="iterations of the second, long run whose curves are also measured (0: none)",
    )


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Connection(asyncio.BufferedProtocol):
    """One keep-alive HTTP/1.1 connection that reads answers straight into a reusable buffer.

    The load generator shares the cores with the API, so it must cost little per request: no parser
    library, no copies of the body (asyncio's StreamReader copies a 150 KB answer several times).
    """

    def __init__(self) -> None:
        self.buf = bytearray(1 << 18)
        self.n = 0
        self.need = -1  # bytes of the whole answer once its head has arrived
        self.body_at = 0
        self.status = 0
        self.done: asyncio.Future | None = None
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport) -> None:
        self.transport = transport

    def get_buffer(self, sizehint: int) -> memoryview:
        if len(self.buf) - self.n < 65536:
            self.buf.extend(bytes(len(self.buf)))
        return memoryview(self.buf)[self.n :]

    def buffer_updated(self, nbytes: int) -> None:
        self.n += nbytes
        if self.need < 0:
            end = self.buf.find(b"\r\n\r\n", 0, self.n)
            if end < 0:
                return
            head = bytes(self.buf[:end]).lower()
            self.status = int(head[9:12])
            at = head.find(b"\r\ncontent-length:")
            if at < 0:
                return self._finish(ConnectionError("answer without Content-Length"))
            stop = head.find(b"\r\n", at + 2)
            self.body_at = end + 4
            self.need = self.body_at + int(head[at + 17 : stop if stop > 0 else len(head)])
        if self.n >= self.need:
            self._finish(None)

    def _finish(self, exc: Exception | None) -> None:
        if self.done is not None and not self.done.done():
            if exc is None:
                self.done.set_result((self.status, self.need))
            else:
                self.done.set_exception(exc)

    def connection_lost(self, exc: Exception | None) -> None:
        self._finish(exc or ConnectionError("connection closed"))

    async def get(self, request: bytes) -> tuple[int, int]:
        """Send one request, wait for its whole answer: (status, size). The body stays in `self.buf`."""
        self.n, self.need = 0, -1
        self.done = asyncio.get_running_loop().create_future()
        self.transport.write(request)
        return await self.done

    def body_digest(self) -> int:
        return hash(bytes(self.buf[self.body_at : self.need]))


async def _drive(
    host: str, port: int, path: str, clients: int, requests: int, seconds: float, think: float
) -> dict:
    """`clients` keep-alive connections; think > 0: dashboard model (uniform 0.5-1.5 x think, random phase)."""
    latencies: list[float] = []
    errors = 0
    seen: set[int] = set()
    remaining = [requests]
    request = f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\nAccept: application/json\r\n\r\n".encode()
    rng = random.Random(0)
    loop = asyncio.get_running_loop()
    deadline = time.perf_counter() + seconds

    async def one(phase: float) -> None:
        nonlocal errors
        transport, conn = await loop.create_connection(_Connection, host, port)
        k = 0
        try:
            if think > 0:
                await asyncio.sleep(phase)
            while remaining[0] > 0 and time.perf_counter() < deadline:
                remaining[0] -= 1
                t0 = time.perf_counter()
                try:
                    status, _ = await conn.get(request)
                except ConnectionError:
                    errors += 1
                    transport.close()
                    transport, conn = await loop.create_connection(_Connection, host, port)
                    continue
                latencies.append(time.perf_counter() - t0)
                if status != 200:
                    errors += 1
                if k % 8 == 0:  # every 8th answer: which versions of the answer were served
                    seen.add(conn.body_digest())
                k += 1
                if think > 0:
                    await asyncio.sleep(think * (0.5 + rng.random()))
        finally:
            transport.close()

    t_start = time.perf_counter()
    await asyncio.gather(*(one(rng.random() * think) for _ in range(clients)))
    elapsed = time.perf_counter() - t_start
    return {"latencies": latencies, "errors": errors, "versions": len(seen), "elapsed": elapsed}


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))] if xs else float("nan")


def _load(host: str, port: int, path: str, clients: int, requests: int, seconds: float, think: float):
    try:
        import uvloop

        return uvloop.run(_drive(host, port, path, clients, requests, seconds, think))
    except ImportError:
        return asyncio.run(_drive(host, port, path, clients, requests, seconds, think))


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (Linux /proc), to show where the cores went."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def _trainer_pids(worker_pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                fields = (p / "stat").read_text().rsplit(")", 1)[1].split()
                if int(fields[1]) == worker_pid:
                    out.append(int(p.name))
            except (OSError, IndexError, ValueError):
                continue
    return out


class HistoryRun(threading.Thread):
    """A second run with a long history, kept live: the bench holds its job's lease like a worker does and
    posts one iteration a second (with the real run's metric keys) plus heartbeats, through the worker API.
    Its curves are what a user watching a long training sees; the real trainer runs alongside."""

    def __init__(self, c: httpx.Client, job_id: int, token: str, keys: list[str], start: int) -> None:
        super().__init__(daemon=True)
        self.c, self.job_id, self.token, self.keys, self.next = c, job_id, token, keys, start
        self.stop = threading.Event()

    def post(self, iterations: range) -> None:
        rng = random.Random(iterations.start)
        items = [{"iteration": i, "metrics": {k: rng.uniform(-1, 1) for k in self.keys}} for i in iterations]
        r = self.c.post(
            f"/api/worker/jobs/{self.job_id}/metrics", json={"lease_token": self.token, "items": items}
        )
        r.raise_for_status()

    def run(self) -> None:
        while not self.stop.wait(1.0):
            self.post(range(self.next, self.next + 1))
            self.next += 1
            if self.next % 3 == 0:
                self.c.post(
                    f"/api/worker/jobs/{self.job_id}/heartbeat", json={"lease_token": self.token}
                ).raise_for_status()


def run(args: argparse.Namespace) -> int:
    from jobs.cli import UsageError

    if args.clients <= 0 or args.requests <= 0 or args.seconds <= 0 or args.think <= 0:
        raise UsageError("--clients, --requests, --seconds and --think must be positive")
    tmp = Path(tempfile.mkdtemp(prefix="mhit-bench-api-"))
    host, port = "127.0.0.1", _free_port()
    base = f"http://{host}:{port}"
    env = dict(os.environ, PYTHONPATH=str(ROOT), GIT_PYTHON_REFRESH="quiet")
    serve = [sys.executable, "-m", "jobs.cli", "serve", "--port", str(port), "--data", str(tmp / "data")]
    api = subprocess.Popen(
        [*serve, "--workers", "0", "--viewer", "off", "--log-level", args.api_log_level],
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
        hist_job = None
        if args.history > 0:  # claimed by the bench itself before the worker starts
            hist_job = c.post(
                "/api/jobs",
                json={"motion": "trot", "method": "srb", "iterations": 10**6, "num_envs": 16, "priority": 9},
            ).json()
            hist_spec = c.post("/api/worker/claim", json={"worker_id": "bench-history"}).json()
            assert hist_spec["job_id"] == hist_job["id"], hist_spec
        for i in range(args.jobs):  # older, lower-priority jobs: the listing's table, never claimed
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
        # The newest job, so it heads the listed page and its progress and heartbeats change the answer.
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
        worker_cmd = [sys.executable, "-m", "jobs.cli", "worker", "--api", base, "--work", str(tmp / "work")]
        worker = subprocess.Popen(
            [*worker_cmd, "--slots", "1", "--threads", "1"],
            env=env,
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=open(tmp / "worker.log", "wb"),  # noqa: SIM115
        )
        t0 = time.time()
        state, j = "queued", {}
        while time.time() - t0 < args.wait:
            j = c.get(f"/api/jobs/{job['id']}").json()
            state = j["state"]
            if j["iteration"] is not None or state in ("failed", "succeeded", "cancelled"):
                break
            time.sleep(0.5)
        training = state == "running"
        trainers = _trainer_pids(worker.pid)
        nice = [os.getpriority(os.PRIO_PROCESS, p) for p in trainers]
        print(
            f"training job {job['id']}: {state}, iteration {j.get('iteration')}, trainer pid(s) {trainers} "
            f"nice {nice} ({'running during the measurement' if training else 'NOT running: no load'})"
        )
        metrics_path = f"/api/runs/{job['run_id']}/metrics?max_points=500"
        first = c.get(metrics_path).json()
        targets = [
            ("/healthz", "/healthz"),
            ("GET /api/jobs", "/api/jobs?limit=50"),
            ("GET /api/runs/{id}/metrics", metrics_path),
        ]
        history = None
        if hist_job is not None:
            keys = first["keys"] or [f"metric{i}" for i in range(30)]
            history = HistoryRun(c, hist_job["id"], hist_spec["lease_token"], keys, args.history)
            for b in range(0, args.history, 200):
                history.post(range(b, min(b + 200, args.history)))
            hist_path = f"/api/runs/{hist_job['run_id']}/metrics?max_points=500"
            c.get(hist_path).raise_for_status()  # the first read loads the run into memory
            targets.append((f"GET .../metrics ({args.history} it.)", hist_path))
            history.start()
            print(
                f"long run {hist_job['run_id']}: {args.history} iterations x {len(keys)} keys stored, "
                "one more posted every second during the measurement"
            )
        models = ["dashboard", "closed"] if args.model == "both" else [args.model]
        results: dict[str, dict[str, dict]] = {}
        cpu0 = {"api": _cpu_s(api.pid), "bench": _cpu_s(os.getpid())}
        cpu0.update({f"trainer {p}": _cpu_s(p) for p in trainers})
        wall0 = time.perf_counter()
        for model in models:
            think = args.think if model == "dashboard" else 0.0
            results[model] = {}
            for name, path in targets:
                _load(host, port, path, min(args.clients, 10), 50, 3, 0.0)  # warm-up
                c0 = (_cpu_s(api.pid), _cpu_s(os.getpid()))
                r = _load(host, port, path, args.clients, args.requests, args.seconds, think)
                n = max(1, len(r["latencies"]))
                r["api_us"] = (_cpu_s(api.pid) - c0[0]) / n * 1e6  # CPU per answered request
                r["gen_us"] = (_cpu_s(os.getpid()) - c0[1]) / n * 1e6
                results[model][name] = r
        wall = time.perf_counter() - wall0
        if history is not None:
            history.stop.set()
            history.join(10)
        cpu = {"api": _cpu_s(api.pid), "bench": _cpu_s(os.getpid())}
        cpu.update({f"trainer {p}": _cpu_s(p) for p in trainers})
        last = c.get(metrics_path).json()
        final = c.get(f"/api/jobs/{job['id']}").json()
        load = os.getloadavg()
        print(
            f"{args.clients} concurrent clients on loopback; <= {args.requests} requests or "
            f"{args.seconds:.0f} s per endpoint and model; {os.cpu_count()} cores, "
            f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}"
        )
        print(
            f"metrics of the training run during the measurement: {first['total_iterations']} -> "
            f"{last['total_iterations']} iterations stored (job state at the end: {final['state']})"
        )
        share = ", ".join(f"{k} {(cpu[k] - cpu0[k]) / wall:.2f}" for k in cpu)
        print(f"CPU cores used over the {wall:.0f} s of measurement: {share}")
        for model, per in results.items():
            desc = (
                f"dashboard model: think uniform {0.5 * args.think:.2f}-{1.5 * args.think:.2f} s, random phase"
                if model == "dashboard"
                else "closed loop: zero think time (a throughput test)"
            )
            print(f"\n{desc}")
            print(
                f"{'endpoint':28s} {'n':>6s} {'err':>4s} {'req/s':>7s} {'vers':>5s} {'p50 ms':>7s} "
                f"{'p95 ms':>7s} {'p99 ms':>7s} {'max ms':>7s} {'p99/hz':>7s} {'p99/50ms':>8s} "
                f"{'api us':>6s} {'gen us':>6s}"
            )
            base_p99 = _pct(per["/healthz"]["latencies"], 0.99)
            for name, r in per.items():
                lat = r["latencies"]
                p50, p95, p99 = (_pct(lat, q) * 1e3 for q in (0.5, 0.95, 0.99))
                print(
                    f"{name:28s} {len(lat):6d} {r['errors']:4d} {len(lat) / r['elapsed']:7.0f} "
                    f"{r['versions']:5d} {p50:7.1f} {p95:7.1f} {p99:7.1f} {max(lat) * 1e3:7.1f} "
                    f"{p99 / (base_p99 * 1e3):7.2f} {p99 / BAR_MS:8.2f} {r['api_us']:6.0f} {r['gen_us']:6.0f}"
                )
            worst = max(_pct(per[n]["latencies"], 0.99) * 1e3 for n in per if n != "/healthz")
            verdict = "meets" if worst <= BAR_MS else "misses"
            print(f"-> {model}: worst endpoint p99 {worst:.1f} ms {verdict} the {BAR_MS:.0f} ms bar")
        c.close()
        summary = {
            m: {n: round(_pct(r["latencies"], 0.99) * 1e3, 2) for n, r in per.items()}
            for m, per in results.items()
        }
        print("\np99 ms " + json.dumps(summary))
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
