"""The Ray executor: each claimed job becomes one Ray job whose entrypoint is the job runner.

`mhit worker --executor ray --ray-address http://HEAD:8265 --api URL` claims jobs as any worker does and
submits each through Ray Jobs (`ray.job_submission.JobSubmissionClient`, the dashboard's HTTP API) with
the entrypoint `mhit worker --api URL --job ID --threads T`: the node runs the trainer under the local
executor and posts heartbeats, metrics and artifacts to the API itself, so its run folder is scratch.

- **Resources**: `entrypoint_num_cpus` = the job's thread share, plus `--ray-resources` (custom resources a
  node must offer, e.g. to keep training off the head).
- **Credentials**: Ray shows a job's entrypoint, metadata and `runtime_env` (its `env_vars` included) to
  anyone who can read the dashboard or `ray job list`, and keeps them in the GCS. So the lease token and the
  API's token never go there: they are written, mode 0600, to `credentials.json` in a folder uploaded as
  the job's `working_dir`. Ray stores the package content-addressed in the GCS (its name is a hash; the
  dashboard serves no package content), unpacks it on the node with the file's mode, and the runner reads
  and deletes the file at start (`base.read_secrets`). Who can read it: the cluster's own code (Ray drivers
  and the node's root), which can read any job's memory anyway; not a dashboard viewer.
- **Reference**: the submission id `mhit-job<ID>-a<ATTEMPT>-<random>`; the job record's `executor_ref` is
  `ray:<submission id>` (the runner reports it, from `MHIT_EXECUTOR_REF`). After a worker (or `mhit serve`)
  restart, `running()` lists this service's live Ray jobs (metadata `mhit_api`) for the worker to match to
  their records by that reference.
- **Stop**: `terminate` is Ray's stop: SIGTERM to the runner and the trainer, which checkpoints; Ray
  SIGKILLs after `RAY_JOB_STOP_WAIT_TIME_S`, which the launch sets to the job's grace period plus the
  time the runner needs to upload.
- **Logs**: once the Ray job ended its log (`ray job logs`) is copied to the worker's `log_path`; the runner
  uploads its own log (the same lines) and the trainer's as the run's log artifacts.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import secrets as _random
import shlex
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from jobs.executors.base import EXECUTOR_REF_ENV, SECRETS_FILE_ENV, Execution, Executor, JobLabel

log = logging.getLogger("mhit.executor.ray")

CREDENTIALS = "credentials.json"
UPLOAD_MARGIN_S = 60  # beyond the cancel grace: the runner uploads the run's files before it exits
EXIT_STOPPED = 143  # Ray stopped it (SIGTERM first): the shell's code for a polite stop


def ray_available() -> str | None:
    """None when Ray's job client can be imported; else why not (`pip install -e '.[ray]'`)."""
    try:
        import ray.job_submission  # noqa: F401
    except ImportError as exc:
        return f"ray is not installed ({exc}); pip install -e '.[ray]'"
    return None


def parse_resources(text: str | None) -> dict[str, float]:
    """`--ray-resources '{"trainer": 1}'`: a JSON object of resource name -> amount (ValueError otherwise)."""
    if not text or not text.strip():
        return {}
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise ValueError(f"--ray-resources must be a JSON object, got {text!r} ({exc})") from None
    if not isinstance(data, dict) or not all(
        isinstance(k, str) and isinstance(v, int | float) and not isinstance(v, bool) and v > 0
        for k, v in data.items()
    ):
        raise ValueError(f"--ray-resources must map names to positive numbers, got {text!r}")
    return {k: float(v) for k, v in data.items()}


@dataclass(frozen=True)
class RaySettings:
    """`address`: the Ray dashboard (`http://HEAD:8265`). `api_url`: the API as the nodes reach it (also
    what marks this service's Ray jobs). `resources`: custom resources each job asks for."""

    address: str
    api_url: str
    resources: dict[str, float] = field(default_factory=dict)


def _status(info: Any) -> str:
    """A JobDetails' status as its name (PENDING, RUNNING, STOPPED, SUCCEEDED, FAILED)."""
    from ray.job_submission import JobStatus

    return JobStatus(info.status).value


class RayExecution(Execution):
    """One Ray job, looked at through the dashboard. An unreachable dashboard is "still running": the job
    runner reports to the API on its own, and the lease tells whether it lives."""

    def __init__(
        self, executor: RayExecutor, submission_id: str, log_path: Path | None, status: str = "PENDING"
    ) -> None:
        self.executor = executor
        self.submission_id = submission_id
        self.ref = f"ray:{submission_id}"
        self.log_path = log_path
        self._status = status  # Ray's last word: PENDING until it says otherwise
        self._rc: int | None = None

    def _info(self) -> Any | None:
        try:
            return self.executor.client().get_job_info(self.submission_id)
        except Exception as exc:  # noqa: BLE001 - the dashboard away or restarting: look again later
            log.warning("ray job %s: status unknown (%s)", self.submission_id, exc)
            return None

    def poll(self) -> int | None:
        if self._rc is not None:
            return self._rc
        info = self._info()
        if info is None:
            return None
        status = _status(info)
        self._status = status
        if status in ("PENDING", "RUNNING"):
            return None
        if status == "SUCCEEDED":
            rc = 0
        elif status == "STOPPED":
            rc = EXIT_STOPPED
        else:  # FAILED: the entrypoint's code, or 1 when the job never ran or its node died
            rc = info.driver_exit_code if info.driver_exit_code not in (None, 0) else 1
            log.warning("ray job %s failed: %s", self.submission_id, info.message)
        self._copy_logs()
        self._rc = rc
        return rc

    def pending(self) -> bool:
        return self._status == "PENDING"

    def _copy_logs(self) -> None:
        if self.log_path is None:
            return
        try:
            text = self.executor.client().get_job_logs(self.submission_id)
        except Exception as exc:  # noqa: BLE001 - a dead node's logs may be gone with it
            text = f"(the Ray job's log could not be read: {exc})\n"
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "a") as fh:
            fh.write(text)

    def terminate(self) -> None:
        try:
            self.executor.client().stop_job(self.submission_id)
        except Exception as exc:  # noqa: BLE001 - already finished or the dashboard away
            log.warning("ray job %s: stop failed (%s)", self.submission_id, exc)

    def kill(self) -> None:
        """Ray's stop already ends in SIGKILL after its wait; asking again is all there is."""
        self.terminate()


class RayExecutor(Executor):
    name = "ray"
    runs_job_runner = True
    remote = True
    outlives_worker = True
    poll_s = 1.0

    def __init__(self, settings: RaySettings) -> None:
        self.settings = settings
        self._client: Any | None = None

    def client(self) -> Any:
        """The job client, made on first use (it asks the dashboard for its version): a worker may start
        before the cluster does."""
        if self._client is None:
            from ray.job_submission import JobSubmissionClient

            self._client = JobSubmissionClient(self.settings.address)
        return self._client

    def launch(
        self,
        argv: Sequence[str],
        *,
        cwd: Path,
        env: Mapping[str, str],
        log_path: Path,
        secrets: Mapping[str, str] | None = None,
        job: JobLabel | None = None,
    ) -> RayExecution:
        job = self.runner_label(job)
        submission_id = f"{job.name}-{_random.token_hex(4)}"
        ref = f"ray:{submission_id}"
        env_vars = {
            **env,
            EXECUTOR_REF_ENV: ref,
            "RAY_JOB_STOP_WAIT_TIME_S": str(int(job.grace_s) + UPLOAD_MARGIN_S),
        }
        package = Path(tempfile.mkdtemp(prefix="mhit-ray-"))  # 0700
        try:
            runtime_env: dict[str, Any] = {"env_vars": env_vars}
            if secrets:
                fd = os.open(package / CREDENTIALS, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
                with os.fdopen(fd, "w") as fh:
                    json.dump(dict(secrets), fh)
                env_vars[SECRETS_FILE_ENV] = CREDENTIALS  # relative: the working_dir is the job's cwd
                runtime_env["working_dir"] = str(package)
            self.client().submit_job(
                entrypoint=shlex.join(argv),
                submission_id=submission_id,
                runtime_env=runtime_env,
                entrypoint_num_cpus=job.threads,
                entrypoint_resources=dict(self.settings.resources) or None,
                metadata={
                    "mhit_api": self.settings.api_url,
                    "mhit_job": str(job.job_id),
                    "mhit_attempt": str(job.attempt),
                },
            )
        finally:
            shutil.rmtree(package, ignore_errors=True)  # uploaded: no copy stays on this machine
        return RayExecution(self, submission_id, log_path)

    def running(self) -> list[tuple[int, Execution]]:
        """This service's Ray jobs that are pending or running (others' jobs on a shared cluster are not
        ours to touch: their metadata names another API)."""
        out: list[tuple[int, Execution]] = []
        for info in self.client().list_jobs():
            meta = info.metadata or {}
            status = _status(info)
            if (
                info.submission_id
                and meta.get("mhit_api") == self.settings.api_url
                and status in ("PENDING", "RUNNING")
            ):
                with contextlib.suppress(KeyError, ValueError):
                    job_id = int(meta["mhit_job"])
                    out.append((job_id, RayExecution(self, info.submission_id, None, status)))
        return out
