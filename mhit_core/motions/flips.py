"""Flips (paper Sec. III-B-2, Table I): 2 s of takeoff, air and landing; swing Bezier through the current foot,
(0, 0, -0.2) and (0, 0, -0.3) in the local frame (base frame, relative to the leg's shoulder).

Rotation axes alpha (Table II) in this project's world frame (x forward, y left, z up): a backflip turns nose-up,
which is a negative rotation about +y, so alpha = -y (the paper's "y" for its backflip); the sideflip lifts the
left side first (right legs take off first), a positive rotation about +x, alpha = +x; the yaw spin turns
counter-clockwise seen from above, alpha = +z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from mhit_core.motions.base import (
    Z_ONLY,
    ContactPlan,
    Interval,
    Keyframe,
    Motion,
    StepContext,
    SuccessConfig,
    cached_rows,
    quad_bezier_feet,
)
from mhit_core.rewards import FlipRewards, RewardInputs, flip_terms
from mhit_core.srb.dynamics import mv_add


def _flip_success(min_rotation: float) -> SuccessConfig:
    return SuccessConfig(min_rotation=min_rotation, upright_cos=0.9, final_height=0.3, height_tol=0.1)


@dataclass
class Flip(Motion):
    """A flip: per-foot air intervals (Table I); stance everywhere else in [0, duration)."""

    name: str = "backflip"
    kind: str = "flip"
    duration: float = 2.0
    air: tuple[Interval, Interval, Interval, Interval] = (
        (0.15, 0.7),
        (0.15, 0.7),
        (0.30, 0.85),
        (0.30, 0.85),
    )
    axis: tuple[float, float, float] = (0.0, -1.0, 0.0)
    tuck: tuple[float, float, float] = (0.0, 0.0, -0.2)  # m, middle control point, local (shoulder) frame
    extend: tuple[float, float, float] = (0.0, 0.0, -0.3)  # m, end control point, local (shoulder) frame
    # How Table II's "(air)" and "(landing)" gates read the plan (docs/motions.md, "Flip gates"):
    # "flight": takeoff until the last lift-off, air while every foot is planned in the air, landing from the
    #           first touch-down (backflip: takeoff [0, 0.3), air [0.3, 0.7), landing [0.7, 2));
    # "swing":  air from the first lift-off to the last touch-down, landing after it ([0.15, 0.85), [0.85, 2)).
    # The two agree for the yaw spin, whose legs lift and land together.
    gate: str = "flight"
    rewards: FlipRewards = field(default_factory=FlipRewards)
    success_cfg: SuccessConfig = field(default_factory=lambda: _flip_success(2 * math.pi - 0.5))

    def contact_plan(self) -> ContactPlan:
        ivs = tuple(((0.0, s), (e, self.duration)) for s, e in self.air)
        return ContactPlan(stance=ivs, duration=self.duration, periodic=False)

    def __post_init__(self) -> None:
        if self.gate not in ("flight", "swing"):
            raise ValueError(f"gate must be 'flight' or 'swing', got {self.gate!r}")

    def air_interval(self) -> Interval:
        """The "(air)" gate of Table II, by `gate`: all feet in the air, or any foot in the air."""
        if self.gate == "flight":
            return (max(s for s, _ in self.air), min(e for _, e in self.air))
        return (min(s for s, _ in self.air), max(e for _, e in self.air))

    def gates(self, t_mid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """air: the `air_interval`; landing: from its end (flight: the first touch-down) to the end."""
        a0, a1 = self.air_interval()
        return (t_mid >= a0) & (t_mid < a1), t_mid >= a1

    def keyframes(self) -> list[Keyframe]:
        a0, a1 = self.air_interval()
        h = self.rewards.height
        return [
            Keyframe("takeoff", 0.0, a0, (0.0, 0.0, h)),
            Keyframe("air", a0, a1, (0.0, 0.0, h)),
            Keyframe("landing", a1, self.duration, (0.0, 0.0, h), rot_mask=Z_ONLY),
        ]

    def nominal_swing(self, ctx: StepContext, shoulders_b: torch.Tensor, nominal_feet_b: torch.Tensor):
        s = ctx.state
        tuck, extend = cached_rows(
            self, "_swing_tensors", (self.tuck, self.extend), shoulders_b.dtype, shoulders_b.device
        )
        p1 = shoulders_b + tuck
        p2 = shoulders_b + extend
        local = quad_bezier_feet(ctx.liftoff_base, p1, p2, ctx.swing_s)
        return mv_add(s.rot, local, s.pos)

    def reward_terms(self, inp: RewardInputs):
        return flip_terms(inp, self.rewards)


def backflip(**overrides) -> Flip:
    return Flip(name="backflip", **overrides)


def sideflip(**overrides) -> Flip:
    kw = dict(
        air=((0.15, 0.7), (0.30, 0.85), (0.15, 0.7), (0.30, 0.85)),  # right legs first, then left
        axis=(1.0, 0.0, 0.0),
    )
    kw.update(overrides)
    return Flip(name="sideflip", **kw)


def yawspin(**overrides) -> Flip:
    kw = dict(
        air=((0.5, 0.9),) * 4,
        axis=(0.0, 0.0, 1.0),
        # A half turn: Table II caps the rewarded rate at u = 6 rad/s over a 0.4 s air phase (2.4 rad), so the
        # paper's yaw spin is a half turn, not a full one (docs/motions.md).
        success_cfg=_flip_success(math.pi - 0.5),
    )
    kw.update(overrides)
    return Flip(name="yawspin", **kw)
