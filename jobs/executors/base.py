"""The Executor interface: where a job's process runs, and how the worker stops it.

The worker (jobs/worker.py) owns the protocol with the API (claim, heartbeats, metrics, artifacts, finish);
an executor only starts a command and signals it. Two kinds fit this interface:

- `runs_job_runner = False` (the local executor): the command is the trainer itself (`mhit train ...`) on
  this machine; the worker tails its run directory and talks to the API on its behalf.
- `runs_job_runner = True` (`local-runner`, Ray Jobs): the command is `mhit worker --job ID --api URL`, the
  same job runner started where the executor runs it, which then runs the trainer there with the local
  executor and talks to the API itself. The dispatching worker only watches the execution to free its slot
  and, on cancel, stops it (the runner also sees the cancel flag in its own heartbeats).

What a backend offers is said here, by attributes and methods every executor has, never found out by probing:
`remote` (the command runs on another machine), `Execution.pending()` (queued by the engine, not started),
`Executor.running()` (executions that outlive a worker and can be taken back after its restart).

Secrets (the claim's lease token, the API's bearer token) reach the command through `launch(secrets=...)`:
as environment variables of the process, never on its command line nor in anything an engine shows about
its jobs. A remote executor that cannot set them privately writes them to a file only the job can read and
names it in `MHIT_SECRETS_FILE` (a path, not a secret); the runner reads and deletes it (`read_secrets`).
"""

from __future__ import annotations

import contextlib
import json
import os
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

SECRETS_FILE_ENV = "MHIT_SECRETS_FILE"
EXECUTOR_REF_ENV = "MHIT_EXECUTOR_REF"  # a remote execution's reference, so the runner's heartbeats report it
#: The file an engine writes the execution's output to on its node (Slurm's --output), when the worker may
#: not see it: the runner uploads it with the run's files as `logs/attemptN.job-output.log`.
JOB_OUTPUT_ENV = "MHIT_JOB_OUTPUT"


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

    def pending(self) -> bool:
        """Whether the engine holds the command in its queue, not started yet (waiting for resources).

        While it is, nothing of the job runs that could post heartbeats, so the dispatching worker keeps the
        lease alive itself. A local process starts at once: never pending.
        """
        return False

    def wait(self, timeout: float | None = None) -> int | None:
        """Block until it finishes or `timeout` passes; return the exit code or None."""
        import time

        deadline = None if timeout is None else time.monotonic() + timeout
        while (rc := self.poll()) is None:
            if deadline is not None and time.monotonic() >= deadline:
                return None
            time.sleep(0.1)
        return rc


@dataclass(frozen=True)
class JobLabel:
    """Which attempt of which job a launch is, for engines that list and size their jobs (never a secret).

    `threads`: the job's CPU share (Ray's `entrypoint_num_cpus`); `grace_s`: how long a polite stop may take
    before the engine kills it (the trainer finishes its iteration and checkpoints, the runner uploads).
    """

    job_id: int
    attempt: int
    threads: int
    grace_s: float

    @property
    def name(self) -> str:
        """The attempt's name on an engine (Slurm's job name, the start of Ray's submission id): what a person
        reading the engine's job list sees, and what a restarted worker tells jobs and attempts apart by."""
        return f"mhit-job{self.job_id}-a{self.attempt}"


class Executor(ABC):
    name: str = "abstract"
    runs_job_runner: bool = False
    #: The command runs on another machine: no path of this one means anything there, and the program is the
    #: `mhit` on the node's PATH (the project's environment there), not this interpreter.
    remote: bool = False
    #: Its executions go on when the worker that started them stops or dies (a Ray job does; a local process
    #: dies with its worker): a stopping worker leaves them running and `running()` lists them for the next.
    outlives_worker: bool = False
    #: Seconds between two looks at a running execution (a remote one costs a request to its engine).
    poll_s: float = 0.5

    @abstractmethod
    def launch(
        self,
        argv: Sequence[str],
        *,
        cwd: Path,
        env: Mapping[str, str],
        log_path: Path,
        secrets: Mapping[str, str] | None = None,
        job: JobLabel | None = None,
    ) -> Execution:
        """Start `argv` with `env` (variables set on top of the environment where it runs; it carries the
        thread count) and `secrets` (environment variables no one else may see), stdout and stderr into
        `log_path` (a remote executor copies the engine's log there once the command ended)."""

    def running(self) -> list[tuple[int, Execution]]:
        """(job id, execution) of every job this executor started for this service that is still alive.

        Local processes die with their worker (`PR_SET_PDEATHSIG`), so a restarted local worker has none. A
        Ray job outlives the worker that submitted it: the next worker matches these to their job records by
        `Execution.ref` (`POST /api/worker/executions`) and watches them again.
        """
        return []

    def runner_label(self, job: JobLabel | None) -> JobLabel:
        """`launch`'s label, which an executor that runs job runners on an engine cannot do without: the
        engine's job is named, sized and given its stop grace from it."""
        if job is None:
            raise ValueError(
                f"the {self.name.capitalize()} executor runs job runners only: launch needs the job's label"
            )
        return job


def job_env(env: Mapping[str, str], secrets: Mapping[str, str] | None = None) -> dict[str, str]:
    """The whole environment of a job's process where this process's environment is passed on to it (a local
    process; a Slurm job, to which sbatch hands its own): this process's variables, `env` over them and the
    secrets over both, in the environment only its owner can read, never on a command line."""
    return {**os.environ, **env, **(secrets or {})}


def read_secrets(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """The secrets a remote executor left in `MHIT_SECRETS_FILE` (JSON, name -> value); the file is deleted
    at once, so the credential lies on the node's disk only until the runner has started."""
    env = os.environ if env is None else env
    path = env.get(SECRETS_FILE_ENV, "").strip()
    if not path:
        return {}
    file = Path(path)
    try:
        data = json.loads(file.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{SECRETS_FILE_ENV}: cannot read the job's credentials ({exc})") from None
    finally:
        with contextlib.suppress(OSError):
            file.unlink()
    if not isinstance(data, dict) or not all(isinstance(v, str) for v in data.values()):
        raise ValueError(f"{SECRETS_FILE_ENV}: not a JSON object of strings")
    return {str(k): v for k, v in data.items()}
