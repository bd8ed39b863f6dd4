"""Evaluate a checkpoint: success rate and the motion metrics of paper Sec. V-B, deterministic policy.

CHECKPOINT is a run's `checkpoints/*.pt`, a run directory (its latest checkpoint) or a zoo policy file.
`--json` prints one JSON object with `success_rate`, `keyframe_orientation_error`, `rotation_rate`,
`cross_axis_error`, `total_rotation` and more.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from jobs.cli import UsageError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", help="checkpoint file, run directory or zoo policy")
    parser.add_argument("--episodes", type=int, default=100, help="episodes to run (default 100)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the initial states (default 0)")
    parser.add_argument(
        "--threads", type=int, help="torch threads (default: $MHIT_TORCH_THREADS or all cores)"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    import os

    os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")
    if args.episodes <= 0:
        raise UsageError(f"--episodes must be a positive integer, got {args.episodes}")
    if args.threads is not None and args.threads <= 0:
        raise UsageError(f"--threads must be a positive integer, got {args.threads}")
    if not Path(args.checkpoint).exists():
        raise UsageError(f"no such checkpoint: {args.checkpoint}")
    from mhit_core.evaluation.evaluate import evaluate_checkpoint

    try:
        res = evaluate_checkpoint(
            args.checkpoint, episodes=args.episodes, seed=args.seed, threads=args.threads
        )
    except (FileNotFoundError, ValueError, KeyError) as exc:
        raise UsageError(f"{args.checkpoint}: {exc}") from None
    if args.json:
        print(json.dumps(res))
        return 0
    width = max(len(k) for k in res)
    for k, v in res.items():
        if isinstance(v, float):
            v = f"{v:.4f}"
        print(f"{k.ljust(width)}  {v}")
    return 0
