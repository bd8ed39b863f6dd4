"""A run's per-iteration bookkeeping: the `metrics.jsonl` row, the progress bar and `status.json`.

The trainer (`training.runner.Trainer`) owns one `Recorder` and calls it, as rsl-rl-lib's `OnPolicyRunner`
hands its bookkeeping to its `Logger`; the trainer keeps the loop, the checkpoints, the signals and the
evaluations. What the recorder writes is the run directory's contract (docs/architecture.md, "Run directory"):

- `metrics(...)`: one iteration's statistics as the flat `{key: float}` of a `metrics.jsonl` row, from what the
  environment saw (`IterationStats`), PPO's losses and the trainer's lambda, sim-to-real scale and physics step;
  non-finite values are left out (JSON has none);
- `iterations(start)`: the progress bar on stderr and the open `metrics.jsonl` for the loop; `append` writes
  one row, `advance` moves the bar;
- `status(...)` / `failed(...)`: `status.json`.
"""

from __future__ import annotations

import contextlib
import math
import sys
from collections.abc import Iterator
from typing import IO, Any

from mhit_core.training.checkpoints import RunDir
from mhit_core.training.config import TrainConfig
from mhit_core.training.vecenv import IterationStats


class Recorder:
    """The bookkeeping of one run in `run_dir`; see the module docstring.

    `alg` is the run's PPO (its learning rate, action noise and, for the concurrent estimator, its own metrics),
    `samples` the samples of one iteration, `return_bound` the return's upper bound (None or 0: no normalised
    return), `estimator` whether the actor is the estimator actor."""

    def __init__(
        self,
        run_dir: RunDir,
        cfg: TrainConfig,
        *,
        alg: Any,
        samples: int,
        return_bound: float | None,
        estimator: bool,
        progress: bool,
    ) -> None:
        self.run_dir = run_dir
        self.cfg = cfg
        self.alg = alg
        self.samples = samples
        self.return_bound = return_bound
        self.estimator = estimator
        self.progress = progress
        self._bar: Any = None
        self._fh: IO[str] | None = None
        self._last_eval: float | None = None  # the progress bar's latest evaluation success

    # ------------------------------------------------------------------ status.json
    def status(self, state: str, iteration: int, message: str = "") -> None:
        self.run_dir.write_status(state, iteration, self.cfg.iterations, message)

    def failed(self, exc: BaseException, iteration: int) -> None:
        """State `failed` at the last iteration `status.json` recorded (`iteration` when it recorded none), the
        exception's first line as the message."""
        status = self.run_dir.read_status() or {}
        done = int(status.get("iteration", iteration))
        msg = f"{type(exc).__name__}: {exc}".splitlines()[0][:500]
        self.status("failed", done, msg)

    # ------------------------------------------------------------------ the metrics.jsonl row
    def metrics(
        self,
        st: IterationStats,
        losses: dict[str, float],
        collect_s: float,
        learn_s: float,
        *,
        lam: float | None,
        sim2real_scale: float | None,
        dt: float | None,
    ) -> dict[str, float]:
        """One iteration's row (without the keys the trainer adds after it: `perf/physics_s`, `schedule/*`,
        `eval/*`); the key order is the row's."""
        m: dict[str, float] = {}
        if st.returns:
            m["return"] = sum(st.returns) / len(st.returns)
            m["episode_length"] = sum(st.lengths) / len(st.lengths)
            if self.return_bound:
                m["return_normalized"] = m["return"] / self.return_bound
        if st.train_returns:  # IT: the return of the reward PPO optimises (the imitation reward)
            m["train_return"] = sum(st.train_returns) / len(st.train_returns)
        m["reward_mean"] = st.reward_sum / max(st.steps, 1)
        if st.successes:
            m["success_rate"] = sum(st.successes) / len(st.successes)
        m["episodes"] = float(len(st.returns))
        for key, total in sorted(st.episode_sums.items()):
            m[f"episode/{key}"] = total / max(st.episode_counts.get(key, 0), 1)
        for name, total in sorted(st.term_sums.items()):
            m[f"reward/{name}"] = total / max(st.steps, 1)
        m["nonfinite_resets"] = float(st.nonfinite)
        if lam is not None:
            m["lam"] = float(lam)
        if sim2real_scale is not None:
            m["sim2real/scale"] = float(sim2real_scale)
        if dt is not None:
            m["dt"] = float(dt)
        for k, v in losses.items():
            if v is not None:
                m[f"loss/{k}"] = float(v)
        extra = getattr(self.alg, "extra_metrics", None)
        if callable(extra):  # the concurrent estimator: estimator/loss, vel_rmse, contact_accuracy, ...
            m.update({k: float(v) for k, v in extra().items()})
        if self.estimator:
            m["estimator/privileged"] = float(self.alg.get_policy().estimator_cfg.privileged)
        m["policy/learning_rate"] = float(self.alg.learning_rate)
        with contextlib.suppress(Exception):
            m["policy/action_std"] = float(self.alg.get_policy().output_std.detach().mean())
        m["perf/samples_per_s"] = self.samples / max(collect_s + learn_s, 1e-9)
        m["perf/collect_s"] = collect_s
        m["perf/env_s"] = st.env_s
        m["perf/learn_s"] = learn_s
        return {k: v for k, v in m.items() if math.isfinite(v)}

    # ------------------------------------------------------------------ the loop's rows and progress bar
    @contextlib.contextmanager
    def iterations(self, start: int) -> Iterator[Recorder]:
        """The progress bar (from `start`, when `progress`) and `metrics.jsonl` open for appending, for the loop
        over the iterations; both closed on the way out."""
        cfg = self.cfg
        if self.progress:
            from tqdm import tqdm

            self._bar = tqdm(
                total=cfg.iterations,
                initial=start,
                file=sys.stderr,
                unit="it",
                dynamic_ncols=True,
                mininterval=0.5,
                desc=f"{cfg.method} {cfg.motion}",
            )
        try:
            with self.run_dir.metrics.open("a") as fh:
                self._fh = fh
                try:
                    yield self
                finally:
                    self._fh = None
        finally:
            if self._bar is not None:
                self._bar.close()
                self._bar = None

    def append(self, iteration: int, metrics: dict[str, float]) -> None:
        """Iteration `iteration`'s row of `metrics.jsonl` (flushed at once: the worker tails the file)."""
        self.run_dir.append_metrics(iteration, metrics, self._fh)

    def advance(self, metrics: dict[str, float]) -> None:
        """The progress bar one iteration on, its postfix from the iteration's row (the latest evaluation's
        success stays shown until the next)."""
        if self._bar is None:
            return
        post = {}
        if "return" in metrics:
            post["return"] = f"{metrics['return']:.2f}"
        if "success_rate" in metrics:
            post["success"] = f"{metrics['success_rate']:.2f}"
        if "eval/success_rate" in metrics:
            self._last_eval = metrics["eval/success_rate"]
        if self._last_eval is not None:
            post["eval"] = f"{self._last_eval:.2f}"
        if "lam" in metrics:
            post["lam"] = f"{metrics['lam']:.4f}"
        self._bar.set_postfix(post, refresh=False)
        self._bar.update(1)
