"""The local executor's job processes: their own session and a lower CPU priority (jobs/executors/local.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from jobs.executors import LocalExecutor
from jobs.executors.local import JobPriority

PROBE = (
    "import json, os; print(json.dumps({'nice': os.getpriority(os.PRIO_PROCESS, 0), "
    "'sched': os.sched_getscheduler(0), 'pgid': os.getpgid(0), 'pid': os.getpid()}))"
)
ROOT = Path(__file__).resolve().parent.parent
linux_only = pytest.mark.skipif(not hasattr(os, "SCHED_BATCH"), reason="SCHED_BATCH is Linux's")


def _probe(executor: LocalExecutor, tmp_path) -> dict:
    log = tmp_path / "probe.log"
    ex = executor.launch([sys.executable, "-c", PROBE], cwd=tmp_path, env=dict(os.environ), log_path=log)
    assert ex.wait(60) == 0
    return json.loads(log.read_text().strip().splitlines()[-1])


@linux_only
def test_jobs_run_niced_under_sched_batch_in_their_own_group(tmp_path, monkeypatch):
    monkeypatch.delenv("MHIT_JOB_NICE", raising=False)
    monkeypatch.delenv("MHIT_JOB_SCHED", raising=False)
    parent = os.getpriority(os.PRIO_PROCESS, 0)
    got = _probe(LocalExecutor(), tmp_path)
    assert got["nice"] == max(parent, 10) and got["sched"] == os.SCHED_BATCH
    assert got["pgid"] == got["pid"]  # leads its own process group (SIGTERM reaches the whole job)
    assert os.getpriority(os.PRIO_PROCESS, 0) == parent  # only the child changed


@linux_only
def test_priority_is_configurable_and_never_raised(tmp_path, monkeypatch):
    monkeypatch.setenv("MHIT_JOB_NICE", "15")
    monkeypatch.setenv("MHIT_JOB_SCHED", "other")
    got = _probe(LocalExecutor(), tmp_path)
    assert got["nice"] == max(os.getpriority(os.PRIO_PROCESS, 0), 15) and got["sched"] == os.SCHED_OTHER
    assert _probe(LocalExecutor(JobPriority(nice=0, sched="other")), tmp_path)["nice"] == os.getpriority(
        os.PRIO_PROCESS, 0
    )


@pytest.mark.parametrize(
    ("name", "value"), [("MHIT_JOB_NICE", "20"), ("MHIT_JOB_NICE", "low"), ("MHIT_JOB_SCHED", "fifo")]
)
def test_bad_priority_setting_is_one_line_exit_2(name, value, tmp_path):
    env = dict(os.environ, **{name: value})
    r = subprocess.run(
        [sys.executable, "-m", "jobs.cli", "worker", "--api", "http://127.0.0.1:9", "--work", str(tmp_path)],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2, r.stderr
    assert name in r.stderr and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
