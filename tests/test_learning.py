"""A CI-sized learning test that can fail (issue 3): SRB trot from a random policy must improve.

30 PPO iterations of 64 environments x 1 s (3,200 samples each) with the paper's 8 epochs, one torch thread:
about 1-2 minutes on the 2-core CI machine. A random policy falls within ~0.3 s; the learning signal is the
mean return of the episodes that ended, which must grow by at least 40% from the first three iterations to the
last three (seed 0 gives about +80%), and the mean episode length must grow too (the trot stays up longer).
A broken gradient, a sign error in the advantages, or observations that carry no information all fail it.
"""

import json

import pytest

from mhit_core.training.config import TrainConfig, apply_overrides
from mhit_core.training.runner import Trainer

MARGIN = 1.4


@pytest.mark.slow
def test_srb_trot_return_improves(tmp_path):
    cfg = apply_overrides(
        TrainConfig(),
        {"motion": "trot", "method": "srb", "seed": 0, "iterations": 30, "num_envs": 64, "rollout_s": 1.0,
         "threads": 1, "checkpoint_every": 1000},
    )  # fmt: skip
    assert Trainer(cfg, tmp_path, progress=False, evaluate=False).run() == 0
    rows = [json.loads(line)["metrics"] for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 30

    def mean(key, part):
        vals = [r[key] for r in part]
        return sum(vals) / len(vals)

    first, last = rows[:3], rows[-3:]
    r0, r1 = mean("return", first), mean("return", last)
    l0, l1 = mean("episode_length", first), mean("episode_length", last)
    assert r1 >= MARGIN * r0, f"mean return {r0:.2f} -> {r1:.2f}: less than x{MARGIN}"
    assert l1 > l0, f"episode length {l0:.1f} -> {l1:.1f} did not grow"
    assert all(r["nonfinite_resets"] == 0 for r in rows)
