"""The model zoo (issue 3 item 6): trained policies a new user can evaluate and view at once.

`zoo/<motion>/` holds `policy.pt` (actor and critic weights with their observation normalisers, the config;
no optimizer, no RNG), `config.json` and `eval.json`, the evaluation recorded when the entry was added
(`episodes`, `seed`, `success_rate` and the motion metrics). `mhit eval zoo/<motion>/policy.pt --episodes N
--seed S` reproduces `eval.json` exactly: the evaluation is deterministic (mean action, seeded initial states).

    python -m mhit_core.training.zoo RUN_DIR_OR_CHECKPOINT [--zoo zoo] [--episodes 100] [--min-success 0.9]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from mhit_core.training.checkpoints import export_policy, load_checkpoint


def add_to_zoo(
    source: str | Path,
    zoo: str | Path = "zoo",
    episodes: int = 100,
    seed: int = 0,
    min_success: float = 0.9,
    note: str = "",
) -> dict[str, Any]:
    """Evaluate `source`; if it meets `min_success`, write it as `zoo/<motion>/` (or `<motion>-<method>`)."""
    from mhit_core.evaluation.evaluate import evaluate_checkpoint

    ckpt = load_checkpoint(source)
    cfg = ckpt["config"]
    name = cfg["motion"] if cfg["method"] == "srb" else f"{cfg['motion']}-{cfg['method']}"
    res = evaluate_checkpoint(str(source), episodes=episodes, seed=seed)
    if res["success_rate"] < min_success:
        raise ValueError(f"{source}: success rate {res['success_rate']:.2f} < {min_success}; not added")
    dst = Path(zoo) / name
    dst.mkdir(parents=True, exist_ok=True)
    export_policy(ckpt, dst / "policy.pt", extra={"source": str(source), "note": note})
    (dst / "config.json").write_text(json.dumps(cfg, indent=2) + "\n")
    res = {k: v for k, v in res.items() if k != "checkpoint"}
    res["command"] = f"mhit eval zoo/{name}/policy.pt --episodes {episodes} --seed {seed} --json"
    (dst / "eval.json").write_text(json.dumps(res, indent=2) + "\n")
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mhit_core.training.zoo", description=__doc__)
    p.add_argument("source")
    p.add_argument("--zoo", default="zoo")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--min-success", type=float, default=0.9)
    p.add_argument("--note", default="")
    a = p.parse_args(argv)
    try:
        res = add_to_zoo(a.source, a.zoo, a.episodes, a.seed, a.min_success, a.note)
    except ValueError as exc:
        sys.stderr.write(f"zoo: {exc}\n")
        return 1
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
