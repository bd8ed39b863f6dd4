"""Request and response models of the REST API (the shapes the dashboard and workers build against).

Validation happens here, before anything is written: unknown motion or method, negative counts, unknown
override keys and lambda outside (0, 1] give HTTP 422 with the offending field in `loc`.
"""

from __future__ import annotations

import math
from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from mhit_core.names import METHODS, METHODS_FROM_SRB, MOTIONS

MotionName = Literal[MOTIONS]  # type: ignore[valid-type]
MethodName = Literal[METHODS]  # type: ignore[valid-type]
JobState = Literal["queued", "running", "cancelling", "succeeded", "failed", "cancelled"]

# Fields a job sets at its top level; an override may not set them a second time.
_TOP_LEVEL_KEYS = ("motion", "method", "seed", "iterations", "num_envs", "init_checkpoint", "threads")
MAX_ITERATIONS = 1_000_000
MAX_ENVS = 65_536


def validate_overrides(
    overrides: dict[str, Any], motion: str = "trot", method: str = "srb"
) -> dict[str, Any]:
    """Check override keys and values against the training config (mhit_core.training.config).

    Raises ValueError("<key>: <why>") so pydantic reports it under `overrides`; the key is named first.
    """
    if not overrides:
        return {}
    for key, value in overrides.items():
        if key.split(".")[0] in _TOP_LEVEL_KEYS:
            raise ValueError(f"{key}: set it with the job's own field, not an override")
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{key}: must be a finite number")
    try:
        from mhit_core.training.config import ConfigError, TrainConfig, apply_overrides
    except ImportError:  # pragma: no cover - the training package is part of the repository
        raise ValueError(
            f"{next(iter(overrides))}: overrides are unavailable (mhit_core.training.config is missing)"
        ) from None
    base = TrainConfig(motion=motion, method=method)
    if method in METHODS_FROM_SRB:
        base.init_checkpoint = "from-srb"  # placeholder: the worker passes the real path as --from
    try:
        apply_overrides(base, dict(overrides))
    except ConfigError as exc:
        raise ValueError(str(exc)) from None
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{next(iter(overrides))}: {exc}") from None
    return dict(overrides)


class JobCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    motion: MotionName
    method: MethodName
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    iterations: int = Field(default=100, ge=1, le=MAX_ITERATIONS)
    num_envs: int = Field(default=100, ge=1, le=MAX_ENVS)
    from_run_id: int | None = Field(
        default=None, ge=1, le=2**53, description="the SRB run an mhit/dt/it job starts from"
    )
    priority: int = Field(default=0, ge=-1000, le=1000, description="higher runs first")
    max_attempts: int | None = Field(default=None, ge=1, le=20)
    overrides: dict[str, Any] = Field(default_factory=dict, description="dotted config keys -> values")

    @field_validator("overrides")
    @classmethod
    def _overrides(cls, overrides: dict[str, Any], info: ValidationInfo) -> dict[str, Any]:
        return validate_overrides(overrides, info.data.get("motion", "trot"), info.data.get("method", "srb"))


class ExperimentCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, max_length=200)
    motion: MotionName
    methods: list[MethodName] = Field(min_length=1, max_length=len(METHODS))
    seeds: int = Field(default=3, ge=1, le=100, description="seeds 0..seeds-1 for every method")
    iterations: int = Field(default=500, ge=1, le=MAX_ITERATIONS, description="full-body iterations")
    srb_iterations: int = Field(default=500, ge=1, le=MAX_ITERATIONS, description="SRB pretraining")
    num_envs: int = Field(default=100, ge=1, le=MAX_ENVS)
    priority: int = Field(default=0, ge=-1000, le=1000)
    overrides: dict[str, Any] = Field(default_factory=dict)

    @field_validator("methods")
    @classmethod
    def _unique(cls, methods: list[str]) -> list[str]:
        if len(set(methods)) != len(methods):
            raise ValueError("each method may appear once")
        return methods

    @field_validator("overrides")
    @classmethod
    def _overrides(cls, overrides: dict[str, Any], info: ValidationInfo) -> dict[str, Any]:
        for method in info.data.get("methods") or ["srb"]:
            validate_overrides(overrides, info.data.get("motion", "trot"), method)
        return overrides


class JobOut(BaseModel):
    id: int
    state: JobState
    run_id: int | None
    experiment_id: int | None
    motion: str
    method: str
    seed: int
    iterations: int
    num_envs: int
    priority: int
    progress: float = Field(ge=0, le=1)
    iteration: int | None = Field(description="last iteration whose metrics are stored")
    attempt: int
    max_attempts: int
    depends_on: list[int]
    message: str
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    viewer_url: str | None
    from_run_id: int | None = None
    overrides: dict[str, Any] = Field(default_factory=dict)
    worker_id: str | None = None
    executor: str | None = None
    executor_ref: str | None = None
    heartbeat_at: datetime | None = None


class JobList(BaseModel):
    items: list[JobOut]
    total: int


class ExperimentOut(BaseModel):
    id: int
    name: str
    motion: str
    methods: list[str]
    seeds: int
    job_ids: list[int]
    created_at: datetime
    iterations: int | None = None
    srb_iterations: int | None = None
    num_envs: int | None = None
    states: dict[str, int] = Field(default_factory=dict, description="job count per state")


class ExperimentList(BaseModel):
    items: list[ExperimentOut]
    total: int


class ArtifactOut(BaseModel):
    name: str
    kind: str
    size: int
    updated_at: datetime | None = None


class RunOut(BaseModel):
    id: int
    job_id: int
    motion: str
    method: str
    seed: int
    config: dict[str, Any]
    from_run_id: int | None
    artifacts: list[ArtifactOut]
    state: JobState | None = None
    experiment_id: int | None = None
    viewer_url: str | None = None


class MetricsOut(BaseModel):
    iterations: list[int]
    series: dict[str, list[float | None]]
    keys: list[str]
    total_iterations: int = Field(0, description="stored iterations before downsampling")


class Curve(BaseModel):
    iterations: list[int]
    mean: list[float | None]
    min: list[float | None]
    max: list[float | None]
    count: list[int] = Field(default_factory=list)  # how many seeds cover each iteration (docs/evaluation.md)


class SummaryRun(BaseModel):
    run_id: int
    job_id: int
    seed: int
    state: str
    iterations_done: int  # last iteration with a stored return, plus one
    final_return: float | None
    converged_iteration: int | None
    normalized_return: float | None
    eval: dict[str, Any] | None = None
    stored_returns: int = 0  # iterations that logged the return metric (n of the final window)
    final_window: int = 0  # how many of the last stored returns the final mean averages
    success_rate: float | None = None  # eval.json's, when uploaded


class SummaryMethod(BaseModel):
    """One method over seeds; the figures' definitions are in docs/evaluation.md."""

    runs: list[SummaryRun]
    # mean, min, max, max_min over seeds and n (how many seeds have a value)
    converged_iteration: dict[str, float | int | None]
    normalized_return: dict[str, float | int | None]
    final_return: dict[str, float | int | None]
    best_seed: int | None = None  # highest eval success rate, ties by final return
    best_seed_metrics: dict[str, Any] = Field(default_factory=dict)  # that seed's Sec. V-B motion metrics
    continuation_iterations: int | None = None  # MHIT: length of the lambda < 1 phase


class ExperimentSummary(BaseModel):
    experiment_id: int
    return_key: str | None
    final_window: str
    methods: dict[str, SummaryMethod]
    curves: dict[str, Curve]
    config: dict[str, Any] = Field(default_factory=dict)  # the ComparisonConfig used (docs/evaluation.md)
    best_method_mean_final_return: float | None = None  # the normalization's denominator


# ----------------------------------------------------------------------- worker protocol


class ClaimRequest(BaseModel):
    worker_id: str = Field(min_length=1, max_length=200)
    executor: str = Field(default="local", max_length=40)


class JobSpec(BaseModel):
    """What a worker needs to run one attempt of a job."""

    job_id: int
    run_id: int
    attempt: int
    lease_token: str
    motion: str
    method: str
    seed: int
    iterations: int
    num_envs: int
    overrides: dict[str, Any]
    resume: bool
    from_run_id: int | None
    from_artifact: str | None = Field(description="artifact of from_run_id to pass as --from")
    heartbeat_s: float
    lease_s: float
    cancel_grace_s: float
    checkpoint_upload_s: float


class LeaseBody(BaseModel):
    lease_token: str = Field(min_length=1, max_length=64)


class HeartbeatIn(LeaseBody):
    iteration: int | None = None
    executor_ref: str | None = Field(default=None, max_length=200)


class HeartbeatOut(BaseModel):
    cancel: bool
    lease_expires_at: datetime


class MetricRow(BaseModel):
    iteration: int = Field(ge=0, le=10**9)
    time: float | None = None
    metrics: dict[str, float | None]


class MetricsBatch(LeaseBody):
    items: list[MetricRow] = Field(max_length=5000)


class MetricsBatchOut(BaseModel):
    stored: int
    iteration: int | None


class FinishIn(LeaseBody):
    outcome: Literal["succeeded", "failed", "cancelled", "interrupted"]
    exit_code: int | None = None
    message: str = Field(default="", max_length=20000)
    retryable: bool = True
