"""The local executor: each job in its own OS process and process group on this machine.

A new session (`setsid`) makes the trainer the leader of its own process group, so SIGTERM reaches it and
anything it started, and never the worker. `PR_SET_PDEATHSIG` kills the trainer if the worker itself dies
(SIGKILL, OOM): an orphan must not keep training while the API requeues the job elsewhere.

Jobs run at a lower CPU priority (`JobPriority`: nice 10 and SCHED_BATCH by default), set in the child
before `exec` so every thread torch starts inherits it. Training soaks up every core it is given; at equal
priority the API, the worker's heartbeats and a user's shell would queue behind it on a small machine. At
nice 10 a trainer gets about a tenth of the CPU a nice-0 process wants while they contend, and all of it
otherwise, so training loses nothing on an idle machine.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import os
import signal
import socket
import subprocess
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from jobs.executors.base import Execution, Executor, JobLabel, job_env

_PR_SET_PDEATHSIG = 1


@dataclass(frozen=True)
class JobPriority:
    """CPU priority of a job's processes. Environment: `MHIT_JOB_NICE` (0-19), `MHIT_JOB_SCHED` (batch|other).

    `nice`: the niceness a job runs at (at least; a worker that is itself niced passes its own on).
    `sched`: "batch" is Linux's SCHED_BATCH, for CPU-bound work that never needs to preempt an interactive
    process on wake-up; "other" is the default time-sharing policy.
    """

    nice: int = 10
    sched: Literal["batch", "other"] = "batch"

    def __post_init__(self) -> None:
        if not 0 <= self.nice <= 19:
            raise ValueError(f"MHIT_JOB_NICE must be in 0..19, got {self.nice}")
        if self.sched not in ("batch", "other"):
            raise ValueError(f"MHIT_JOB_SCHED must be batch or other, got {self.sched!r}")

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None) -> JobPriority:
        env = os.environ if env is None else env
        nice = env.get("MHIT_JOB_NICE", "").strip()
        try:
            value = int(nice) if nice else cls.nice
        except ValueError:
            raise ValueError(f"MHIT_JOB_NICE must be an integer in 0..19, got {nice!r}") from None
        return cls(nice=value, sched=env.get("MHIT_JOB_SCHED", "").strip() or cls.sched)  # type: ignore[arg-type]

    def apply(self) -> None:
        """Lower the calling process's priority (never raise it). Runs between fork and exec."""
        with contextlib.suppress(OSError):
            current = os.getpriority(os.PRIO_PROCESS, 0)
            if self.nice > current:
                os.setpriority(os.PRIO_PROCESS, 0, self.nice)
        if self.sched == "batch" and hasattr(os, "SCHED_BATCH"):
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))


def _child_setup(priority: JobPriority) -> None:  # runs in the child between fork and exec
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    priority.apply()


class LocalExecution(Execution):
    def __init__(self, proc: subprocess.Popen, log_file) -> None:
        self.proc = proc
        self._log = log_file
        self.ref = f"pid:{proc.pid}@{socket.gethostname()}"

    def poll(self) -> int | None:
        rc = self.proc.poll()
        if rc is not None:
            if not self._log.closed:
                self._log.close()
            return 128 - rc if rc < 0 else rc  # -15 (killed by SIGTERM) -> 143, the shell's convention
        return None

    def _signal(self, sig: int) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, sig)  # pgid == pid: the child leads its own session

    def terminate(self) -> None:
        self._signal(signal.SIGTERM)

    def kill(self) -> None:
        self._signal(signal.SIGKILL)


class LocalExecutor(Executor):
    name = "local"
    runs_job_runner = False

    def __init__(self, priority: JobPriority | None = None) -> None:
        self.priority = priority or JobPriority.from_env()

    def launch(
        self,
        argv: Sequence[str],
        *,
        cwd: Path,
        env: Mapping[str, str],
        log_path: Path,
        secrets: Mapping[str, str] | None = None,
        job: JobLabel | None = None,
    ) -> LocalExecution:
        # The process's own environment is readable only by its user (/proc/PID/environ), unlike its argv.
        full_env = job_env(env, secrets)
        log_path.parent.mkdir(parents=True, exist_ok=True)
        log = open(log_path, "ab")  # noqa: SIM115 - closed by LocalExecution.poll
        proc = subprocess.Popen(
            list(argv),
            cwd=cwd,
            env=full_env,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=functools.partial(_child_setup, self.priority),
        )
        return LocalExecution(proc, log)


class LocalRunnerExecutor(LocalExecutor):
    """Each job's runner in a process of its own too (`mhit worker --job ID`), which then starts the trainer.

    The shape of a remote executor (Ray Jobs, Slurm) on this machine: the dispatching worker only watches the
    runner; the runner speaks to the API itself. Also isolates jobs from each other's worker thread.
    """

    name = "local-runner"
    runs_job_runner = True
