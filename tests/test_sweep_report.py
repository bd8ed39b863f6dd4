"""`mhit sweep` and `mhit report` on real tiny trainings: layout, shared SRB checkpoints, resume, figures, summary.

Frugal: trot, 8 envs, 0.4 s rollouts, 2-3 iterations, one torch thread per run (about a minute in total).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "--envs",
    "8",
    "--set",
    "rollout_s=0.4",
    "--set",
    "eval_episodes=8",
    "--threads",
    "1",
    "--no-progress",
]


def mhit(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    env = {**os.environ, "MHIT_TORCH_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-m", "jobs.cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


def metrics(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def _unimplemented() -> list[str]:
    from mhit_core.training.methods import METHOD_SPECS

    return [m for m in ("it", "vanilla") if not METHOD_SPECS[m].implemented][:1]


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "trot"
    extra = _unimplemented()  # a method the trainer refuses: recorded, the others go on
    methods = ",".join(["srb", "dt", *extra])
    p = mhit("sweep", "--motion", "trot", "--methods", methods, "--seeds", "2", "--out", str(out),
             "--iterations", "2", *TINY)  # fmt: skip
    return out, p, extra


def test_sweep_layout_and_shared_srb(sweep):
    out, p, extra = sweep
    assert p.returncode == (1 if extra else 0), p.stderr[-2000:]
    plan = json.loads((out / "sweep.json").read_text())
    states = {r["path"]: r for r in plan["runs"]}
    for s in (0, 1):
        assert states[f"srb/seed_{s}"]["state"] == "succeeded"
        assert states[f"dt/seed_{s}"]["state"] == "succeeded"
        for m in ("srb", "dt"):
            run = out / m / f"seed_{s}"
            assert [x["iteration"] for x in metrics(run)] == [0, 1]
            assert json.loads((run / "status.json").read_text())["state"] == "succeeded"
            assert (run / "eval.json").is_file()
        cfg = json.loads((out / "dt" / f"seed_{s}" / "config.json").read_text())
        # DT fine-tunes the SRB pretraining of its own seed, not a second SRB run
        assert (
            Path(cfg["init_checkpoint"]) == out.resolve() / "srb" / f"seed_{s}" / "checkpoints" / "latest.pt"
        )
        assert cfg["seed"] == s and cfg["method"] == "dt"
    for m in extra:
        from mhit_core.training.methods import MethodNotImplemented, get_method

        with pytest.raises(MethodNotImplemented) as exc:
            get_method(m)
        for s in (0, 1):
            r = states[f"{m}/seed_{s}"]
            assert r["state"] == "failed" and r["message"] == str(exc.value)


def test_report_figures_and_summary_match_runs(sweep):
    out, _, extra = sweep
    p = mhit("report", str(out), "--json")
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout)
    assert summary == json.loads((out / "report" / "summary.json").read_text())
    for name in ("converged_iteration.png", "normalized_return.png", "learning_curves.png"):
        data = (out / "report" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name
    assert list(summary["methods"]) == ["srb", "dt", *extra]
    # recompute from metrics.jsonl independently: with 2 stored returns the final window is the whole run
    finals = {}
    for m in ("srb", "dt"):
        rows = summary["methods"][m]["runs"]
        assert [r["seed"] for r in rows] == [0, 1]
        for r in rows:
            ret = [
                x["metrics"]["return"]
                for x in metrics(out / m / f"seed_{r['seed']}")
                if "return" in x["metrics"]
            ]
            fin = float(np.mean(ret))
            assert r["final_return"] == pytest.approx(fin)
            thr = fin - 0.01 * abs(fin)
            assert r["converged_iteration"] == next(i for i, v in enumerate(ret) if v >= thr)
            ev = json.loads((out / m / f"seed_{r['seed']}" / "eval.json").read_text())
            assert r["success_rate"] == ev["success_rate"]
        finals[m] = [r["final_return"] for r in rows]
    best = max(np.mean(v) for v in finals.values())
    for m, v in finals.items():
        s = summary["methods"][m]
        assert [r["normalized_return"] for r in s["runs"]] == pytest.approx([x / best for x in v])
        assert s["normalized_return"]["max_min"] == pytest.approx((max(v) - min(v)) / best)
        assert s["best_seed"] in (0, 1) and "success_rate" in s["best_seed_metrics"]
        c = s["curve"]
        assert c["iterations"] == [0, 1] and all(
            lo <= mu <= hi for lo, mu, hi in zip(c["min"], c["mean"], c["max"], strict=True)
        )
    for m in extra:
        assert summary["methods"][m]["normalized_return"]["mean"] is None
        assert {e["method"] for e in summary["errors"]} == {m}


def test_rerun_skips_finished_and_extends(sweep):
    out, _, _ = sweep
    srb_before = (out / "srb" / "seed_0" / "metrics.jsonl").read_text()
    dt_before = metrics(out / "dt" / "seed_0")
    p = mhit("sweep", "--motion", "trot", "--methods", "srb,dt", "--seeds", "1", "--out", str(out),
             "--iterations", "3", "--srb-iterations", "2", *TINY)  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    assert (out / "srb" / "seed_0" / "metrics.jsonl").read_text() == srb_before  # finished: not re-run
    dt_after = metrics(out / "dt" / "seed_0")
    assert [x["iteration"] for x in dt_after] == [0, 1, 2]
    assert dt_after[:2] == dt_before  # resumed, not restarted
    # a changed setup is refused, one line, exit 2
    p = mhit(
        "sweep", "--motion", "trot", "--methods", "srb", "--seeds", "1", "--out", str(out), "--envs", "4"
    )
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "envs" in p.stderr


def test_parallel_sweep_overlaps_runs_and_keeps_the_srb_dependency(tmp_path):
    """`--parallel 2`: the two seeds' SRB pretrainings train at once; each DT run starts after its own seed's."""
    out = tmp_path / "par"
    p = mhit("sweep", "--motion", "trot", "--methods", "srb,dt", "--seeds", "2", "--out", str(out),
             "--iterations", "2", "--parallel", "2", *TINY)  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    runs = {r["path"]: r for r in json.loads((out / "sweep.json").read_text())["runs"]}
    assert all(r["state"] == "succeeded" for r in runs.values())
    a, b = runs["srb/seed_0"], runs["srb/seed_1"]
    assert a["started"] < b["ended"] and b["started"] < a["ended"]  # they overlapped
    for s in (0, 1):
        run = runs[f"dt/seed_{s}"]
        assert run["started"] >= runs[f"srb/seed_{s}"]["ended"]
        cmd = (out / "logs" / f"dt_seed_{s}.log").read_text().splitlines()[0]
        # the cores shared by the runs that could run beside it: dt/seed_0 has dt/seed_1 still to come; dt/seed_1,
        # the last, shares them only with what was still running when it started
        running = sum(x["started"] < run["started"] < x["ended"] for x in runs.values())
        beside = 2 if s == 0 else min(2, 1 + running)
        share = max(1, (os.cpu_count() or 1) // beside)
        assert f"--threads {share} " in cmd and f"srb/seed_{s}/checkpoints/latest.pt" in cmd


def test_interrupted_runs_resume_before_new_ones_start(tmp_path):
    """After a stop, the runs that were in flight (a checkpoint to resume from) go first, then the plan's order."""
    from argparse import Namespace

    from jobs.commands.sweep import _Sweep, build_plan

    args = Namespace(motion="backflip", methods="mhit,dt,it", seeds="2", iterations=10, srb_iterations=5,
                     envs=None, overrides=[], threads=None, parallel=2)  # fmt: skip
    plan = build_plan(args)
    for path in ("mhit/seed_1", "dt/seed_0"):
        (tmp_path / path / "checkpoints").mkdir(parents=True)
        (tmp_path / path / "checkpoints" / "latest.pt").write_bytes(b"")
    order = [r["path"] for r in _Sweep(tmp_path, plan, None, progress=False, parallel=2).order(plan["runs"])]
    assert order == ["dt/seed_0", "mhit/seed_1", "srb/seed_0", "mhit/seed_0", "it/seed_0", "srb/seed_1",
                     "dt/seed_1", "it/seed_1"]  # fmt: skip


def test_parallel_threads_share_the_cores_among_the_runs_left(tmp_path):
    """With --parallel 2 on 4 cores a run gets 2 threads while another can run beside it, and all 4 when it is
    the last unfinished run (finished ones do not count); --threads, or --parallel 1, is left as given."""
    from argparse import Namespace

    from jobs.commands.sweep import _Sweep, build_plan

    args = Namespace(motion="backflip", methods="mhit,dt,it", seeds="2", iterations=10, srb_iterations=5,
                     envs=None, overrides=[], threads=None, parallel=2)  # fmt: skip
    plan = build_plan(args)
    *done, last = plan["runs"]
    for r in done:
        d = tmp_path / r["path"]
        (d / "checkpoints").mkdir(parents=True)
        (d / "checkpoints" / "latest.pt").write_bytes(b"")
        (d / "config.json").write_text("{}")
        (d / "status.json").write_text(json.dumps({"state": "succeeded", "iteration": r["iterations"]}))
    sweep = _Sweep(tmp_path, plan, None, progress=False, parallel=2, cores=4)
    assert sweep.threads_for([]) == 4  # the last run alone
    assert sweep.threads_for(list(done)) == 4  # finished runs never run beside it
    assert sweep.threads_for([last]) == 2  # one more to come
    (tmp_path / done[-1]["path"] / "status.json").write_text(
        json.dumps({"state": "cancelled", "iteration": 3})
    )
    assert sweep.threads_for(list(done)) == 2  # an interrupted run will resume beside it
    assert _Sweep(tmp_path, plan, 3, progress=False, parallel=2, cores=4).threads_for([]) == 3
    assert _Sweep(tmp_path, plan, None, progress=False, parallel=1, cores=4).threads_for([last]) is None


def test_sigterm_then_resume(tmp_path):
    out = tmp_path / "sw"
    cmd = [sys.executable, "-m", "jobs.cli", "sweep", "--motion", "trot", "--methods", "srb", "--seeds", "1",
           "--out", str(out), "--iterations", "10", *TINY]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    status = out / "srb" / "seed_0" / "status.json"
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline:
            try:
                if json.loads(status.read_text()).get("iteration", 0) >= 1:
                    break
            except (OSError, ValueError):
                pass
            assert proc.poll() is None, proc.stderr.read()
            time.sleep(0.1)
        second = mhit("sweep", *cmd[4:])  # the same sweep twice at once would train the runs twice
        assert second.returncode == 2 and "another mhit sweep is running" in second.stderr
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code == 143
    plan = json.loads((out / "sweep.json").read_text())
    assert plan["runs"][0]["state"] == "cancelled"
    first = metrics(out / "srb" / "seed_0")
    assert 1 <= len(first) < 10
    p = mhit("sweep", *cmd[4:])
    assert p.returncode == 0, p.stderr[-2000:]
    after = metrics(out / "srb" / "seed_0")
    assert [x["iteration"] for x in after] == list(range(10))
    assert after[: len(first)] == first  # the iterations done before SIGTERM were kept, not repeated
    assert json.loads((out / "sweep.json").read_text())["runs"][0]["state"] == "succeeded"


def test_report_trot_tracking_on_the_full_body(sweep, tmp_path):
    out, _, _ = sweep
    p = mhit("report", str(out), "--out", str(tmp_path), "--json", "--tracking", "--tracking-duration", "1",
             "--tracking-transient", "0", "--tracking-envs", "4")  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    tr = json.loads(p.stdout)["tracking"]
    assert set(tr) == {"srb", "dt"}  # srb: the SRB policy run directly in the full body; dt: its best seed
    for r in tr.values():
        assert r["backend"] == "fullbody" and r["lam"] == 1.0
        assert r["command"] == {"vx": 1.0, "vy": 0.0, "yaw_rate": 0.3} and r["steps"] == 50
        assert 0 < r["samples"] <= r["steps"] * r["envs"] and 0 <= r["falls"] <= 4
        # an RMSE is never below the bias of the mean; the barely trained policies do not walk at 1 m/s
        assert r["velocity_rmse"] >= abs(r["mean_velocity"] - 1.0) - 1e-9
        assert r["yaw_rate_rmse"] >= abs(r["mean_yaw_rate"] - 0.3) - 1e-9
        assert r["velocity_rmse"] > 0.5
    assert (tmp_path / "tracking.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize(
    "args, word",
    [
        (["--methods", "mhit,nope"], "nope"),
        (["--seeds", "0"], "--seeds"),
        (["--seeds", "a,b"], "--seeds"),
        (["--seeds", "3-1"], "--seeds"),
        (["--set", "ppo.bogus=1"], "ppo.bogus"),
        (["--set", "seed=3"], "seed"),
        (["--iterations", "-1"], "--iterations"),
        (["--parallel", "0"], "--parallel"),
    ],
)
def test_sweep_bad_input_is_one_line_exit_2(tmp_path, args, word):
    p = mhit("sweep", "--motion", "trot", "--out", str(tmp_path / "x"), *args)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and word in p.stderr, p.stderr
    assert not (tmp_path / "x").exists()  # nothing half-written


def test_report_bad_input(tmp_path):
    p = mhit("report", str(tmp_path / "none"))
    assert p.returncode == 2 and "no such directory" in p.stderr
    p = mhit("report", str(tmp_path))
    assert p.returncode == 2 and "no runs" in p.stderr
