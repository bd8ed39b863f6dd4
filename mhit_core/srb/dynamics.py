"""Single-rigid-body dynamics, paper Sec. III-A, Eq. 1, batched over environments in torch.

    sum_i f_i + m g = m dv/dt,            dp/dt = v
    sum_i r_i x f_i = I dw/dt + w x I w,   dR/dt = [w]x R,   I = R I_b R^T

`p`, `v` are the centre of mass (CoM). The rotational equation is integrated in its momentum form
d(I w)/dt = sum_i r_i x f_i (identical to Eq. 1: d(R I_b R^T w)/dt = I dw/dt + w x I w), so that a torque-free
body keeps its world angular momentum exactly; the orientation follows the exponential map R <- exp([w h]x) R
with the angular velocity taken at the middle of the step (second order: a free asymmetric body keeps its kinetic
energy to ~2e-5 over 2 s at h = 5 ms, tests/test_srb_dynamics.py) and is re-orthonormalised after every step.
Linear motion is semi-implicit Euler (v first, then p).

The 3x3 algebra is written out in components (`mv`, `mtv`, `mm`, `cross`) rather than with batched matmuls:
torch's bmm on thousands of 3x3 matrices is dominated by per-matrix overhead, and component expressions are
plain elementwise ops that `torch.compile` fuses into one loop (srb/sim.py can compile the whole substep).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

GRAVITY: tuple[float, float, float] = (0.0, 0.0, -9.81)


# --- 3x3 algebra in components (batched, environment index first) ----------------------------------------


def mv(r: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """R v for (..., 3, 3) and (..., 3)."""
    return r[..., :, 0] * v[..., 0:1] + r[..., :, 1] * v[..., 1:2] + r[..., :, 2] * v[..., 2:3]


def mtv(r: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """R^T v for (..., 3, 3) and (..., 3)."""
    return r[..., 0, :] * v[..., 0:1] + r[..., 1, :] * v[..., 1:2] + r[..., 2, :] * v[..., 2:3]


def mm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """A B for (..., 3, 3) matrices."""
    return a[..., :, 0:1] * b[..., 0:1, :] + a[..., :, 1:2] * b[..., 1:2, :] + a[..., :, 2:3] * b[..., 2:3, :]


def cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a x b for (..., 3)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim=-1)


def skew(v: torch.Tensor) -> torch.Tensor:
    """[v]x for (..., 3) -> (..., 3, 3), so that skew(a) @ b = a x b."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*v.shape[:-1], 3, 3)


def so3_exp(phi: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula exp([phi]x) for rotation vectors (..., 3): exact for any angle, safe at zero."""
    theta2 = (phi * phi).sum(-1, keepdim=True).unsqueeze(-1)  # (..., 1, 1)
    small = theta2 < 1e-8
    theta = torch.where(small, torch.ones_like(theta2), theta2).sqrt()
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / (theta * theta))
    k = skew(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device)
    return eye + a * k + b * mm(k, k)


def orthonormalize(rot: torch.Tensor) -> torch.Tensor:
    """Pull (..., 3, 3) near-rotations back onto SO(3): one Newton step of the polar decomposition,
    R <- R (3 I - R^T R) / 2, which squares the orthogonality error (~1e-7 after an exponential-map step)."""
    rtr = mm(rot.transpose(-1, -2), rot)
    return 1.5 * rot - 0.5 * mm(rot, rtr)


# --- the body ---------------------------------------------------------------------------------------------


@dataclass
class RigidBodyParams:
    """Lumped mass, CoM offset and inertia of the SRB (paper Sec. III-B-1: the composite of the standing robot).

    `com` is the CoM in the base (trunk) frame: the state the simulator reports is the trunk origin and the CoM
    sits at `com` from it (docs/architecture.md). `inertia` is about the CoM, in the base frame.
    """

    mass: float
    com: torch.Tensor  # (3,)
    inertia: torch.Tensor  # (3, 3)

    @classmethod
    def from_composite(
        cls, composite=None, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu"
    ) -> RigidBodyParams:
        """From `mhit_core.homotopy.nominal_composite()` (the one source of the composite values)."""
        if composite is None:
            from mhit_core.homotopy import nominal_composite

            composite = nominal_composite()
        return cls(
            mass=float(composite.mass),
            com=torch.as_tensor(composite.com, dtype=dtype, device=device),
            inertia=torch.as_tensor(composite.inertia, dtype=dtype, device=device),
        )

    def to(self, dtype: torch.dtype, device: torch.device | str) -> RigidBodyParams:
        return RigidBodyParams(self.mass, self.com.to(device, dtype), self.inertia.to(device, dtype))


def angular_velocity(rot: torch.Tensor, ang_mom: torch.Tensor, inertia_inv: torch.Tensor) -> torch.Tensor:
    """w = R I_b^-1 R^T L (world), with I_b^-1 a (3, 3) constant."""
    lb = mtv(rot, ang_mom)
    wb = (
        lb[..., 0:1] * inertia_inv[:, 0] + lb[..., 1:2] * inertia_inv[:, 1] + lb[..., 2:3] * inertia_inv[:, 2]
    )
    return mv(rot, wb)


def angular_momentum(rot: torch.Tensor, ang_vel: torch.Tensor, inertia: torch.Tensor) -> torch.Tensor:
    """L = R I_b R^T w (world)."""
    return angular_velocity(rot, ang_vel, inertia)


def rigid_body_step(
    com_pos: torch.Tensor,
    com_vel: torch.Tensor,
    rot: torch.Tensor,
    ang_mom: torch.Tensor,
    force: torch.Tensor,
    torque: torch.Tensor,
    mass: float,
    inertia_inv: torch.Tensor,
    gravity: torch.Tensor,
    dt: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of Eq. 1 under a total contact force (N, 3) and torque about the CoM (N, 3), world frame, held
    constant over the step; gravity is added here. Returns the new (com_pos, com_vel, rot, ang_mom)."""
    com_vel = com_vel + (force / mass + gravity) * dt
    com_pos = com_pos + com_vel * dt
    ang_mom = ang_mom + torque * dt
    w0 = angular_velocity(rot, ang_mom, inertia_inv)
    r_half = mm(so3_exp(w0 * (0.5 * dt)), rot)
    w_half = angular_velocity(r_half, ang_mom, inertia_inv)
    rot = orthonormalize(mm(so3_exp(w_half * dt), rot))
    return com_pos, com_vel, rot, ang_mom


def contact_wrench(
    com_pos: torch.Tensor, points: torch.Tensor, forces: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Point forces (N, K, 3) at points (N, K, 3): total force and total torque sum_i r_i x f_i about the CoM."""
    r = points - com_pos.unsqueeze(-2)
    return forces.sum(-2), cross(r, forces).sum(-2)


class RigidBody:
    """Eq. 1 for N bodies sharing one parameter set; a thin stateful wrapper used by tests and tools."""

    def __init__(self, params: RigidBodyParams, gravity: tuple[float, float, float] = GRAVITY) -> None:
        self.params = params
        self.mass = float(params.mass)
        self.inertia = params.inertia
        self.inertia_inv = torch.linalg.inv(params.inertia)
        self.com = params.com
        self.gravity = torch.as_tensor(gravity, dtype=params.inertia.dtype, device=params.inertia.device)

    def angular_velocity(self, rot: torch.Tensor, ang_mom: torch.Tensor) -> torch.Tensor:
        return angular_velocity(rot, ang_mom, self.inertia_inv)

    def angular_momentum(self, rot: torch.Tensor, ang_vel: torch.Tensor) -> torch.Tensor:
        return angular_momentum(rot, ang_vel, self.inertia)

    def kinetic_energy(self, com_vel: torch.Tensor, rot: torch.Tensor, ang_mom: torch.Tensor) -> torch.Tensor:
        w = self.angular_velocity(rot, ang_mom)
        return 0.5 * self.mass * (com_vel * com_vel).sum(-1) + 0.5 * (w * ang_mom).sum(-1)

    def step(self, com_pos, com_vel, rot, ang_mom, force, torque, dt: float):
        return rigid_body_step(
            com_pos, com_vel, rot, ang_mom, force, torque, self.mass, self.inertia_inv, self.gravity, dt
        )
