"""Print the planned lambda and physics timestep per iteration (paper Sec. IV-A).

`--json` prints a JSON list of {"iteration", "lam", "dt"}; without it, one line per lambda change.
"""

from __future__ import annotations

import argparse
import json

from jobs.cli import UsageError, add_overrides_argument
from mhit_core.names import METHODS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the plan as a JSON list")
    parser.add_argument(
        "--iterations",
        type=int,
        default=None,
        help="iterations to plan (default: the continuation phase plus one, so lambda = 1 shows)",
    )
    parser.add_argument("--method", default="mhit", help="method whose lambda plan to print (default mhit)")
    add_overrides_argument(parser, "override a schedule setting, e.g. schedule.continuation_iterations=600")


def run(args: argparse.Namespace) -> int:
    from mhit_core.training.config import ConfigError, TrainConfig, apply_overrides
    from mhit_core.training.schedule import plan

    if args.method not in METHODS:
        raise UsageError(f"unknown method {args.method!r} (choose from {', '.join(METHODS)})")
    bad = [o for o in args.overrides if not o.startswith(("schedule.", "env.timestep."))]
    if bad:
        raise UsageError(f"--set {bad[0]}: only schedule.* and env.timestep.* keys apply here")
    try:
        cfg = apply_overrides(TrainConfig(), args.overrides)
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    n = args.iterations if args.iterations is not None else cfg.schedule.continuation_iterations + 1
    if n <= 0:
        raise UsageError(f"--iterations must be a positive integer, got {n}")
    rows = plan(cfg.schedule, n, args.method, cfg.env.get("timestep"))
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"{'iterations':>13}  {'lambda':>8}  dt")
    start = 0
    for i, row in enumerate(rows):
        last = i == len(rows) - 1
        if last or rows[i + 1]["lam"] != row["lam"]:
            span = f"{start}-{i}" if i > start else f"{start}"
            lam = "-" if row["lam"] is None else f"{row['lam']:.4f}"
            dt = "-" if row["dt"] is None else f"{row['dt']:.6f}"
            print(f"{span:>13}  {lam:>8}  {dt}")
            start = i + 1
    return 0
