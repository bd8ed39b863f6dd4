"""The local executor: each job in its own OS process and process group on this machine.

A new session (`setsid`) makes the trainer the leader of its own process group, so SIGTERM reaches it and
anything it started, and never the worker. `PR_SET_PDEATHSIG` kills the trainer if the worker itself dies
(SIGKILL, OOM): an orphan must not keep training while the API requeues the job elsewhere.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import socket
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from jobs.executors.base import Execution, Executor

_PR_SET_PDEATHSIG = 1


def _child_setup() -> None:  # runs in the child between fork and exec
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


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

    def launch(
        self, argv: Sequence[str], *, cwd: Path, env: Mapping[str, str], log_path: Path
    ) -> LocalExecution:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        log = open(log_path, "ab")  # noqa: SIM115 - closed by LocalExecution.poll
        proc = subprocess.Popen(
            list(argv),
            cwd=cwd,
            env=dict(env),
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=_child_setup,
        )
        return LocalExecution(proc, log)


class LocalRunnerExecutor(LocalExecutor):
    """Each job's runner in a process of its own too (`mhit worker --job ID`), which then starts the trainer.

    The shape of a remote executor (Ray Jobs, Slurm) on this machine: the dispatching worker only watches the
    runner; the runner speaks to the API itself. Also isolates jobs from each other's worker thread.
    """

    name = "local-runner"
    runs_job_runner = True
