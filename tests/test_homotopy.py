"""Paper Eq. 2 against invariants and an independent composite computation; the dt(lambda) rule."""

import mujoco
import numpy as np
import pytest
from mujoco import batch as mjbatch

from mhit_core import homotopy
from mhit_core.robot import go1
from mhit_core.robot.scenes import SceneConfig, build_model
from mhit_core.timestep import TimestepConfig, dt, substeps

LAMS = (0.01, 0.1, 0.5, 1.0)


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _independent_composite(model: mujoco.MjModel, joints: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Whole-robot mass, CoM and inertia about it, in the trunk frame, by hand-written forward kinematics of the
    leg chains (hip about x, thigh and calf about y) and parallel-axis sums: no MuJoCo kinematics involved."""
    items = []  # (mass, com in trunk frame, inertia tensor in trunk frame)

    def add(body: str, rot: np.ndarray, origin: np.ndarray) -> None:
        b = model.body(body).id
        q = model.body_iquat[b]
        w, x, y, z = q / np.linalg.norm(q)
        rq = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
        tensor_body = rq @ np.diag(model.body_inertia[b]) @ rq.T
        items.append((model.body_mass[b], origin + rot @ model.body_ipos[b], rot @ tensor_body @ rot.T))

    add("trunk", np.eye(3), np.zeros(3))
    for k, leg in enumerate(go1.LEGS):
        a, t, c = joints[3 * k : 3 * k + 3]
        r_hip = _rx(a)
        o_hip = go1.HIP_OFFSETS[k]
        add(f"{leg}_hip", r_hip, o_hip)
        r_thigh = r_hip @ _ry(t)
        o_thigh = o_hip + r_hip @ np.array([0, go1.LEG_SIDE[k] * go1.THIGH_OFFSET, 0])
        add(f"{leg}_thigh", r_thigh, o_thigh)
        r_calf = r_thigh @ _ry(c)
        add(f"{leg}_calf", r_calf, o_thigh + r_thigh @ np.array([0, 0, -go1.THIGH_LENGTH]))
    mass = sum(m for m, _, _ in items)
    com = sum(m * p for m, p, _ in items) / mass
    inertia = sum(
        i + m * ((p - com) @ (p - com) * np.eye(3) - np.outer(p - com, p - com)) for m, p, i in items
    )
    return mass, com, inertia


@pytest.fixture(scope="module")
def base() -> mujoco.MjModel:
    return build_model(SceneConfig())


def test_nominal_composite_is_the_independent_one(base):
    comp = homotopy.nominal_composite()
    m, c, i = _independent_composite(base, go1.HOME_JOINTS)
    assert comp.mass == pytest.approx(m, abs=1e-12)
    np.testing.assert_allclose(comp.com, c, atol=1e-12)
    np.testing.assert_allclose(comp.inertia, i, atol=1e-12)
    assert comp.mass == pytest.approx(go1.TOTAL_MASS_M, abs=1e-9)
    # sanity against physics: legs below the trunk put the CoM below the trunk origin, inertia is positive definite
    assert comp.com[2] < 0 and (np.linalg.eigvalsh(comp.inertia) > 0).all()
    comp.com[0] = 99.0  # callers get copies
    assert homotopy.nominal_composite().com[0] != 99.0


def test_composite_of_a_rotated_floating_base_is_frame_invariant(base):
    qpos = homotopy.home_qpos(base)
    qpos[0:3] = [0.3, -0.2, 0.9]
    quat = np.array([0.9, 0.1, -0.3, 0.2])
    qpos[3:7] = quat / np.linalg.norm(quat)
    qpos[7:] += np.random.default_rng(0).uniform(-0.4, 0.4, 12)
    comp = homotopy.composite_of(base, qpos)
    m, c, i = _independent_composite(base, qpos[7:])
    np.testing.assert_allclose(comp.com, c, atol=1e-12)
    np.testing.assert_allclose(comp.inertia, i, atol=1e-12)


@pytest.mark.parametrize("lam", LAMS)
def test_eq2_at_lambda(base, lam):
    full = homotopy.full_params(base)
    model = base.__copy__()
    homotopy.apply_to_model(model, homotopy.params_at(full, lam))
    trunk = model.body("trunk").id
    # total mass constant
    total = model.body_mass[1:].sum()
    assert abs(total - go1.TOTAL_MASS_M) < 1e-9
    assert abs(model.body_subtreemass[trunk] - go1.TOTAL_MASS_M) < 1e-9
    comp = full.composite
    for name in go1.LEG_BODIES:
        b = model.body(name).id
        assert model.body_mass[b] == pytest.approx(lam * base.body_mass[b], abs=1e-15)
        np.testing.assert_allclose(
            homotopy.body_inertia_tensor(model, b), lam * homotopy.body_inertia_tensor(base, b), atol=1e-15
        )
        np.testing.assert_array_equal(model.body_ipos[b], base.body_ipos[b])
    for leg in go1.LEGS:  # subtree masses follow after mj_setConst
        hip = model.body(f"{leg}_hip").id
        leg_mass = sum(base.body_mass[model.body(f"{leg}_{j}").id] for j in go1.JOINTS_PER_LEG)
        assert model.body_subtreemass[hip] == pytest.approx(lam * leg_mass, abs=1e-12)
    assert model.body_mass[trunk] == pytest.approx(
        lam * base.body_mass[trunk] + (1 - lam) * comp.mass, abs=1e-12
    )
    np.testing.assert_allclose(
        model.body_ipos[trunk], lam * base.body_ipos[trunk] + (1 - lam) * comp.com, atol=1e-15
    )
    np.testing.assert_allclose(
        homotopy.body_inertia_tensor(model, trunk),
        lam * homotopy.body_inertia_tensor(base, trunk) + (1 - lam) * comp.inertia,
        atol=1e-14,
    )
    # the composite of the lambda model, MuJoCo's kinematics vs the independent sums
    m_comp = homotopy.composite_of(model, homotopy.home_qpos(model))
    m, c, i = _independent_composite(model, go1.HOME_JOINTS)
    assert m_comp.mass == pytest.approx(m, abs=1e-12)
    np.testing.assert_allclose(m_comp.com, c, atol=1e-12)
    np.testing.assert_allclose(m_comp.inertia, i, atol=1e-12)
    # the SRB limit: at small lambda the composite of the model is the nominal composite to O(lambda)
    np.testing.assert_allclose(
        m_comp.inertia, comp.inertia, atol=0.2 * lam * np.abs(comp.inertia).max() + 1e-12
    )
    # the inertial frame edit took effect in kinematics (body_sameframe refreshed by mj_setConst)
    d = mujoco.MjData(model)
    d.qpos[:] = homotopy.home_qpos(model)
    mujoco.mj_kinematics(model, d)
    np.testing.assert_allclose(d.xipos[trunk] - d.xpos[trunk], model.body_ipos[trunk], atol=1e-12)


def test_lambda_one_gives_back_the_compiled_values(base):
    model = base.__copy__()
    full = homotopy.full_params(base)
    homotopy.apply_to_model(model, homotopy.params_at(full, 0.2))
    homotopy.apply_to_model(model, homotopy.params_at(full, 1.0))
    for f in ("body_mass", "body_ipos", "body_inertia", "body_iquat", "dof_armature", "body_subtreemass"):
        np.testing.assert_array_equal(getattr(model, f), getattr(base, f), err_msg=f)


def test_armature_scaling_is_a_config_choice(base):
    full = homotopy.full_params(base)
    assert (homotopy.params_at(full, 0.1).armature == full.armature).all()
    scaled = homotopy.params_at(full, 0.1, homotopy.HomotopyConfig(scale_armature=True))
    np.testing.assert_allclose(scaled.armature, 0.1 * full.armature)


def test_invalid_lambda_is_refused(base):
    full = homotopy.full_params(base)
    for bad in (0.0, -0.1, 1.5, float("nan")):
        with pytest.raises(ValueError):
            homotopy.params_at(full, bad)


def test_apply_to_batch_keeps_states_and_follows_per_sim(base):
    b = mjbatch.Batch(base, 3, nthread=1, persistent=True)
    b.reset(keyframe=0)
    qpos = b.bind("qpos")
    qpos[:, 0] = [0.1, 0.2, 0.3]
    qpos[:, 9] = -1.5
    before = qpos.copy()
    full = homotopy.full_params(base)
    homotopy.apply_to_batch(b, base, homotopy.params_at(full, 0.05))
    np.testing.assert_array_equal(b.bind("qpos"), before)  # set_const would have overwritten it with qpos0
    for i in range(3):
        m = b.get_model(i)
        assert m.body_subtreemass[1] == pytest.approx(go1.TOTAL_MASS_M, abs=1e-9)
        assert m.body_subtreemass[m.body("FR_hip").id] == pytest.approx(0.05 * 1.884862, abs=1e-12)
    assert base.body_mass[m.body("FR_calf").id] == pytest.approx(0.195862)  # the source model is untouched


def test_dt_rule():
    cfg = TimestepConfig()
    lams = np.linspace(0.01, 1.0, 100)
    n = [substeps(lam, cfg) for lam in lams]
    assert n[-1] == cfg.nominal_substeps and dt(1.0, cfg) == pytest.approx(cfg.nominal_dt)
    assert all(a >= b for a, b in zip(n, n[1:], strict=False))  # finer at small lambda, never coarser
    assert substeps(0.01, cfg) > cfg.nominal_substeps
    for lam in lams:
        assert substeps(lam, cfg) * dt(lam, cfg) == pytest.approx(cfg.control_dt)  # control period fixed
    with pytest.raises(ValueError):
        TimestepConfig(control_dt=0.02, nominal_dt=0.003)  # not an integer number of steps
    with pytest.raises(ValueError):
        substeps(0.0, cfg)


@pytest.mark.parametrize("lam", [0.1, 0.5])
def test_mass_weighted_com_keeps_the_whole_body_com(base, lam):
    full = homotopy.full_params(base)
    lin, mw = base.__copy__(), base.__copy__()
    homotopy.apply_to_model(lin, homotopy.params_at(full, lam))
    homotopy.apply_to_model(
        mw, homotopy.params_at(full, lam, homotopy.HomotopyConfig(com_interpolation="mass_weighted"))
    )
    c_lin = homotopy.composite_of(lin, homotopy.home_qpos(lin)).com
    c_mw = homotopy.composite_of(mw, homotopy.home_qpos(mw)).com
    np.testing.assert_allclose(c_mw, full.composite.com, atol=1e-12)
    assert np.linalg.norm(c_lin - full.composite.com) > 1e-3  # Eq. 2 as written moves it by millimetres
