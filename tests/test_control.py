"""Sec. IV-B conversion pieces against MuJoCo's own Jacobians and against their definitions."""

import mujoco
import numpy as np
import pytest

from mhit_core.control import (
    ControlConfig,
    clip_torques,
    cross,
    leg_kinematics,
    leg_torques,
    quat_to_rot,
    stance_torques,
    swing_torques,
)
from mhit_core.robot import go1


@pytest.fixture(scope="module")
def md():
    m = mujoco.MjModel.from_xml_path(str(go1.MJCF_PATH))
    return m, mujoco.MjData(m)


def test_analytic_leg_jacobian_is_mujocos(md):
    m, d = md
    rng = np.random.default_rng(7)
    for _ in range(10):
        d.qpos[:3] = rng.normal(size=3)
        q = rng.normal(size=4)
        d.qpos[3:7] = q / np.linalg.norm(q)
        d.qpos[7:] = go1.HOME_JOINTS + rng.uniform(-0.8, 0.8, 12)
        mujoco.mj_forward(m, d)
        rot = quat_to_rot(d.qpos[3:7])
        np.testing.assert_allclose(rot, d.xmat[1].reshape(3, 3), atol=1e-12)
        p, jac = leg_kinematics(d.qpos[7:].reshape(1, 4, 3))
        for k, site in enumerate(go1.FOOT_SITES):
            jp = np.zeros((3, m.nv))
            mujoco.mj_jacSite(m, d, jp, None, m.site(site).id)
            np.testing.assert_allclose(rot @ jac[0, k], jp[:, 6 + 3 * k : 9 + 3 * k], atol=1e-12)
            assert (
                np.abs(jp[:, 6:][:, [i for i in range(12) if i // 3 != k]]).max() == 0
            )  # other legs: no effect
            np.testing.assert_allclose(d.qpos[:3] + rot @ p[0, k], d.site(site).xpos, atol=1e-12)


def test_stance_torque_is_minus_jt_f_and_does_work_against_the_foot_force(md):
    rng = np.random.default_rng(1)
    jac = rng.normal(size=(5, 4, 3, 3))
    f = rng.normal(size=(5, 4, 3))
    tau = stance_torques(jac, f)
    np.testing.assert_allclose(tau, -np.einsum("nlij,nli->nlj", jac, f))
    # virtual work: tau . dq = -f . J dq (the leg pushes the surface with -f)
    dq = rng.normal(size=(5, 4, 3))
    np.testing.assert_allclose((tau * dq).sum(-1), -(f * np.einsum("nlij,nlj->nli", jac, dq)).sum(-1))


def test_combined_conversion_selects_stance_or_swing_per_leg():
    rng = np.random.default_rng(2)
    n = 6
    jac, grf = rng.normal(size=(n, 4, 3, 3)), rng.normal(size=(n, 4, 3))
    tgt, foot, vel = rng.normal(size=(n, 4, 3)), rng.normal(size=(n, 4, 3)), rng.normal(size=(n, 4, 3))
    contact = rng.random((n, 4)) < 0.5
    tau = leg_torques(jac, contact, grf, tgt, foot, vel, 500.0, 5.0)
    expect = np.where(
        contact[..., None], stance_torques(jac, grf), swing_torques(jac, foot, vel, tgt, 500.0, 5.0)
    )
    np.testing.assert_allclose(tau, expect)
    a, b = rng.normal(size=(n, 1, 3)), rng.normal(size=(n, 4, 3))
    np.testing.assert_allclose(cross(a, b), np.cross(a, b))


def test_torques_clip_to_motor_limits():
    tau = np.full((2, 12), 100.0)
    tau[1] *= -1
    out = clip_torques(tau)
    np.testing.assert_allclose(out[0], go1.TORQUE_LIMITS)
    np.testing.assert_allclose(out[1], -go1.TORQUE_LIMITS)
    np.testing.assert_allclose(clip_torques(np.full((1, 4, 3), 30.0))[0, 0], [23.7, 23.7, 30.0])


def test_control_config_validates():
    assert ControlConfig().kp == 500 and ControlConfig().kd == 5
    with pytest.raises(ValueError):
        ControlConfig(stance_no_contact="flail")
    with pytest.raises(ValueError):
        ControlConfig(mu=-1)
