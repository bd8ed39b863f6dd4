"""The Executor interface: where a job's process runs, and how the worker stops it.

The worker (jobs/worker.py) owns the protocol with the API (claim, heartbeats, metrics, artifacts, finish);
an executor only starts a command and signals it. Two kinds fit this interface:

- `runs_job_runner = False` (the local executor): the command is the trainer itself (`mhit train ...`) on
  this machine; the worker tails its run directory and talks to the API on its behalf.
- `runs_job_runner = True` (Ray Jobs, Slurm): the command is `mhit worker --job ID --lease-token T --api URL`,
  the same job runner started on the remote node, which then runs the trainer there with the local executor
  and talks to the API itself. The dispatching worker only watches the execution to free its slot and, on
  cancel, stops it (the remote runner also sees the cancel flag in its own heartbeats). docs/service.md shows
  how a Ray or Slurm executor implements these four methods.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from pathlib import Path


class Execution(ABC):
    """A started command. `ref` is what the job record shows as its executor reference (pid, job id)."""

    ref: str

    @abstractmethod
    def poll(self) -> int | None:
        """The exit code once finished (143 after a polite stop), else None."""

    @abstractmethod
    def terminate(self) -> None:
        """Ask the command to stop: SIGTERM to its process group (the trainer checkpoints and exits 143)."""

    @abstractmethod
    def kill(self) -> None:
        """Stop it now (SIGKILL to the process group) once the grace period is over."""

    def wait(self, timeout: float | None = None) -> int | None:
        """Block until it finishes or `timeout` passes; return the exit code or None."""
        import time

        deadline = None if timeout is None else time.monotonic() + timeout
        while (rc := self.poll()) is None:
            if deadline is not None and time.monotonic() >= deadline:
                return None
            time.sleep(0.1)
        return rc


class Executor(ABC):
    name: str = "abstract"
    runs_job_runner: bool = False

    @abstractmethod
    def launch(self, argv: Sequence[str], *, cwd: Path, env: Mapping[str, str], log_path: Path) -> Execution:
        """Start `argv` with `env` (which carries the thread count), stdout and stderr into `log_path`."""
