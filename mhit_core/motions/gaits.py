"""Gaits (paper Sec. III-B-2): periodic stance and swing of 0.2 s each, a quadratic Bezier swing through the current
foot, a Raibert-heuristic target and a midpoint 0.1 m up; commanded velocity (vx, vy, yaw rate) per environment.

The trot moves diagonal pairs together: FR + RL stand in [0, 0.2) of the 0.4 s cycle, FL + RR in [0.2, 0.4).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from mhit_core.motions.base import ContactPlan, Keyframe, Motion, StepContext, SuccessConfig, quad_bezier_feet
from mhit_core.rewards import GaitRewards, RewardInputs, gait_terms
from mhit_core.robot import go1


def _gait_success() -> SuccessConfig:
    return SuccessConfig(upright_cos=0.9, max_velocity_error=0.3, max_yaw_rate_error=0.3)


@dataclass
class Gait(Motion):
    """A periodic gait. `pairs[i]` = 0 or 1: which half of the cycle foot i stands in."""

    name: str = "trot"
    kind: str = "gait"
    duration: float = 4.0  # s, the episode length (the paper's 4 s rollouts)
    stance_time: float = 0.2  # s
    swing_time: float = 0.2  # s
    pairs: tuple[int, int, int, int] = (0, 1, 1, 0)  # FR, FL, RR, RL: trot = diagonal pairs
    clearance: float = 0.1  # m, apex height of the swing above the straight line between its ends
    raibert_gain: float = 0.03  # s, k in r = r_nom + T_st/2 v + k (v - v_cmd)
    vx_range: tuple[float, float] = (-1.0, 1.0)  # m/s, heading frame
    vy_range: tuple[float, float] = (-0.5, 0.5)  # m/s
    yaw_rate_range: tuple[float, float] = (-1.0, 1.0)  # rad/s
    zero_command_prob: float = 0.1  # share of environments commanded to stand still (trot in place)
    rewards: GaitRewards = field(default_factory=GaitRewards)
    success_cfg: SuccessConfig = field(default_factory=_gait_success)

    @property
    def period(self) -> float:
        return self.stance_time + self.swing_time

    @property
    def has_commands(self) -> bool:
        return True

    def contact_plan(self) -> ContactPlan:
        st, sw = self.stance_time, self.swing_time
        ivs = tuple(((0.0, st),) if p == 0 else ((sw, sw + st),) for p in self.pairs)
        return ContactPlan(stance=ivs, duration=st + sw, periodic=True)

    def phase_of(self, t: np.ndarray) -> np.ndarray:
        return np.mod(np.asarray(t) / self.period, 1.0)

    def keyframes(self) -> list[Keyframe]:
        return [
            Keyframe("gait", 0.0, self.period, (0.0, 0.0, self.rewards.height), rot_mask=(False, False, True))
        ]

    def sample_commands(self, n: int, device, generator: torch.Generator | None = None) -> torch.Tensor:
        lo = torch.tensor([self.vx_range[0], self.vy_range[0], self.yaw_rate_range[0]], device=device)
        hi = torch.tensor([self.vx_range[1], self.vy_range[1], self.yaw_rate_range[1]], device=device)
        u = torch.rand(n, 3, device=device, generator=generator)
        cmd = lo + (hi - lo) * u
        still = torch.rand(n, device=device, generator=generator) < self.zero_command_prob
        return torch.where(still.unsqueeze(-1), torch.zeros_like(cmd), cmd)

    def nominal_swing(self, ctx: StepContext, shoulders_b: torch.Tensor, nominal_feet_b: torch.Tensor):
        """Bezier from the lift-off point to the Raibert target on the ground, apex `clearance` above the chord.

        The Raibert target of each foot: its nominal stance point, turned by yaw_rate T_st / 2 and placed in the
        heading frame at the base, plus T_st / 2 v + k (v - v_cmd) in the horizontal plane; at foot-radius height.
        """
        s = ctx.state
        half = 0.5 * self.stance_time
        yaw_x, yaw_y = s.rot[:, 0, 0], s.rot[:, 1, 0]
        norm = torch.sqrt(yaw_x * yaw_x + yaw_y * yaw_y).clamp_min(1e-6)
        c, sn = (yaw_x / norm), (yaw_y / norm)
        turn = ctx.command[:, 2] * half
        ct, st = torch.cos(turn), torch.sin(turn)
        nx, ny = nominal_feet_b[:, 0], nominal_feet_b[:, 1]  # (4,)
        # nominal point turned by the commanded yaw over half a stance, then by the heading
        tx = ct.unsqueeze(-1) * nx - st.unsqueeze(-1) * ny
        ty = st.unsqueeze(-1) * nx + ct.unsqueeze(-1) * ny
        wx = c.unsqueeze(-1) * tx - sn.unsqueeze(-1) * ty
        wy = sn.unsqueeze(-1) * tx + c.unsqueeze(-1) * ty
        vcx = c * ctx.command[:, 0] - sn * ctx.command[:, 1]
        vcy = sn * ctx.command[:, 0] + c * ctx.command[:, 1]
        vx, vy = s.lin_vel[:, 0], s.lin_vel[:, 1]
        ox = half * vx + self.raibert_gain * (vx - vcx)
        oy = half * vy + self.raibert_gain * (vy - vcy)
        p2 = torch.stack(
            [
                s.pos[:, 0:1] + wx + ox.unsqueeze(-1),
                s.pos[:, 1:2] + wy + oy.unsqueeze(-1),
                torch.full_like(wx, go1.FOOT_RADIUS),
            ],
            dim=-1,
        )
        p0 = ctx.liftoff_world
        p1 = 0.5 * (p0 + p2)
        p1[..., 2] += 2.0 * self.clearance  # the curve's apex is half the control point's lift
        return quad_bezier_feet(p0, p1, p2, ctx.swing_s)

    def reward_terms(self, inp: RewardInputs):
        return gait_terms(inp, self.rewards)


def trot(**overrides) -> Gait:
    return Gait(name="trot", **overrides)


__all__ = ["Gait", "trot"]
