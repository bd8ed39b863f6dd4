"""The Slurm executor: each claimed job becomes one `sbatch` job whose batch script runs the job runner.

`mhit worker --executor slurm [--slurm-partition P] [--slurm-time MIN] --api URL` claims jobs as any worker
does and submits each with `sbatch`; the batch script runs `mhit worker --api URL --job ID --threads T
--work SCRATCH`, which trains under the local executor on the node and posts heartbeats, metrics and
artifacts to the API itself, so the node's scratch folder (`$TMPDIR/mhit-slurm-<SLURM_JOB_ID>.XXXXXX`, a
fresh one per Slurm job, removed when the job ends) holds nothing the service needs. Only Slurm's client
commands are used (`sbatch`, `squeue`, `scontrol`, `scancel`; no `sacct`, which needs a slurmdbd).

- **Resources**: `--ntasks 1 --cpus-per-task T` (T = the job's thread share), `--partition`, `--time`, and
  any other sbatch options a cluster asks for (`--slurm-options '--account lab --mem 8G'`).
- **Credentials**: `scontrol show job`, `squeue` and Slurm's accounting show a job's command, name, comment,
  working directory and output paths, and `scontrol write batch_script` its batch script to its owner; none
  of them carries the lease token or the API's token. Those reach the job through its environment: sbatch
  runs with them in its own environment (never its command line) and Slurm sets the job's environment from
  it (`--export=ALL`, Slurm's default), which only the job's owner and the cluster's operators can read.
- **Reference**: the Slurm job id; the record's `executor_ref` is `slurm:<id>` (the batch script passes it to
  the runner in `MHIT_EXECUTOR_REF`). Job name `mhit-job<ID>-a<ATTEMPT>` and comment = the API's URL: after
  a worker (or `mhit serve`) restart, `running()` lists this user's live jobs with this API's comment for
  the worker to match to their records by the reference.
- **Stop**: `terminate` is `scancel --signal=TERM --full` (the batch shell, the runner and the trainer; the
  trainer checkpoints, the runner uploads and reports), or `scancel` for a job Slurm still queues; `kill`
  is `scancel --signal=KILL --full` and `scancel`.
- **Time limit**: `--signal=B:USR1@W` asks Slurm for SIGUSR1 W seconds before the limit (slurmctld looks
  every 30 s and sends it at the first look that finds the end at most W + 30 s away). The batch shell
  passes it to the runner, whose trainer checkpoints; the runner uploads and hands the job back to the API,
  which requeues it with attempt + 1 and the next Slurm job resumes from that checkpoint. Slurm itself
  never requeues (`--no-requeue`): an attempt's credential is not reused, the API hands out the next one.
- **Logs**: the Slurm job's output (`--output`) goes to `/tmp/mhit-slurm-<SLURM_JOB_ID>.out` on its node
  (mode 0600): Slurm fails a job whose output file it cannot open, and /tmp is the one folder every node
  has (the worker's folder need not be shared). The runner uploads it with the run's files as
  `logs/attemptN.job-output.log`, beside its own log (`logs/attemptN.runner.log`) and the trainer's
  (`logs/attemptN.log`); the batch script removes it when the runner exited 0 and leaves a failed job's on
  the node. When the worker can read it (the same machine) it copies it into its work folder too.
"""

from __future__ import annotations

import contextlib
import logging
import os
import pwd
import re
import shlex
import shutil
import subprocess
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from jobs.executors.base import EXECUTOR_REF_ENV, JOB_OUTPUT_ENV, Execution, Executor, JobLabel, job_env

log = logging.getLogger("mhit.executor.slurm")

WARN_S = 180  # default seconds before the time limit for Slurm's warning signal
OUTPUT = "/tmp/mhit-slurm-%j.out"  # the batch script's output on its node (%j: the Slurm job id)
COMMAND_TIMEOUT_S = 60.0  # one sbatch / scontrol / scancel call (slurmctld answers in milliseconds)
EXIT_STOPPED = 143
#: Slurm states in which the job has not started yet (the worker keeps its lease alive meanwhile).
PENDING_STATES = frozenset({"PENDING", "CONFIGURING", "REQUEUED", "REQUEUE_HOLD", "REQUEUE_FED"})
#: States after which the batch script has ended. Not COMPLETING: Slurm is still ending the job's processes
#: and its exit code is not final (a job SIGKILLed shows 0:0 until it is CANCELLED with 0:9).
ENDED_STATES = frozenset(
    {
        "COMPLETED",
        "CANCELLED",
        "FAILED",
        "TIMEOUT",
        "NODE_FAIL",
        "PREEMPTED",
        "BOOT_FAIL",
        "DEADLINE",
        "OUT_OF_MEMORY",
        "SPECIAL_EXIT",
    }
)
#: sbatch options the executor sets itself: given again in --slurm-options they would break the contract.
OWN_OPTIONS = (
    "--job-name",
    "-J",
    "--comment",
    "--cpus-per-task",
    "-c",
    "--ntasks",
    "-n",
    "--signal",
    "--requeue",
    "--no-requeue",
    "--export",
    "--parsable",
    "--wrap",
    "--output",
    "-o",
    "--error",
    "-e",
    "--open-mode",
    "--array",
    "-a",
)
NAME_RE = re.compile(r"^mhit-job(\d+)-a(\d+)$")  # a job name, `JobLabel.name`: job id and attempt


def slurm_available() -> str | None:
    """None when Slurm's client commands are on the PATH; else which one is missing."""
    for cmd in ("sbatch", "squeue", "scontrol", "scancel"):
        if shutil.which(cmd) is None:
            return f"{cmd} is not on the PATH (install Slurm's client commands, e.g. Debian's slurm-client)"
    return None


def parse_options(text: str | None) -> tuple[str, ...]:
    """`--slurm-options '--account lab --mem 8G'`: more sbatch options, shell-quoted (ValueError on options the
    executor sets itself, on a token that is not an option or its value, or on text that does not split)."""
    if not text or not text.strip():
        return ()
    try:
        words = shlex.split(text)
    except ValueError as exc:
        raise ValueError(f"--slurm-options: cannot split {text!r} ({exc})") from None
    if not words[0].startswith("-"):
        raise ValueError(f"--slurm-options must be sbatch options, got {words[0]!r} first")
    for word in words:
        name = word.split("=", 1)[0]
        if name in OWN_OPTIONS:
            raise ValueError(f"--slurm-options: {name} is set by the executor itself")
    return tuple(words)


@dataclass(frozen=True)
class SlurmSettings:
    """`api_url`: the API as the nodes reach it (also the jobs' comment, which marks this service's jobs).
    `partition`, `time_min`: sbatch's --partition and --time (None: the cluster's defaults). `warn_s`: the
    warning signal's lead before the time limit. `options`: more sbatch options."""

    api_url: str
    partition: str | None = None
    time_min: int | None = None
    warn_s: int = WARN_S
    options: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.partition is not None and (
            not self.partition.strip() or any(c.isspace() for c in self.partition)
        ):
            raise ValueError(f"--slurm-partition must be a partition name, got {self.partition!r}")
        if self.time_min is not None and self.time_min <= 0:
            raise ValueError(f"--slurm-time must be a positive number of minutes, got {self.time_min}")
        if not 0 < self.warn_s <= 65535:
            raise ValueError(f"--slurm-warn-s must be in 1..65535 seconds, got {self.warn_s}")
        if self.time_min is not None and self.warn_s >= self.time_min * 60:
            raise ValueError(
                f"--slurm-warn-s {self.warn_s} leaves no time to train under --slurm-time {self.time_min} "
                f"(min); it must be under {self.time_min * 60} s"
            )


def _run(cmd: Sequence[str], **kw) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        list(cmd), capture_output=True, text=True, timeout=COMMAND_TIMEOUT_S, stdin=subprocess.DEVNULL, **kw
    )


def _field(text: str, key: str) -> str | None:
    match = re.search(rf"(?:^|\s){key}=(\S*)", text)
    return match.group(1) if match else None


def batch_script(argv: Sequence[str], job: JobLabel, api_url: str) -> str:
    """The batch script: the runner in the background of a shell that passes Slurm's signals on to it.

    Slurm's warning before the time limit (`B:USR1`) reaches only the batch shell, and a shell does not
    act on a trapped signal while it waits for a foreground command: so the runner runs in the background
    and `wait` is interrupted by each signal, passed on, and resumed until the runner has exited.
    """
    runner = shlex.join(argv)
    return f"""#!/bin/bash
# mhit: job {job.job_id}, attempt {job.attempt}: its runner, which reports to {api_url} itself.
out="{OUTPUT.replace("%j", "$SLURM_JOB_ID")}"
chmod 600 "$out" 2>/dev/null
scratch="$(mktemp -d "${{TMPDIR:-/tmp}}/mhit-slurm-$SLURM_JOB_ID.XXXXXX")" || exit 1
export {EXECUTOR_REF_ENV}="slurm:$SLURM_JOB_ID" {JOB_OUTPUT_ENV}="$out"
{runner} --work "$scratch" &
runner=$!
trap 'kill -USR1 "$runner" 2>/dev/null' USR1
trap 'kill -TERM "$runner" 2>/dev/null' TERM
while :; do
  wait "$runner"
  rc=$?
  kill -0 "$runner" 2>/dev/null || break
done
rm -rf "$scratch"
[ "$rc" = 0 ] && rm -f "$out"
exit "$rc"
"""


class SlurmExecution(Execution):
    """One Slurm job, looked at with `scontrol show job`. A controller that does not answer is "still
    running": the runner reports to the API on its own, and the lease tells whether it lives."""

    def __init__(
        self, executor: SlurmExecutor, job_id: str, log_path: Path | None, state: str = "PENDING"
    ) -> None:
        self.executor = executor
        self.job_id = job_id
        self.ref = f"slurm:{job_id}"
        self.log_path = log_path
        self._state = state
        self._rc: int | None = None

    def _show(self) -> str | None:
        """`scontrol show job -o ID`'s line; "" once Slurm no longer knows the job; None when it did not say."""
        try:
            out = _run(["scontrol", "show", "job", "-o", self.job_id], env=self.executor.env())
        except (OSError, subprocess.TimeoutExpired) as exc:
            log.warning("slurm job %s: status unknown (%s)", self.job_id, exc)
            return None
        if out.returncode != 0:
            if "Invalid job id" in out.stderr:
                return ""
            log.warning("slurm job %s: status unknown (%s)", self.job_id, out.stderr.strip()[:300])
            return None
        return out.stdout

    def poll(self) -> int | None:
        if self._rc is not None:
            return self._rc
        text = self._show()
        if text is None:
            return None
        if text == "":  # purged from slurmctld's memory (MinJobAge) or lost with its state: it ended
            log.warning("slurm job %s: no longer known to Slurm (last seen %s)", self.job_id, self._state)
            self._rc = 1
            return self._rc
        state = (_field(text, "JobState") or "UNKNOWN").split("+")[0]
        self._state = state
        if state not in ENDED_STATES:
            return None
        code, _, sig = (_field(text, "ExitCode") or "1:0").partition(":")
        rc, signum = int(code or 1), int(sig or 0)
        if signum:
            rc = 128 + signum
        elif state == "CANCELLED" and rc == 0:
            rc = EXIT_STOPPED
        elif state != "COMPLETED" and rc == 0:
            rc = 1
        if state != "COMPLETED":
            log.warning(
                "slurm job %s ended %s (exit code %s, reason %s)",
                self.job_id,
                state,
                _field(text, "ExitCode"),
                _field(text, "Reason"),
            )
        self._copy_output()
        self._rc = rc
        return rc

    def _copy_output(self) -> None:
        """The job's output into the worker's folder, when this machine sees the node's /tmp (one machine)."""
        src = Path(OUTPUT.replace("%j", self.job_id))
        if self.log_path is None or not src.is_file():
            return
        with contextlib.suppress(OSError):
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.log_path, "a") as fh:
                fh.write(src.read_text(errors="replace"))

    def pending(self) -> bool:
        return self._state in PENDING_STATES

    def _scancel(self, *options: str) -> None:
        try:
            out = _run(["scancel", *options, self.job_id], env=self.executor.env())
        except (OSError, subprocess.TimeoutExpired) as exc:
            log.warning("slurm job %s: scancel %s failed (%s)", self.job_id, " ".join(options), exc)
            return
        if out.returncode != 0:
            log.warning("slurm job %s: scancel %s: %s", self.job_id, " ".join(options), out.stderr.strip())

    def terminate(self) -> None:
        """SIGTERM to the batch shell and all its children; a job still queued is taken off the queue."""
        if self.pending():
            self._scancel()
        else:
            self._scancel("--signal=TERM", "--full")

    def kill(self) -> None:
        self._scancel("--signal=KILL", "--full")
        self._scancel()


class SlurmExecutor(Executor):
    name = "slurm"
    runs_job_runner = True
    remote = True
    outlives_worker = True
    poll_s = 2.0  # each look is one scontrol call to slurmctld: cheap, but a cluster is shared

    def __init__(self, settings: SlurmSettings) -> None:
        self.settings = settings

    def env(
        self, extra: Mapping[str, str] | None = None, secrets: Mapping[str, str] | None = None
    ) -> dict[str, str]:
        """The environment of Slurm's commands (SLURM_CONF and the like), and through sbatch the job's: this
        environment's `bin` first on the PATH, so a node that shares this folder runs this `mhit`."""
        env = job_env(extra or {}, secrets)
        bin_dir = str(Path(sys.executable).parent)
        env["PATH"] = bin_dir + (os.pathsep + env["PATH"] if env.get("PATH") else "")
        return env

    def launch(
        self,
        argv: Sequence[str],
        *,
        cwd: Path,
        env: Mapping[str, str],
        log_path: Path,
        secrets: Mapping[str, str] | None = None,
        job: JobLabel | None = None,
    ) -> SlurmExecution:
        job = self.runner_label(job)
        s = self.settings
        cmd = [
            "sbatch",
            "--parsable",
            f"--job-name={job.name}",
            f"--comment={s.api_url}",
            "--nodes=1",
            "--ntasks=1",
            f"--cpus-per-task={job.threads}",
            "--no-requeue",
            f"--signal=B:USR1@{s.warn_s}",
            f"--output={OUTPUT}",
            "--open-mode=truncate",
            "--export=ALL",
        ]
        if s.partition:
            cmd.append(f"--partition={s.partition}")
        if s.time_min:
            cmd.append(f"--time={s.time_min}")
        cmd += s.options
        out = subprocess.run(
            cmd,
            input=batch_script(argv, job, s.api_url),
            capture_output=True,
            text=True,
            timeout=COMMAND_TIMEOUT_S,
            cwd=cwd if cwd.is_dir() else None,
            # the job's environment: the secrets ride here, never on sbatch's command line or in the script
            env=self.env(env, secrets),
        )
        if out.returncode != 0:
            raise RuntimeError(f"sbatch failed ({out.returncode}): {out.stderr.strip()[:500]}")
        slurm_id = out.stdout.strip().split(";")[0]
        if not slurm_id.isdigit():
            raise RuntimeError(f"sbatch answered {out.stdout.strip()[:200]!r}, not a job id")
        return SlurmExecution(self, slurm_id, log_path)

    def running(self) -> list[tuple[int, Execution]]:
        """This user's Slurm jobs for this service (comment = its API URL) that are queued or running; others'
        jobs on the cluster are not ours to touch."""
        user = pwd.getpwuid(os.getuid()).pw_name
        out = _run(
            [
                "squeue",
                "--noheader",
                f"--user={user}",
                "--states=PENDING,CONFIGURING,RUNNING,SUSPENDED,REQUEUED",
                "--format=%i %T %j %k",
            ],
            env=self.env(),
        )
        if out.returncode != 0:
            raise RuntimeError(f"squeue failed: {out.stderr.strip()[:300]}")
        found: list[tuple[int, Execution]] = []
        for line in out.stdout.splitlines():
            parts = line.split(maxsplit=3)
            if len(parts) != 4 or parts[3] != self.settings.api_url:
                continue
            slurm_id, state, name, _ = parts
            match = NAME_RE.match(name)
            if match and slurm_id.isdigit():
                with contextlib.suppress(ValueError):
                    found.append((int(match.group(1)), SlurmExecution(self, slurm_id, None, state)))
        return found
