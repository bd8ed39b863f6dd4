"""Single-rigid-body dynamics, paper Sec. III-A, Eq. 1, batched over environments in torch.

    sum_i f_i + m g = m dv/dt,            dp/dt = v
    sum_i r_i x f_i = I dw/dt + w x I w,   dR/dt = [w]x R,   I = R I_b R^T

`p`, `v` are the centre of mass (CoM). The rotational equation is integrated in its momentum form
d(I w)/dt = sum_i r_i x f_i (identical to Eq. 1: d(R I_b R^T w)/dt = I dw/dt + w x I w), so that a torque-free
body keeps its world angular momentum exactly; the orientation follows the exponential map R <- R exp([w h]x)
with the body-frame angular velocity taken at the middle of the step (second order: a free asymmetric body keeps
its kinetic energy to ~2e-5 over 2 s at h = 10 ms, tests/test_srb_dynamics.py) and is re-orthonormalised.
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


def _rotate_many(r: torch.Tensor, v: torch.Tensor, transpose: bool) -> torch.Tensor:
    """R v (or R^T v) for one (N, 3, 3) per environment and points (N, K, 3): transposed to component-first
    contiguous tensors, where it is 9 fast elementwise ops, and back (3x faster than broadcasting views)."""
    n, k = v.shape[0], v.shape[1]
    vt = v.permute(2, 1, 0).contiguous()  # (3, K, N)
    rt = (r.permute(1, 2, 0) if transpose else r.permute(2, 1, 0)).contiguous()  # rt[j, i] = M[i, j]
    out = [torch.addcmul(torch.addcmul(rt[0, i] * vt[0], rt[1, i], vt[1]), rt[2, i], vt[2]) for i in range(3)]
    return torch.stack(out, 0).permute(2, 1, 0).reshape(n, k, 3)


def _rotate_t(r: torch.Tensor, vt: torch.Tensor, transpose: bool) -> torch.Tensor:
    """The 9 elementwise ops of `_rotate_many` on component-first points vt (3, K, N): (3, K, N)."""
    rt = (r.permute(1, 2, 0) if transpose else r.permute(2, 1, 0)).contiguous()
    out = [torch.addcmul(torch.addcmul(rt[0, i] * vt[0], rt[1, i], vt[1]), rt[2, i], vt[2]) for i in range(3)]
    return torch.stack(out, 0)


def mtv_rel(r: torch.Tensor, points: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
    """R^T (points - origin) for R (N, 3, 3), points (N, K, 3), origin (N, 3): the same values as
    `mtv(r.unsqueeze(1), points - origin.unsqueeze(1))`, with the subtraction done component-first (a broadcast
    over (N, 1, 3) costs ~100 us at N = 4,096, 10x the contiguous one). Returns an (N, K, 3) view."""
    vt = points.permute(2, 1, 0).contiguous() - origin.T.contiguous().unsqueeze(1)
    return _rotate_t(r, vt, transpose=True).permute(2, 1, 0)


def mv_add(r: torch.Tensor, v: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
    """origin + R v for R (N, 3, 3), points v (N, K, 3), origin (N, 3): the same values as
    `origin.unsqueeze(1) + mv(r.unsqueeze(1), v)`, added component-first. Returns an (N, K, 3) view."""
    vt = v.permute(2, 1, 0).contiguous()
    out = origin.T.contiguous().unsqueeze(1) + _rotate_t(r, vt, transpose=False)
    return out.permute(2, 1, 0)


def mv(r: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """R v for (..., 3, 3) and (..., 3); R of shape (N, 1, 3, 3) against points (N, K, 3) takes a fast path."""
    if r.dim() == 4 and r.shape[1] == 1 and v.dim() == 3 and v.shape[0] == r.shape[0]:
        return _rotate_many(r[:, 0], v, transpose=False)
    return r[..., :, 0] * v[..., 0:1] + r[..., :, 1] * v[..., 1:2] + r[..., :, 2] * v[..., 2:3]


def mtv(r: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """R^T v for (..., 3, 3) and (..., 3); the same fast path as `mv`."""
    if r.dim() == 4 and r.shape[1] == 1 and v.dim() == 3 and v.shape[0] == r.shape[0]:
        return _rotate_many(r[:, 0], v, transpose=True)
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


# --- component ("structure of arrays") kernels: the hot path -------------------------------------------
#
# A vector is a list of 3 tensors (its x, y, z components), a matrix a 3 x 3 nested list, each entry a
# contiguous tensor over environments (N,) or feet x environments (4, N). On a CPU, torch spends ~4 us per
# elementwise op on 4,096 contiguous floats but 100+ us on a batched 3x3 matmul or a broadcast over strided
# views, so the simulator's inner loop is written in these terms (srb/sim.py). Constant matrices (the inertia)
# are nested lists of Python floats.

Vec = list  # [x, y, z] tensors
Mat = list  # [[r00, r01, r02], [r10, ...], ...] tensors


def c_mv(r: Mat, v: Vec) -> Vec:
    """R v."""
    return [torch.addcmul(torch.addcmul(r[i][0] * v[0], r[i][1], v[1]), r[i][2], v[2]) for i in range(3)]


def c_mtv(r: Mat, v: Vec) -> Vec:
    """R^T v."""
    return [torch.addcmul(torch.addcmul(r[0][i] * v[0], r[1][i], v[1]), r[2][i], v[2]) for i in range(3)]


def c_const_mv(k: list[list[float]], v: Vec) -> Vec:
    """K v for a constant 3 x 3 K of Python floats."""
    return [torch.add(torch.add(v[0] * k[i][0], v[1], alpha=k[i][1]), v[2], alpha=k[i][2]) for i in range(3)]


def c_cross(a: Vec, b: Vec) -> Vec:
    return [
        torch.addcmul(a[1] * b[2], a[2], b[1], value=-1.0),
        torch.addcmul(a[2] * b[0], a[0], b[2], value=-1.0),
        torch.addcmul(a[0] * b[1], a[1], b[0], value=-1.0),
    ]


def c_angular_velocity(r: Mat, ang_mom: Vec, inertia_inv: list[list[float]]) -> Vec:
    """w = R I_b^-1 R^T L."""
    return c_mv(r, c_const_mv(inertia_inv, c_mtv(r, ang_mom)))


def c_exp(phi: Vec) -> Mat:
    """exp([phi]x) by Rodrigues, E = I + A [phi]x + B [phi]x^2 with A = sin t / t, B = (1 - cos t) / t^2.

    A and B come from their Taylor series up to t^6 when every angle is below 0.5 rad (truncation < 1e-8,
    below float32 resolution; a 10 ms step at 50 rad/s is 0.5 rad), from sin and cos otherwise."""
    x, y, z = phi
    xx, yy, zz = x * x, y * y, z * z
    t2 = xx + yy + zz
    # under torch.compile the exact branch is taken unconditionally (no data-dependent graph break)
    if torch.compiler.is_compiling() or bool(t2.max() > 0.25):
        small = t2 < 1e-8
        t2s = torch.where(small, torch.ones_like(t2), t2)
        t = t2s.sqrt()
        a = torch.where(small, 1.0 - t2 / 6.0, torch.sin(t) / t)
        b = torch.where(small, 0.5 - t2 / 24.0, (1.0 - torch.cos(t)) / t2s)
    else:
        a = 1.0 + t2 * (-1.0 / 6.0 + t2 * (1.0 / 120.0 - t2 / 5040.0))
        b = 0.5 + t2 * (-1.0 / 24.0 + t2 * (1.0 / 720.0 - t2 / 40320.0))
    ax, ay, az = a * x, a * y, a * z
    bxy, bxz, byz = b * x * y, b * x * z, b * y * z
    return [
        [1.0 - b * (yy + zz), bxy - az, bxz + ay],
        [bxy + az, 1.0 - b * (xx + zz), byz - ax],
        [bxz - ay, byz + ax, 1.0 - b * (xx + yy)],
    ]


def c_mm(a: Mat, b: Mat) -> Mat:
    return [
        [
            torch.addcmul(torch.addcmul(a[i][0] * b[0][j], a[i][1], b[1][j]), a[i][2], b[2][j])
            for j in range(3)
        ]
        for i in range(3)
    ]


def c_exp_times(phi: Vec, r: Mat) -> Mat:
    """exp([phi]x) R (a world-frame rotation vector)."""
    return c_mm(c_exp(phi), r)


def c_times_exp(r: Mat, phi: Vec) -> Mat:
    """R exp([phi]x) (a body-frame rotation vector)."""
    return c_mm(r, c_exp(phi))


def c_orthonormalize(r: Mat) -> Mat:
    """Gram-Schmidt on the columns (x, then y, z = x cross y): exactly orthonormal to float precision."""
    c0 = [r[0][0], r[1][0], r[2][0]]
    c1 = [r[0][1], r[1][1], r[2][1]]
    inv0 = torch.rsqrt(torch.addcmul(torch.addcmul(c0[0] * c0[0], c0[1], c0[1]), c0[2], c0[2]))
    c0 = [c * inv0 for c in c0]
    d = torch.addcmul(torch.addcmul(c0[0] * c1[0], c0[1], c1[1]), c0[2], c1[2])
    c1 = [torch.addcmul(c1[i], d, c0[i], value=-1.0) for i in range(3)]
    inv1 = torch.rsqrt(torch.addcmul(torch.addcmul(c1[0] * c1[0], c1[1], c1[1]), c1[2], c1[2]))
    c1 = [c * inv1 for c in c1]
    c2 = c_cross(c0, c1)
    return [[c0[i], c1[i], c2[i]] for i in range(3)]


def c_rigid_body_step(
    p: Vec,
    v: Vec,
    r: Mat,
    ang_mom: Vec,
    force: Vec,
    torque: Vec,
    mass: float,
    inertia_inv: list[list[float]],
    gravity: tuple[float, float, float],
    dt: float,
    orthonormalize: bool = True,
) -> tuple[Vec, Vec, Mat, Vec]:
    """Eq. 1, one step (see the module docstring): semi-implicit Euler for (v, p), L += tau dt, and a
    body-frame midpoint rotation R <- R exp([w_half dt]x)."""
    inv_m = 1.0 / mass
    v = [torch.add(v[i], force[i], alpha=inv_m * dt) + gravity[i] * dt for i in range(3)]
    p = [torch.add(p[i], v[i], alpha=dt) for i in range(3)]
    ang_mom = [torch.add(ang_mom[i], torque[i], alpha=dt) for i in range(3)]
    # Body frame: L_b = R^T L, w0 = I_b^-1 L_b. At the half step the body has turned by w0 h/2, so there
    # L_b,half = L_b + h/2 (L_b x w0) and the half-step rate, seen from the start frame, is
    # w_half = I_b^-1 L_b,half + h/2 (w0 x I_b^-1 L_b,half); then R <- R exp([w_half h]x).
    lb = c_mtv(r, ang_mom)
    w0 = c_const_mv(inertia_inv, lb)
    c1 = c_cross(lb, w0)
    w_mid = c_const_mv(inertia_inv, [torch.add(lb[i], c1[i], alpha=0.5 * dt) for i in range(3)])
    c2 = c_cross(w0, w_mid)
    r = c_times_exp(r, [torch.add(w_mid[i], c2[i], alpha=0.5 * dt) * dt for i in range(3)])
    if orthonormalize:
        r = c_orthonormalize(r)
    return p, v, r, ang_mom


def to_vec(x: torch.Tensor) -> Vec:
    """(..., 3) -> components, each made contiguous."""
    return [x[..., i].contiguous() for i in range(3)]


def to_mat(x: torch.Tensor) -> Mat:
    return [[x[..., i, j].contiguous() for j in range(3)] for i in range(3)]


def from_vec(v: Vec) -> torch.Tensor:
    return torch.stack(v, dim=-1)


def from_mat(m: Mat) -> torch.Tensor:
    return torch.stack([torch.stack(row, dim=-1) for row in m], dim=-2)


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
    constant over the step; gravity is added here. Returns the new (com_pos, com_vel, rot, ang_mom).

    The (N, 3)-shaped front of `c_rigid_body_step`, the kernel the simulator runs (one implementation)."""
    p, v, r, lm = c_rigid_body_step(
        to_vec(com_pos), to_vec(com_vel), to_mat(rot), to_vec(ang_mom), to_vec(force), to_vec(torque),
        float(mass), torch.as_tensor(inertia_inv).tolist(), tuple(float(g) for g in torch.as_tensor(gravity)), dt,
    )  # fmt: skip
    return from_vec(p), from_vec(v), from_mat(r), from_vec(lm)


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
