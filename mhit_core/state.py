"""What a physics backend (SRB or full body) exchanges with the motion task.

Both backends speak these types, so one `MotionEnv` and one policy drive either (paper Sec. IV-B: "the
controller maintains the structure described in Sec. III-B"). All tensors are batched, environment first.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch


@dataclass
class BodyInit:
    """Initial base state for the environments being reset; feet start at their nominal stance points."""

    pos: torch.Tensor  # (n, 3) base origin, world
    rot: torch.Tensor  # (n, 3, 3) base -> world
    lin_vel: torch.Tensor  # (n, 3) world
    ang_vel: torch.Tensor  # (n, 3) world


@dataclass
class LegCommand:
    """One control period's command, produced by the task from the policy's action."""

    stance: torch.Tensor  # (N, 4) bool: the contact plan says stance
    grf: torch.Tensor  # (N, 4, 3) world-frame force the ground/wall exerts on each foot (before the cone)
    foot_target: torch.Tensor  # (N, 4, 3) world-frame swing target (ignored for stance feet)


@dataclass
class BodyState:
    """The state the task reads to build observations, rewards and success."""

    pos: torch.Tensor  # (N, 3) base origin, world
    rot: torch.Tensor  # (N, 3, 3) base -> world
    lin_vel: torch.Tensor  # (N, 3) world
    ang_vel: torch.Tensor  # (N, 3) world
    feet: torch.Tensor  # (N, 4, 3) foot centres, world
    contact: torch.Tensor  # (N, 4) bool
    grf: torch.Tensor  # (N, 4, 3) GRF actually applied (after cone and bound), world
    trunk_contact: torch.Tensor  # (N,) bool: a non-foot geom touches floor, wall or platform
    nonfinite: torch.Tensor  # (N,) bool: the backend found a non-finite state and reset this env this step
    proprio: torch.Tensor | None = None  # (N, 36) joint pos, vel, torque command (full body only)


class Backend(Protocol):
    num_envs: int
    device: torch.device
    control_dt: float

    def reset(
        self,
        ids: torch.Tensor,
        init: BodyInit,
        joints: torch.Tensor | None = None,
        joint_vel: torch.Tensor | None = None,
    ) -> None:
        """Start copies `ids` at the base state `init`; `joints`/`joint_vel` (n, 12) set the legs of a backend
        that has them (IT's reference state initialisation) and are an error for one that does not."""
        ...

    def step(self, cmd: LegCommand) -> None: ...

    def state(self) -> BodyState: ...
