"""The observation layout shared by the SRB and the full-body environment (paper Sec. III-B-4, docs/architecture.md).

`policy` (30): gravity in the base frame (3), base linear velocity in the base frame (3), base angular velocity in
the base frame (3), the four feet relative to the base in the base frame (12, FR FL RR RL), contact states (4),
sin and cos of 2 pi phase (2), command (3: vx, vy, yaw rate; zeros for non-gait motions).
`critic` (49): the policy group with true values, then privileged extras: base position (3, world), the rotation
matrix row-major (9), the contact plan of the coming step (4), the keyframe target position minus the base
position (3, world). `proprio` (36, full body only): joint positions, velocities, torque commands.

The named slices below are the contract for the estimator (which replaces `lin_vel_b` and `contact`) and for export.
"""

from __future__ import annotations

import math

import torch

from mhit_core.srb.dynamics import mtv, mtv_rel
from mhit_core.state import BodyState

POLICY_LAYOUT: tuple[tuple[str, int], ...] = (
    ("gravity_b", 3),
    ("lin_vel_b", 3),
    ("ang_vel_b", 3),
    ("feet_b", 12),
    ("contact", 4),
    ("phase", 2),
    ("command", 3),
)
PRIVILEGED_LAYOUT: tuple[tuple[str, int], ...] = (
    ("pos", 3),
    ("rot", 9),
    ("plan_stance", 4),
    ("target_pos_err", 3),
)
PROPRIO_DIM = 36


def _slices(layout: tuple[tuple[str, int], ...], start: int = 0) -> dict[str, slice]:
    out, i = {}, start
    for name, n in layout:
        out[name] = slice(i, i + n)
        i += n
    return out


POLICY_SLICES: dict[str, slice] = _slices(POLICY_LAYOUT)
POLICY_DIM: int = sum(n for _, n in POLICY_LAYOUT)  # 30
CRITIC_SLICES: dict[str, slice] = {**POLICY_SLICES, **_slices(PRIVILEGED_LAYOUT, POLICY_DIM)}
CRITIC_DIM: int = POLICY_DIM + sum(n for _, n in PRIVILEGED_LAYOUT)  # 49


def policy_obs(
    state: BodyState,
    phase: torch.Tensor,
    command: torch.Tensor,
    lin_vel: torch.Tensor | None = None,
    contact: torch.Tensor | None = None,
) -> torch.Tensor:
    """The 30-number policy group. `lin_vel` (world) and `contact` (N, 4, float or bool) override the true values
    (the full-body estimator's outputs); by default the true state is used (paper: privileged in the SRB)."""
    rot = state.rot
    n = rot.shape[0]
    gravity_b = -rot[:, 2, :]  # R^T (0, 0, -1)
    v = state.lin_vel if lin_vel is None else lin_vel
    lin_b = mtv(rot, v)
    ang_b = mtv(rot, state.ang_vel)
    feet_b = mtv_rel(rot, state.feet, state.pos).reshape(n, 12)
    c = (state.contact if contact is None else contact).to(rot.dtype)
    ang = 2.0 * math.pi * phase
    ph = torch.stack([torch.sin(ang), torch.cos(ang)], dim=-1).to(rot.dtype)
    return torch.cat([gravity_b, lin_b, ang_b, feet_b, c, ph, command.to(rot.dtype)], dim=-1)


def critic_obs(
    policy: torch.Tensor, state: BodyState, plan_stance: torch.Tensor, target_pos: torch.Tensor
) -> torch.Tensor:
    """The 49-number critic group: the (true-valued) policy group plus the privileged extras."""
    n = policy.shape[0]
    dt = policy.dtype
    return torch.cat(
        [
            policy,
            state.pos.to(dt),
            state.rot.reshape(n, 9).to(dt),
            plan_stance.to(dt),
            (target_pos - state.pos).to(dt),
        ],
        dim=-1,
    )


def split(obs: torch.Tensor, slices: dict[str, slice] = POLICY_SLICES) -> dict[str, torch.Tensor]:
    """Name the parts of an observation tensor (..., D)."""
    return {k: obs[..., s] for k, s in slices.items()}
