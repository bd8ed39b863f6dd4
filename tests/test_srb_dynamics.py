"""Eq. 1 against analytic results and invariants (paper Sec. III-A)."""

from __future__ import annotations

import math

import torch

from mhit_core.srb.dynamics import RigidBody, RigidBodyParams, so3_exp

torch.set_num_threads(1)


def _body(dtype=torch.float64, gravity=(0.0, 0.0, -9.81)) -> RigidBody:
    return RigidBody(RigidBodyParams.from_composite(dtype=dtype), gravity=gravity)


def _zeros(n, dtype):
    return torch.zeros(n, 3, dtype=dtype)


def test_free_fall_matches_g_t2_over_2():
    """z(t) = z0 - g t^2 / 2; semi-implicit Euler is first order: its error is exactly g h t / 2."""
    errors = {}
    for h in (0.005, 0.0005):
        b = _body()
        n = 3
        pos, vel = _zeros(n, torch.float64), _zeros(n, torch.float64)
        pos[:, 2] = 1.0
        rot = torch.eye(3, dtype=torch.float64).repeat(n, 1, 1)
        mom = _zeros(n, torch.float64)
        steps = int(round(0.4 / h))
        for _ in range(steps):
            pos, vel, rot, mom = b.step(
                pos, vel, rot, mom, _zeros(n, torch.float64), _zeros(n, torch.float64), h
            )
        t = steps * h
        analytic = 1.0 - 0.5 * 9.81 * t * t
        err = (pos[:, 2] - analytic).abs().max().item()
        assert err <= 0.5 * 9.81 * h * t * 1.0001 + 1e-12
        assert abs(vel[0, 2].item() + 9.81 * t) < 1e-9
        assert pos[:, :2].abs().max().item() == 0.0
        assert (rot - torch.eye(3, dtype=torch.float64)).abs().max().item() < 1e-12
        errors[h] = err
    assert errors[0.0005] < errors[0.005] / 5.0  # converges to the analytic fall


def test_pure_torque_about_principal_axis_gives_tau_over_i():
    b = _body(gravity=(0.0, 0.0, 0.0))
    moments, axes = torch.linalg.eigh(b.inertia)
    n, h, tau = 3, 0.001, 0.7
    for k in range(3):
        axis = axes[:, k]
        pos, vel = _zeros(n, torch.float64), _zeros(n, torch.float64)
        rot = torch.eye(3, dtype=torch.float64).repeat(n, 1, 1)
        mom = _zeros(n, torch.float64)
        torque = (tau * axis).expand(n, 3)
        steps = 200
        for _ in range(steps):
            pos, vel, rot, mom = b.step(pos, vel, rot, mom, _zeros(n, torch.float64), torque, h)
        w = b.angular_velocity(rot, mom)[0]
        expected = tau / moments[k].item() * steps * h
        assert torch.allclose(w, expected * axis, rtol=1e-9, atol=1e-9)
        # and it turned about that axis by the integrated angle (w = a t: angle = a t^2 / 2 within O(h))
        angle = 0.5 * tau / moments[k].item() * (steps * h) ** 2
        assert torch.allclose(rot[0], so3_exp(angle * axis), atol=2e-3)


def test_torque_free_asymmetric_body_keeps_momentum_and_energy():
    """Spin near the composite's intermediate axis (tumbling, the hardest case) for 2 s at h = 5 ms.

    Stated tolerances: world angular momentum 1e-9 relative (exact in the momentum form), kinetic energy 1e-4.
    """
    for dtype, l_tol in ((torch.float64, 1e-9), (torch.float32, 1e-5)):
        b = _body(dtype=dtype, gravity=(0.0, 0.0, 0.0))
        n, h = 4, 0.005
        rot = torch.eye(3, dtype=dtype).repeat(n, 1, 1)
        w0 = torch.tensor([[1.0, 6.0, 1.5], [0.2, 6.0, 0.1], [4.0, 0.5, 0.5], [1.0, 1.0, 5.0]], dtype=dtype)
        pos, vel = _zeros(n, dtype), _zeros(n, dtype)
        mom = b.angular_momentum(rot, w0)
        l0 = b.angular_momentum(rot, b.angular_velocity(rot, mom))
        e0 = b.kinetic_energy(vel, rot, mom)
        e_err = 0.0
        for _ in range(int(2.0 / h)):
            pos, vel, rot, mom = b.step(pos, vel, rot, mom, _zeros(n, dtype), _zeros(n, dtype), h)
            e_err = max(e_err, ((b.kinetic_energy(vel, rot, mom) - e0) / e0).abs().max().item())
        w = b.angular_velocity(rot, mom)
        l_end = b.angular_momentum(rot, w)  # recomputed from the reported (R, w)
        assert ((l_end - l0).norm(dim=-1) / l0.norm(dim=-1)).max().item() < l_tol
        assert e_err < 1e-4
        assert (rot[1] - torch.eye(3, dtype=dtype)).abs().max() > 0.1  # it really tumbled


def test_rotation_stays_orthonormal_over_1e4_steps():
    b = _body(dtype=torch.float32, gravity=(0.0, 0.0, 0.0))
    n, h = 8, 0.005
    rot = torch.eye(3).repeat(n, 1, 1)
    mom = b.angular_momentum(rot, torch.randn(n, 3, generator=torch.Generator().manual_seed(0)) * 5.0)
    pos, vel = _zeros(n, torch.float32), _zeros(n, torch.float32)
    torque = torch.randn(n, 3, generator=torch.Generator().manual_seed(1)) * 0.01
    worst = 0.0
    for k in range(10_000):
        pos, vel, rot, mom = b.step(pos, vel, rot, mom, _zeros(n, torch.float32), torque, h)
        if k % 100 == 99:
            err = (rot.transpose(-1, -2) @ rot - torch.eye(3)).abs().max().item()
            worst = max(worst, err)
    assert worst < 1e-6
    assert torch.allclose(torch.linalg.det(rot), torch.ones(n), atol=1e-6)


def test_exponential_map_is_rodrigues():
    f64 = torch.float64
    phi = torch.tensor([[0.0, 0.0, math.pi / 2], [1e-6, 0.0, 0.0], [0.3, -0.2, 0.9]], dtype=f64)
    r = so3_exp(phi)
    quarter_turn_z = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=f64)
    assert torch.allclose(r[0], quarter_turn_z, atol=1e-12)
    skew = torch.tensor([[0.0, -0.9, -0.2], [0.9, 0.0, -0.3], [0.2, 0.3, 0.0]], dtype=f64)
    assert torch.allclose(r[2], torch.linalg.matrix_exp(skew), atol=1e-12)
    assert torch.allclose(r[1], torch.linalg.matrix_exp(torch.tensor(
        [[0.0, 0.0, 0.0], [0.0, 0.0, -1e-6], [0.0, 1e-6, 0.0]], dtype=f64)), atol=1e-15)  # fmt: skip
