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
    BALLISTIC_DISTURBANCE_FORCES,
    BALLISTIC_DISTURBANCE_TORQUES,
    Z_ONLY,
    ContactPlan,
    Interval,
    Keyframe,
    Motion,
    StepContext,
    SuccessConfig,
    cached_rows,
    quad_bezier_feet,
    uniform,
)
from mhit_core.rewards import FlipRewards, RewardInputs, flip_terms
from mhit_core.srb.dynamics import mv_add, so3_exp
from mhit_core.state import BodyInit


@dataclass
class MidStart:
    """Training restarts just before the landing (a start-state distribution, not a reference motion).

    Why: a flip's episode ends in trunk contact within a few steps of a failed touch-down, so the stance GRF
    outputs at touch-down get a few hundred samples per iteration, and until they can catch the body the
    cheapest way to delay the crash is to fly higher (docs/results.md). A fraction of training episodes
    therefore starts in the last part of the flight, `window` seconds around the end of the "(air)" gate,
    the body `remaining` rad short of its final orientation about the motion axis (rotated back from upright),
    turning at `rate` rad/s about the axis, at `height` m with vertical velocity `vz` and horizontal velocity
    within `vxy`. The rewards, plan and termination are unchanged; these episodes are never counted in the
    success, return or length statistics, and evaluation always starts standing at t = 0.
    """

    # "window": the box below (start time, orientation, height and velocities drawn independently);
    # "arrival": a ballistic arc drawn by its touch-down instead (the `arrive_*` fields), so every restart is a
    # flight that reaches the ground at a drawn time, sink rate, spin and orientation error, as the policy's own
    # flights do; an independent box makes many restarts that no landing can save (docs/motions.md)
    mode: str = "window"
    window: tuple[float, float] = (-0.15, 0.35)  # s, start times relative to the end of the air gate
    remaining: tuple[float, float] = (-0.2, 1.2)  # rad short of upright about alpha at the start
    rate: tuple[float, float] = (3.0, 10.0)  # rad/s about alpha (both modes)
    height: tuple[float, float] = (0.4, 1.3)  # m, base height
    vz: tuple[float, float] = (-4.5, 0.5)  # m/s
    vxy: float = 0.5  # m/s, half-width per horizontal axis (both modes)
    arrive_window: tuple[float, float] = (
        0.0,
        0.45,
    )  # s, touch-down times relative to the end of the air gate
    arrive_lead: tuple[float, float] = (0.05, 0.35)  # s, the restart comes this long before the touch-down
    arrive_vz: tuple[float, float] = (-4.5, -1.0)  # m/s, vertical velocity at the touch-down
    arrive_error: tuple[float, float] = (-0.3, 0.3)  # rad about alpha at the touch-down (+: past upright)
    arrive_height: float = 0.32  # m, base height at the touch-down (legs about extended)

    def __post_init__(self) -> None:
        if self.mode not in ("window", "arrival"):
            raise ValueError(f"mid_start.mode must be 'window' or 'arrival', got {self.mode!r}")


def _flip_success(min_rotation: float, max_rotation: float | None = None) -> SuccessConfig:
    return SuccessConfig(
        min_rotation=min_rotation,
        max_rotation=max_rotation,
        upright_cos=0.9,
        final_height=0.3,
        height_tol=0.1,
    )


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
    grf_scale: tuple[float, float, float] = (50.0, 50.0, 100.0)  # N per unit stance action (actions.py)
    disturbance_forces: tuple[float, ...] = BALLISTIC_DISTURBANCE_FORCES  # the disturbance grid (Motion)
    disturbance_torques: tuple[float, ...] = BALLISTIC_DISTURBANCE_TORQUES
    mid_start: MidStart = field(default_factory=MidStart)
    train_mid_starts: float = 0.3  # fraction of training resets that are MidStart restarts (0: none)
    train_hold_s: float = 1.0  # s of landing the trainer appends to each episode (Motion.train_hold_s)
    train_settle_s: float | None = 1.7  # s; from here on a training episode ends when not settled (Motion)
    train_flight_grace_s: float | None = 0.4  # s of unplanned flight ending a training episode (Motion)
    train_entropy_coef: float = 0.0025  # PPO entropy coefficient unless the run sets one (Motion)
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

    def mid_start_state(
        self, n: int, control_dt: float, device: torch.device | str, generator: torch.Generator
    ) -> tuple[torch.Tensor, BodyInit]:
        m = self.mid_start if isinstance(self.mid_start, MidStart) else MidStart(**self.mid_start)

        def u(lo_hi: tuple[float, float], shape: tuple[int, ...] = (n,)) -> torch.Tensor:
            return uniform(lo_hi, shape, generator, device)

        a1 = self.air_interval()[1]
        axis = torch.tensor(self.axis, dtype=torch.float32, device=device)
        rate = u(m.rate)
        pos = torch.zeros(n, 3, device=device)
        lin = torch.zeros(n, 3, device=device)
        lin[:, :2] = u((-m.vxy, m.vxy), (n, 2))
        if m.mode == "arrival":
            # back along the arc from the touch-down: z(T) = arrive_height, vz(T) = arrive_vz
            g = 9.81
            lead = u(m.arrive_lead)
            t0 = a1 + u(m.arrive_window) - lead
            v_td = u(m.arrive_vz)
            pos[:, 2] = m.arrive_height - v_td * lead - 0.5 * g * lead * lead
            lin[:, 2] = v_td + g * lead
            remaining = rate * lead - u(m.arrive_error)
        else:
            t0 = u((a1 + m.window[0], a1 + m.window[1]))
            remaining = u(m.remaining)
            pos[:, 2] = u(m.height)
            lin[:, 2] = u(m.vz)
        steps = (t0 / control_dt).round().long().clamp(1, int(round(self.duration / control_dt)) - 2)
        rot = so3_exp(-remaining[:, None] * axis)
        return steps, BodyInit(pos=pos, rot=rot, lin_vel=lin, ang_vel=rate[:, None] * axis)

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


def _arrivals() -> MidStart:
    return MidStart(mode="arrival")


def backflip(**overrides) -> Flip:
    kw: dict = dict(mid_start=_arrivals())
    kw.update(overrides)
    return Flip(name="backflip", **kw)


def sideflip(**overrides) -> Flip:
    kw = dict(
        air=((0.15, 0.7), (0.30, 0.85), (0.15, 0.7), (0.30, 0.85)),  # right legs first, then left
        axis=(1.0, 0.0, 0.0),
        mid_start=_arrivals(),
    )
    kw.update(overrides)
    return Flip(name="sideflip", **kw)


def yawspin(**overrides) -> Flip:
    kw = dict(
        air=((0.5, 0.9),) * 4,
        axis=(0.0, 0.0, 1.0),
        # A half turn: Table II caps the rewarded rate at u = 6 rad/s over a 0.4 s air phase (2.4 rad), so the
        # paper's yaw spin is a half turn, not a full one, within pi +- 0.5 (docs/motions.md).
        success_cfg=_flip_success(math.pi - 0.5, math.pi + 0.5),
        # Without an upper bound the SRB spun 2-3.6 turns from jumps 0.8-2 m high: training episodes end past the
        # half turn's band and after 0.15 s of flight beyond the plan's 0.4 s (an apex at most ~0.37 m above the
        # start instead of the flips' 0.4 s grace, ~0.8 m)
        train_max_rotation=math.pi + 0.5,
        train_flight_grace_s=0.15,
    )
    kw.update(overrides)
    return Flip(name="yawspin", **kw)
