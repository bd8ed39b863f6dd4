"""Helpers for the full-body backend's tests (tests/test_sim2real.py, tests/test_base_state.py).

No tests here; those modules import these helpers.
"""

from __future__ import annotations

import torch

from mhit_core.fullbody.sim import FullBodyConfig, FullBodySim
from mhit_core.state import LegCommand


def mild_commands(n: int, steps: int, seed: int = 0) -> list[LegCommand]:
    """Mild random commands: random stance masks, forces around m g / 4, swing targets near the home feet."""
    g = torch.Generator().manual_seed(seed)
    feet = FullBodySim(FullBodyConfig(num_envs=n, threads=1)).state().feet
    out = []
    for _ in range(steps):
        stance = torch.rand(n, 4, generator=g) < 0.7
        grf = torch.tensor([0.0, 0.0, 31.0]) + (torch.rand(n, 4, 3, generator=g) - 0.5) * 20.0
        target = feet + (torch.rand(n, 4, 3, generator=g) - 0.5) * 0.1
        out.append(LegCommand(stance, grf, target))
    return out
