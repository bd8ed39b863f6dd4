"""Write the comparison of a sweep (paper Fig. 4): PNG figures and summary.json, in DIR/report/ by default.

Examples:
  mhit report sweeps/bf                    # figures + sweeps/bf/report/summary.json
  mhit report sweeps/bf --json             # ... and print the summary on stdout
  mhit report sweeps/bf --smoothing 10 --converged-mode stays

Definitions (converged iteration, final-mean window, normalized return, max-min, best seed) are those of
mhit_core.evaluation.comparison and docs/evaluation.md; the flags below change their open choices.
"""

from __future__ import annotations

import argparse
import json

from jobs.cli import UsageError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mhit_core.evaluation.comparison import DEFAULT

    parser.add_argument("dir", metavar="DIR", help="sweep directory (or a directory of <method>/seed_S runs)")
    parser.add_argument("--out", help="where to write the figures and summary.json (default DIR/report)")
    parser.add_argument("--json", action="store_true", help="print summary.json on stdout")
    parser.add_argument(
        "--final-window-fraction",
        type=float,
        default=DEFAULT.final_window_fraction,
        help=f"share of a run's last iterations in its final mean (default {DEFAULT.final_window_fraction})",
    )
    parser.add_argument(
        "--final-window-min",
        type=int,
        default=DEFAULT.final_window_min,
        help=f"at least this many iterations in the final mean (default {DEFAULT.final_window_min})",
    )
    parser.add_argument(
        "--smoothing",
        type=int,
        default=DEFAULT.smoothing,
        help=f"trailing moving average before the 99%% test (default {DEFAULT.smoothing}: raw returns)",
    )
    parser.add_argument(
        "--converged-mode",
        default=DEFAULT.converged_mode,
        help="first: first iteration reaching 99%% (paper, default); stays: first one never to fall back",
    )
    parser.add_argument("--return-key", default=DEFAULT.return_key, help="metrics.jsonl key of the return")
    parser.add_argument(
        "--include-unfinished",
        action="store_true",
        help="count runs that have not finished (running, stopped to resume, failed) in the means and bands",
    )
    parser.add_argument(
        "--tracking",
        action="store_true",
        help="trot: add the velocity-tracking RMSE (1.0 m/s, 0.3 rad/s) of each best seed on the full body",
    )
    parser.add_argument(
        "--tracking-duration", type=float, default=10.0, help="seconds of trotting (default 10)"
    )
    parser.add_argument("--tracking-transient", type=float, default=2.0, help="seconds skipped (default 2)")
    parser.add_argument("--tracking-envs", type=int, default=16, help="environments (default 16)")


def run(args: argparse.Namespace) -> int:
    from mhit_core.evaluation.comparison import ComparisonConfig

    cfg = ComparisonConfig(
        return_key=args.return_key,
        final_window_fraction=args.final_window_fraction,
        final_window_min=args.final_window_min,
        smoothing=args.smoothing,
        converged_mode=args.converged_mode,
        include_unfinished=args.include_unfinished,
    )
    try:
        cfg.validate()
    except ValueError as exc:
        raise UsageError(str(exc)) from None

    tc = None
    if args.tracking:
        from mhit_core.evaluation.tracking import TrackingConfig

        tc = TrackingConfig(
            duration_s=args.tracking_duration,
            transient_s=args.tracking_transient,
            num_envs=args.tracking_envs,
        )
        try:
            tc.validate()
        except ValueError as exc:
            raise UsageError(f"--tracking-*: {exc}") from None

    from mhit_core.evaluation.report import ReportError, _finite, write_report

    try:
        summary = write_report(args.dir, args.out, cfg, tracking=tc)
    except ReportError as exc:
        raise UsageError(str(exc)) from None
    if args.json:
        print(json.dumps(_finite(summary), indent=2))
    else:
        for m, s in summary["methods"].items():
            ci, nr = s["converged_iteration"], s["normalized_return"]

            def f(x: float | None, fmt: str) -> str:
                return "-" if x is None else format(x, fmt)

            counted = sum(r["in_aggregates"] for r in s["runs"])
            runs = f"{len(s['runs'])}" + (f" ({counted} finished)" if counted != len(s["runs"]) else "")
            print(
                f"{m:8s} runs {runs}  converged it {f(ci['mean'], '.1f')} "
                f"[{f(ci['min'], '.0f')}, {f(ci['max'], '.0f')}]  normalized return {f(nr['mean'], '.3f')} "
                f"(max-min {f(nr['max_min'], '.3f')})  best seed {s['best_seed']}"
            )
        for m, t in (summary.get("tracking") or {}).items():
            print(
                f"{m:8s} seed {t['seed']} tracking on the full body: velocity RMSE {t['velocity_rmse']} m/s, "
                f"yaw-rate RMSE {t['yaw_rate_rmse']} rad/s ({t['falls']}/{t['envs']} fell)"
            )
        for e in summary["errors"]:
            print(f"{e['method']:8s} seed {e['seed']}: {e['message']}")
        for u in summary["unfinished"]:
            where = "in" if cfg.include_unfinished else "not in"
            print(
                f"{u['method']:8s} seed {u['seed']}: {u['state']} at iteration {u['iterations_done']} ({where} the means)"
            )
        print("wrote " + ", ".join(summary["figures"]))
    return 0
