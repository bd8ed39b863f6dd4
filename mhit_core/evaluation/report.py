"""The comparison report of a sweep (paper Fig. 4 and the disturbance heatmaps of Sec. V-B): figures + summary.

Reads a sweep directory (`DIR/sweep.json`, `DIR/<method>/seed_S/` run directories, see `mhit sweep`) or any
directory of run directories laid out the same way, computes the comparison with
`mhit_core.evaluation.comparison` (the definitions live there, not here), and writes:

- `converged_iteration.png`: per method the mean converged iteration, min-max whiskers, one dot per seed;
- `normalized_return.png`: per method the mean normalized return with its max-min over seeds as a box;
- `learning_curves.png`: per method the mean return over seeds with the min-max band; for MHIT the
  continuation phase (lambda < 1, the first `schedule.continuation_iterations` iterations) is dashed; a run not
  finished yet (running, stopped to resume) is a thin dotted line of its own, outside the mean and the band;
- `success_curves.png` (when runs' metrics hold `eval/success_rate`): per method the periodic evaluation's
  success rate over iterations (mean over finished seeds, min-max band; unfinished runs dotted);
- `disturbance.png` (when runs' eval.json hold `disturbances`): per method the success rate per
  (force norm, torque norm) cell, mean over the seeds that have the grid;
- `summary.json`: per method its runs, converged iterations, normalized returns, max-min, best-seed motion
  metrics, the learning curve, the disturbance grid, the sweep's errors, and the unfinished runs. The aggregates
  take finished runs only unless `ComparisonConfig.include_unfinished` (`mhit report --include-unfinished`).

matplotlib is used without pyplot (Figure objects on the Agg canvas): no display, no global state.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from mhit_core.evaluation.comparison import DEFAULT, ComparisonConfig, RunSeries, compare, load_run

FAILED = ("failed", "skipped")  # sweep.json states that are errors (running, pending, cancelled: unfinished)
COLORS = {"mhit": "#d62728", "dt": "#1f77b4", "it": "#2ca02c", "vanilla": "#7f7f7f", "srb": "#ff7f0e"}
LABELS = {"mhit": "MHIT", "dt": "DT", "it": "IT", "vanilla": "Vanilla", "srb": "SRB"}
FIGURES = ("converged_iteration.png", "normalized_return.png", "learning_curves.png")


class ReportError(ValueError):
    """The directory holds nothing to report (one-line message for the CLI)."""


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def load_sweep(
    root: str | Path, cfg: ComparisonConfig = DEFAULT
) -> tuple[dict[str, Any] | None, list[RunSeries]]:
    """The sweep's plan (None without sweep.json) and a RunSeries per run directory or planned run."""
    root = Path(root)
    if not root.is_dir():
        raise ReportError(f"{root}: no such directory")
    plan = _read_json(root / "sweep.json")
    runs: list[RunSeries] = []
    seen: set[str] = set()
    for cfg_path in sorted(root.glob("*/seed_*/config.json")):
        r = load_run(cfg_path.parent, cfg)
        runs.append(r)
        seen.add(cfg_path.parent.relative_to(root).as_posix())
    if isinstance(plan, dict):
        # planned runs that never produced a directory (e.g. a method the trainer cannot run yet)
        for p in plan.get("runs", []):
            if p.get("path") in seen:
                for r in runs:
                    if r.path == str(root / p["path"]) and p.get("state") in FAILED:
                        r.extra["error"] = p.get("message") or p.get("state")
                continue
            runs.append(
                RunSeries(
                    method=p["method"],
                    seed=int(p["seed"]),
                    iterations=[],
                    returns=[],
                    motion=plan.get("motion"),
                    state=p.get("state"),
                    path=str(root / p["path"]),
                    extra={"error": p.get("message") or p.get("state")} if p.get("state") in FAILED else {},
                )
            )
    if not runs:
        raise ReportError(f"{root}: no runs (expected <method>/seed_S/config.json or sweep.json)")
    return plan if isinstance(plan, dict) else None, runs


def _methods(plan: dict[str, Any] | None, runs: list[RunSeries]) -> list[str]:
    if plan and plan.get("methods"):
        return list(plan["methods"])
    from mhit_core.names import METHODS

    found = sorted(
        {r.method for r in runs}, key=lambda m: (METHODS.index(m) if m in METHODS else len(METHODS), m)
    )
    full = [m for m in found if m != "srb"]
    return full or found  # a directory of SRB runs alone compares SRB runs


def disturbance_grids(runs: list[RunSeries], methods: list[str]) -> dict[str, Any]:
    """Per method: the mean over seeds of eval.json's `disturbances.success` grid (same axes only)."""
    out: dict[str, Any] = {}
    for m in methods:
        grids, axes, seeds = [], None, []
        for r in runs:
            d = (r.eval or {}).get("disturbances") if r.method == m else None
            if not isinstance(d, dict) or "success" not in d:
                continue
            ax = (list(d.get("force_norms", [])), list(d.get("torque_norms", [])))
            g = np.asarray(d["success"], dtype=np.float64)
            if g.shape != (len(ax[0]), len(ax[1])):
                continue
            if axes is None:
                axes = ax
            if ax != axes:
                continue
            grids.append(g)
            seeds.append(r.seed)
        if grids:
            out[m] = {
                "force_norms": axes[0],
                "torque_norms": axes[1],
                "success": np.mean(grids, 0).tolist(),
                "seeds": seeds,
            }
    return out


def build_summary(root: str | Path, cfg: ComparisonConfig = DEFAULT, max_points: int = 500) -> dict[str, Any]:
    plan, runs = load_sweep(root, cfg)
    methods = _methods(plan, runs)
    motions = sorted({r.motion for r in runs if r.motion and r.method in methods})
    if len(motions) > 1:
        raise ReportError(
            f"{root}: runs of several motions ({', '.join(motions)}); report one motion at a time"
        )
    summary = compare(runs, methods=methods, cfg=cfg, max_points=max_points)
    summary["motion"] = motions[0] if motions else (plan or {}).get("motion")
    summary["root"] = str(Path(root).resolve())
    summary["disturbances"] = disturbance_grids(runs, methods)
    summary["errors"] = [
        {"method": r.method, "seed": r.seed, "message": r.extra["error"]}
        for r in runs
        if r.extra.get("error") and r.method in methods
    ]
    summary["unfinished"] = [  # outside the aggregates (ComparisonConfig.include_unfinished)
        {"method": m, "seed": r["seed"], "state": r["state"], "iterations_done": r["iterations_done"]}
        for m, s in summary["methods"].items()
        for r in s["runs"]
        if not r["in_aggregates"]
    ]
    if plan:
        summary["sweep"] = {
            k: plan.get(k) for k in ("methods", "seeds", "iterations", "srb_iterations", "envs", "overrides")
        }
    return summary


# ---------------------------------------------------------------------------------------------- figures


def _figure(w: float = 6.4, h: float = 4.0):
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), dpi=120, layout="constrained")


def _label(m: str) -> str:
    return LABELS.get(m, m)


def _color(m: str) -> str:
    return COLORS.get(m, "#9467bd")


def _bars(summary: dict[str, Any], key: str, path: Path, ylabel: str, box: bool) -> None:
    fig = _figure()
    ax = fig.add_subplot()
    methods = list(summary["methods"])
    x = np.arange(len(methods))
    for i, m in enumerate(methods):
        st = summary["methods"][m][key]
        runs = summary["methods"][m]["runs"]
        vals = [r[key] for r in runs if r[key] is not None and r["in_aggregates"]]
        c = _color(m)
        if st["mean"] is None:
            why = "no data"
            if any(r.get("error") for r in runs):
                why = "failed"
            elif any(not r["in_aggregates"] and r["iterations_done"] for r in runs):
                why = "not finished"
            ax.text(
                i,
                0.02,
                why,
                ha="center",
                va="bottom",
                fontsize=9,
                color="0.4",
                transform=ax.get_xaxis_transform(),
            )
            continue
        ax.bar(i, st["mean"], width=0.6, color=c, alpha=0.55, edgecolor=c, label=_label(m))
        if box:
            from matplotlib.patches import Rectangle

            ax.add_patch(
                Rectangle(
                    (i - 0.22, st["min"]),
                    0.44,
                    max(st["max_min"], 1e-9),
                    fill=False,
                    edgecolor="k",
                    lw=1.4,
                    zorder=3,
                )
            )
            ax.annotate(
                f"max-min {st['max_min']:.3f}", (i, st["max"]), textcoords="offset points", xytext=(0, 4),
                ha="center", fontsize=8,
            )  # fmt: skip
        else:
            ax.errorbar(
                i, st["mean"], yerr=[[st["mean"] - st["min"]], [st["max"] - st["mean"]]], color="k", capsize=5
            )
        jitter = np.linspace(-0.12, 0.12, len(vals)) if len(vals) > 1 else [0.0]
        ax.scatter(i + np.asarray(jitter), vals, s=16, color="k", zorder=4)
    ax.set_xticks(x, [_label(m) for m in methods])
    ax.set_xlim(-0.6, len(methods) - 0.4)
    ax.set_ylabel(ylabel)
    if key == "normalized_return":
        ax.axhline(1.0, color="0.5", lw=0.8, ls=":")
    over = "seeds" if summary["config"].get("include_unfinished") else "finished seeds"
    ax.set_title(
        f"{summary.get('motion') or ''}: {ylabel} (bars: mean over {over}; dots: seeds)", fontsize=10
    )
    ax.grid(axis="y", alpha=0.3)
    fig.savefig(path)


def _curves(summary: dict[str, Any], path: Path) -> None:
    fig = _figure(7.2, 4.2)
    ax = fig.add_subplot()
    for m, s in summary["methods"].items():
        c = s["curve"]
        if not c["iterations"]:
            continue
        its = np.asarray(c["iterations"], dtype=float)
        mean, lo, hi = (np.asarray(c[k], dtype=float) for k in ("mean", "min", "max"))
        col = _color(m)
        n = max(c["count"]) if c["count"] else 0
        ax.fill_between(its, lo, hi, color=col, alpha=0.18, lw=0)
        cont = s.get("continuation_iterations")
        if cont:
            pre = its < cont
            post = its >= cont
            if pre.any():
                # join the dashed and solid parts at the boundary
                end = np.flatnonzero(pre)[-1] + (1 if post.any() else 0) + 1
                ax.plot(its[:end], mean[:end], color=col, ls="--", lw=1.6, label=f"{_label(m)} (λ<1, n={n})")
            if post.any():
                ax.plot(its[post], mean[post], color=col, lw=1.8, label=f"{_label(m)} (λ=1)")
            if cont <= its[-1]:
                ax.axvline(cont, color=col, lw=0.8, ls=":")
        else:
            ax.plot(its, mean, color=col, lw=1.8, label=f"{_label(m)} (n={n})")
    for m, s in summary["methods"].items():
        _partial(ax, m, s.get("partial_curves", []))
    ax.set_xlabel("iteration")
    ax.set_ylabel("mean episode return")
    ax.set_title(
        f"{summary.get('motion') or ''}: learning curves (mean over seeds, band min-max)", fontsize=10
    )
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="best")
    fig.savefig(path)


def _partial(ax: Any, m: str, curves: list[dict[str, Any]], marker: str | None = None) -> None:
    """Runs outside the aggregates: one thin dotted line per seed, labelled with its state and last iteration."""
    for pc in curves:
        ax.plot(
            pc["iterations"], pc["values"], color=_color(m), lw=0.9, ls=":", marker=marker, ms=3,
            label=f"{_label(m)} seed {pc['seed']} ({pc['state'] or 'unfinished'}, to {int(pc['iterations'][-1])})",
        )  # fmt: skip


def _success_curves(summary: dict[str, Any], path: Path) -> None:
    """The periodic evaluation's success rate over iterations (the full body at lambda = 1 for every method),
    mean over finished seeds with the min-max band; unfinished runs dotted, one per seed."""
    fig = _figure(7.2, 3.6)
    ax = fig.add_subplot()
    for m, s in summary["methods"].items():
        c, col = s["success_curve"], _color(m)
        if c["iterations"]:
            its = np.asarray(c["iterations"], dtype=float)
            ax.fill_between(its, c["min"], c["max"], color=col, alpha=0.18, lw=0)
            ax.plot(
                its,
                c["mean"],
                color=col,
                lw=1.8,
                marker="o",
                ms=2.5,
                label=f"{_label(m)} (n={max(c['count'])})",
            )
        _partial(ax, m, s["partial_success_curves"], marker=".")
        cont = s.get("continuation_iterations")
        if cont and (c["iterations"] or s["partial_success_curves"]):
            ax.axvline(cont, color=col, lw=0.8, ls=":")
    ax.set_ylim(-0.03, 1.03)
    ax.set_xlabel("iteration")
    ax.set_ylabel("evaluation success rate")
    ax.set_title(
        f"{summary.get('motion') or ''}: success of the deterministic policy (periodic evaluation)",
        fontsize=10,
    )
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="best")
    fig.savefig(path)


def _heatmaps(summary: dict[str, Any], path: Path) -> None:
    grids = summary["disturbances"]
    k = len(grids)
    fig = _figure(3.6 * k + 0.8, 3.6)
    axes = fig.subplots(1, k, squeeze=False)[0]
    im = None
    for ax, (m, g) in zip(axes, grids.items(), strict=True):
        s = np.asarray(g["success"], dtype=float)
        im = ax.imshow(s, origin="lower", vmin=0.0, vmax=1.0, cmap="viridis", aspect="auto")
        ax.set_xticks(range(len(g["torque_norms"])), [f"{t:g}" for t in g["torque_norms"]], fontsize=7)
        ax.set_yticks(range(len(g["force_norms"])), [f"{f:g}" for f in g["force_norms"]], fontsize=7)
        ax.set_xlabel("torque norm (N m)")
        ax.set_ylabel("force norm (N)")
        ax.set_title(f"{_label(m)} success (seeds {','.join(map(str, g['seeds']))})", fontsize=9)
        if s.size <= 100:
            for (i, j), v in np.ndenumerate(s):
                ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=6, color="w" if v < 0.6 else "k")
    if im is not None:
        fig.colorbar(im, ax=list(axes), shrink=0.85, label="success rate")
    fig.savefig(path)


def tracking_table(root: str | Path, summary: dict[str, Any], tc: Any = None) -> dict[str, Any]:
    """Trot tracking RMSE on the full body of each method's best seed, and of the SRB policy it started from.

    The SRB entry is the pretraining of MHIT's best seed (else of the first method's best seed) run directly
    in the full-body model: the paper's baseline for the transferred policy (Sec. V-C).
    """
    from mhit_core.evaluation.tracking import tracking_rmse

    root = Path(root)
    out: dict[str, Any] = {}
    for m, s in summary["methods"].items():
        seed = s["best_seed"]
        ckpt = root / m / f"seed_{seed}" / "checkpoints" / "latest.pt"
        if seed is not None and ckpt.is_file():
            out[m] = {"seed": seed, **tracking_rmse(str(ckpt), "fullbody", tc)}
    seeds = [s["best_seed"] for s in summary["methods"].values() if s["best_seed"] is not None]
    mh = summary["methods"].get("mhit", {}).get("best_seed")
    seed = mh if mh is not None else (seeds[0] if seeds else None)
    ckpt = root / "srb" / f"seed_{seed}" / "checkpoints" / "latest.pt"
    if "srb" not in out and seed is not None and ckpt.is_file():
        out["srb"] = {"seed": seed, **tracking_rmse(str(ckpt), "fullbody", tc)}
    return out


def _tracking_bars(summary: dict[str, Any], path: Path) -> None:
    tr = summary["tracking"]
    fig = _figure(6.4, 3.6)
    axes = fig.subplots(1, 2)
    names = list(tr)
    for ax, key, unit in zip(axes, ("velocity_rmse", "yaw_rate_rmse"), ("m/s", "rad/s"), strict=True):
        vals = [tr[m][key] if tr[m][key] is not None else 0.0 for m in names]
        ax.bar(range(len(names)), vals, color=[_color(m) for m in names], alpha=0.7)
        for i, m in enumerate(names):
            txt = "all fell" if tr[m][key] is None else f"{vals[i]:.2f}"
            ax.text(i, vals[i], txt, ha="center", va="bottom", fontsize=8)
        ax.set_xticks(range(len(names)), [f"{_label(m)}\nseed {tr[m]['seed']}" for m in names])
        ax.set_title(f"{key.replace('_', ' ')} ({unit})", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    c = next(iter(tr.values()))["command"]
    fig.suptitle(
        f"trot tracking on the full body, command {c['vx']:g} m/s, {c['yaw_rate']:g} rad/s", fontsize=10
    )
    fig.savefig(path)


def write_report(
    root: str | Path, out: str | Path | None = None, cfg: ComparisonConfig = DEFAULT, tracking: Any = None
) -> dict[str, Any]:
    """Write the figures and summary.json into `out` (default `root/report`); return the summary.

    `tracking`: a TrackingConfig to add the trot tracking RMSE of the best seeds (`summary["tracking"]`).
    """
    summary = build_summary(root, cfg)
    if tracking is not None:
        if summary.get("motion") != "trot":
            raise ReportError(
                f"tracking RMSE is defined for the trot, this sweep is {summary.get('motion')!r}"
            )
        summary["tracking"] = tracking_table(root, summary, tracking)
    out_dir = Path(out) if out is not None else Path(root) / "report"
    out_dir.mkdir(parents=True, exist_ok=True)
    _bars(summary, "converged_iteration", out_dir / FIGURES[0], "converged iteration", box=False)
    _bars(summary, "normalized_return", out_dir / FIGURES[1], "normalized return", box=True)
    _curves(summary, out_dir / FIGURES[2])
    figures = [str(out_dir / f) for f in FIGURES]
    if any(
        m["success_curve"]["iterations"] or m["partial_success_curves"] for m in summary["methods"].values()
    ):
        _success_curves(summary, out_dir / "success_curves.png")
        figures.append(str(out_dir / "success_curves.png"))
    if summary["disturbances"]:
        _heatmaps(summary, out_dir / "disturbance.png")
        figures.append(str(out_dir / "disturbance.png"))
    if summary.get("tracking"):
        _tracking_bars(summary, out_dir / "tracking.png")
        figures.append(str(out_dir / "tracking.png"))
    summary["figures"] = figures
    tmp = out_dir / "summary.json.tmp"
    tmp.write_text(json.dumps(_finite(summary), indent=2) + "\n")
    os.replace(tmp, out_dir / "summary.json")
    return summary


def _finite(x: Any) -> Any:
    """JSON has no NaN: non-finite floats become null."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    return x
