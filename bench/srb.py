"""SRB environment steps per second at N = 100, 1,024, 4,096, and where a training iteration's time goes.

Steps/s: `MotionEnv.step` alone with random actions under `torch.inference_mode`, after a warm-up, N env-steps
per call; the ratio printed is against the target of 1,000,000 env-steps/s at N = 4,096 (issue 3) and against
the N = 100 figure of the same run (how well the batch vectorises). The iteration split runs real PPO
iterations of the paper's batch (100 envs x 4 s) and reports the shares spent in the environment, in the
rest of the rollout (policy sampling, storage) and in the PPO update.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

TARGET = 1_000_000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--motion", default="backflip", help="motion to step (default backflip)")
    parser.add_argument("--sizes", default="100,1024,4096", help="comma-separated N (default 100,1024,4096)")
    parser.add_argument("--seconds", type=float, default=2.0, help="seconds of stepping per N (default 2)")
    parser.add_argument("--iterations", type=int, default=2, help="PPO iterations for the split (default 2)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: all cores)")


def steps_per_second(motion: str, n: int, seconds: float) -> float:
    import torch

    from mhit_core.env import make_env

    env = make_env(motion, backend="srb", num_envs=n, device="cpu")
    na = int(getattr(env, "num_actions", 12))
    gen = torch.Generator().manual_seed(0)
    acts = [torch.randn(n, na, generator=gen).clamp(-1, 1) for _ in range(16)]
    with torch.inference_mode():
        for i in range(10):
            env.step(acts[i % 16])
        steps, t0 = 0, time.perf_counter()
        while True:
            env.step(acts[steps % 16])
            steps += 1
            if steps % 10 == 0 and time.perf_counter() - t0 >= seconds:
                break
        dt = time.perf_counter() - t0
    return steps * n / dt


def iteration_split(motion: str, iterations: int, threads: int) -> dict[str, float]:
    from mhit_core.training.config import TrainConfig
    from mhit_core.training.runner import Trainer

    cfg = TrainConfig(motion=motion, method="srb", iterations=iterations, threads=threads)
    with tempfile.TemporaryDirectory() as tmp:
        tr = Trainer(cfg, tmp, progress=False, evaluate=False)
        tr._setup()
        tr.alg.train_mode()
        tr.iteration(0)  # warm-up
        rows = [tr.iteration(i) for i in range(1, iterations + 1)]
    tot = sum(r["perf/collect_s"] + r["perf/learn_s"] for r in rows)
    env = sum(r["perf/env_s"] for r in rows)
    collect = sum(r["perf/collect_s"] for r in rows)
    learn = sum(r["perf/learn_s"] for r in rows)
    return {
        "iteration_s": tot / len(rows),
        "env_share": env / tot,
        "rollout_policy_share": (collect - env) / tot,
        "ppo_share": learn / tot,
        "samples_per_s": sum(r["perf/samples_per_s"] for r in rows) / len(rows),
    }


def run(args: argparse.Namespace) -> int:
    import torch

    os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")
    from mhit_core.training.runner import resolve_threads

    threads = resolve_threads(args.threads)
    torch.set_num_threads(threads)
    sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    sps = {n: steps_per_second(args.motion, n, args.seconds) for n in sizes}
    split = iteration_split(args.motion, max(1, args.iterations), threads)
    torch.set_num_threads(threads)
    base = sps.get(100) or next(iter(sps.values()))
    out = {
        "motion": args.motion,
        "threads": threads,
        "steps_per_s": {str(n): v for n, v in sps.items()},
        "ratio_vs_n100": {str(n): v / base for n, v in sps.items()},
        "target_steps_per_s_at_4096": TARGET,
        "ratio_vs_target_at_4096": (sps[4096] / TARGET) if 4096 in sps else None,
        "iteration": split,
    }
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"SRB env steps/s ({args.motion}, {out['threads']} threads, random actions):")
    for n, v in sps.items():
        print(f"  N = {n:>5}: {v:>12,.0f} env-steps/s   x{v / base:.2f} vs N=100")
    if 4096 in sps:
        print(f"  N = 4096 vs target {TARGET:,}: x{sps[4096] / TARGET:.2f}")
    print(
        f"PPO iteration (100 envs x 4 s): {split['iteration_s']:.2f} s; env {split['env_share']:.0%}, "
        f"rest of rollout {split['rollout_policy_share']:.0%}, PPO update {split['ppo_share']:.0%}"
    )
    return 0
