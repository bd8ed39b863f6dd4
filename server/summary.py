"""The experiment comparison of the paper's Fig. 4: converged iteration, normalized return, learning curves.

Definitions (documented in docs/service.md):
- final mean return of a run: the mean return over its last `window` stored iterations,
  window = max(1, ceil(FINAL_WINDOW_FRACTION * n)) with n the run's stored iterations (the last 10 %);
- converged iteration: the first iteration whose return reaches 99 % of that final mean
  (return >= final - 0.01 * |final|, which is also right for negative returns);
- normalized return: a run's final mean / the best method mean of final means over the experiment's methods;
- curves: per method, at every iteration any seed reached, mean, min and max of the return over seeds.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.models import Artifact, Experiment, Job, Metric, Run
from server.schemas import Curve, ExperimentSummary, SummaryMethod, SummaryRun

FINAL_WINDOW_FRACTION = 0.1
CONVERGED_FRACTION = 0.99
# Candidate metric keys of the episode return, in order of preference (the first one a run has wins).
RETURN_KEYS = ("return", "mean_return", "episode_return", "train/mean_reward", "Train/mean_reward", "reward")


def pick_return_key(available: set[str], configured: str | None) -> str | None:
    if configured:
        return configured if configured in available else None
    for key in RETURN_KEYS:
        if key in available:
            return key
    return next((k for k in sorted(available) if "return" in k.lower()), None)


def final_mean(values: list[float]) -> float | None:
    if not values:
        return None
    window = max(1, math.ceil(FINAL_WINDOW_FRACTION * len(values)))
    tail = values[-window:]
    return sum(tail) / len(tail)


def converged_iteration(iterations: list[int], values: list[float], final: float | None) -> int | None:
    if final is None:
        return None
    threshold = final - (1.0 - CONVERGED_FRACTION) * abs(final)
    for it, v in zip(iterations, values, strict=True):
        if v >= threshold:
            return it
    return None


def _stats(xs: list[float | None]) -> dict[str, float | None]:
    vals = [x for x in xs if x is not None]
    if not vals:
        return {"mean": None, "min": None, "max": None}
    return {"mean": sum(vals) / len(vals), "min": min(vals), "max": max(vals)}


def _read_eval(s: Session, run_id: int) -> dict[str, Any] | None:
    art = s.scalar(select(Artifact).where(Artifact.run_id == run_id, Artifact.name == "eval.json"))
    if art is None:
        return None
    try:
        data = json.loads(Path(art.path).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def downsample_indices(n: int, max_points: int) -> list[int]:
    """Evenly spaced indices into n points, always keeping the first and the last."""
    if n <= max_points:
        return list(range(n))
    if max_points <= 1:
        return [n - 1]
    step = (n - 1) / (max_points - 1)
    return sorted({round(i * step) for i in range(max_points)})


def summarize(
    s: Session, exp: Experiment, return_key: str | None, max_points: int = 500
) -> ExperimentSummary:
    rows = s.execute(
        select(Job, Run).join(Run, Run.job_id == Job.id).where(Job.experiment_id == exp.id).order_by(Job.id)
    ).all()
    run_ids = [run.id for _, run in rows]
    keys = {k for (k,) in s.execute(select(Metric.key).where(Metric.run_id.in_(run_ids)).distinct())}
    key = pick_return_key(keys, return_key)
    series: dict[int, tuple[list[int], list[float]]] = {}
    if key is not None:
        data: dict[int, tuple[list[int], list[float]]] = defaultdict(lambda: ([], []))
        q = (
            select(Metric.run_id, Metric.iteration, Metric.value)
            .where(Metric.run_id.in_(run_ids), Metric.key == key, Metric.value.is_not(None))
            .order_by(Metric.run_id, Metric.iteration)
        )
        for run_id, it, v in s.execute(q):
            data[run_id][0].append(it)
            data[run_id][1].append(v)
        series = dict(data)

    per_method: dict[str, list[SummaryRun]] = {m: [] for m in exp.methods}
    for job, run in rows:
        if job.method not in per_method:
            continue  # the SRB pretraining of a sweep that does not compare "srb" itself
        its, vals = series.get(run.id, ([], []))
        fin = final_mean(vals)
        per_method[job.method].append(
            SummaryRun(
                run_id=run.id,
                job_id=job.id,
                seed=job.seed,
                state=job.state,
                iterations_done=len(its),
                final_return=fin,
                converged_iteration=converged_iteration(its, vals, fin),
                normalized_return=None,
                eval=_read_eval(s, run.id),
            )
        )
    method_means = [
        m
        for m in (_stats([r.final_return for r in runs])["mean"] for runs in per_method.values())
        if m is not None
    ]
    best = max(method_means) if method_means else None
    methods: dict[str, SummaryMethod] = {}
    curves: dict[str, Curve] = {}
    for method, runs in per_method.items():
        for r in runs:
            if best not in (None, 0.0) and r.final_return is not None:
                r.normalized_return = r.final_return / abs(best) if best < 0 else r.final_return / best
        methods[method] = SummaryMethod(
            runs=runs,
            converged_iteration=_stats([r.converged_iteration for r in runs]),  # type: ignore[list-item]
            normalized_return=_stats([r.normalized_return for r in runs]),
            final_return=_stats([r.final_return for r in runs]),
        )
        by_it: dict[int, list[float]] = defaultdict(list)
        for r in runs:
            its, vals = series.get(r.run_id, ([], []))
            for it, v in zip(its, vals, strict=True):
                by_it[it].append(v)
        iters = sorted(by_it)
        idx = downsample_indices(len(iters), max_points)
        iters = [iters[i] for i in idx]
        curves[method] = Curve(
            iterations=iters,
            mean=[sum(by_it[i]) / len(by_it[i]) for i in iters],
            min=[min(by_it[i]) for i in iters],
            max=[max(by_it[i]) for i in iters],
        )
    window = f"last max(1, ceil({FINAL_WINDOW_FRACTION} * n)) stored iterations of each run"
    return ExperimentSummary(
        experiment_id=exp.id, return_key=key, final_window=window, methods=methods, curves=curves
    )
