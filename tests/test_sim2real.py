"""Sim-to-real options of the full-body backend (paper Sec. V-C): each switch does exactly what it says, and with
every switch off the backend is bit-for-bit the default one."""

import json

import numpy as np
import pytest
import torch

from mhit_core import homotopy
from mhit_core.control import ControlConfig
from mhit_core.env import make_env
from mhit_core.fullbody import sim2real as s2r
from mhit_core.fullbody.sim import FullBodyConfig, FullBodySim
from mhit_core.robot import go1
from mhit_core.state import LegCommand
from tests.test_fullbody_support import mild_commands

torch.set_num_threads(1)


def _sim(n: int = 3, **s2r_kw) -> FullBodySim:
    return FullBodySim(FullBodyConfig(num_envs=n, threads=1, sim2real=s2r.Sim2RealConfig(**s2r_kw)))


def test_everything_off_is_bit_identical_to_the_default_backend():
    """Switches off but their parameters changed: nothing of them may leak into the physics or the observations."""
    off = dict(
        rotor=s2r.RotorInertiaConfig(enabled=False, gear_ratio=(3.0, 3.0, 3.0)),
        torque_speed=s2r.TorqueSpeedConfig(enabled=False, velocity_limits=(1.0, 1.0, 1.0)),
        randomize=s2r.RandomizationConfig(friction=s2r.Uniform(False, 0.1, 0.2), seed=5),
        noise=s2r.SensorNoiseConfig(enabled=False, ang_vel=5.0),
    )
    a, b = FullBodySim(FullBodyConfig(num_envs=3, threads=1)), _sim(3, **off)
    np.testing.assert_array_equal(a.batch.expand("dof_armature"), b.batch.expand("dof_armature"))
    for cmd in mild_commands(3, 40):
        a.step(cmd)
        b.step(cmd)
    np.testing.assert_array_equal(a._qpos, b._qpos)
    np.testing.assert_array_equal(a._qvel, b._qvel)
    assert b.sensed_state() is None
    for k in ("pos", "rot", "lin_vel", "ang_vel", "feet", "contact", "proprio"):
        assert torch.equal(getattr(a.state(), k), getattr(b.state(), k)), k


def test_each_switch_changes_the_physics():
    """The converse of the bit-for-bit test: a switch that is on is really on."""
    cmds = mild_commands(2, 15)
    ref = _sim(2)
    for cmd in cmds:
        ref.step(cmd)
    for kw in (
        {"rotor": s2r.RotorInertiaConfig(enabled=True)},
        {"torque_speed": s2r.TorqueSpeedConfig(enabled=True, velocity_limits=(5.0, 5.0, 5.0))},
        {"latency": s2r.LatencyConfig(command_steps=1)},
        {"randomize": s2r.RandomizationConfig(motor_strength=s2r.Uniform(True, 0.5, 0.6))},
    ):
        sim = _sim(2, **kw)
        for cmd in cmds:
            sim.step(cmd)
        assert np.abs(sim._qpos - ref._qpos).max() > 1e-6, kw


def test_command_latency_delays_the_executed_command_by_exactly_k_steps():
    k, n = 2, 3
    cmds = mild_commands(n, 30, seed=1)
    late, ref = _sim(n, latency=s2r.LatencyConfig(command_steps=k)), _sim(n)
    for t, cmd in enumerate(cmds):
        late.step(cmd)
        ref.step(cmds[max(t - k, 0)])  # before the first command exists, the first one is held
        np.testing.assert_array_equal(late._qpos, ref._qpos)
    assert np.abs(late._qpos - _run(_sim(n), cmds)).max() > 1e-6  # and it is not the undelayed run


def _run(sim: FullBodySim, cmds: list[LegCommand]) -> np.ndarray:
    for cmd in cmds:
        sim.step(cmd)
    return sim._qpos.copy()


@pytest.mark.parametrize(
    "latency",
    [
        s2r.LatencyConfig(sensor_steps=3, torque_reading="sensor"),
        s2r.LatencyConfig(sensor_s=0.06, torque_reading="sensor"),
    ],
)
def test_sensor_latency_delays_the_observed_state_by_exactly_k_steps(latency):
    """Everything sensed, the proprio torque included ("sensor"), is the state of k periods ago (the torque last
    commanded: `test_the_proprio_torque_under_sensor_latency_is_the_last_command_or_the_delayed_sample`)."""
    k, n = 3, 2
    sim = _sim(n, latency=latency)
    truth = [sim.state()]
    for cmd in mild_commands(n, 12, seed=2):
        sim.step(cmd)
        truth.append(sim.state())
        seen = sim.sensed_state()
        old = truth[max(len(truth) - 1 - k, 0)]
        for key in ("pos", "rot", "lin_vel", "ang_vel", "feet", "contact", "proprio"):
            assert torch.equal(getattr(seen, key), getattr(old, key)), key
    assert not torch.equal(seen.pos, truth[-1].pos)
    # a reset: the delayed observation of that copy starts at its new state, not at its previous episode
    sim.reset(torch.tensor([0]), _home_init(1))
    assert torch.equal(sim.sensed_state().pos[0], sim.state().pos[0])


def _home_init(n: int):
    from mhit_core.state import BodyInit

    return BodyInit(
        pos=torch.tensor([[0.0, 0.0, go1.HOME_HEIGHT]]).repeat(n, 1),
        rot=torch.eye(3).repeat(n, 1, 1),
        lin_vel=torch.zeros(n, 3),
        ang_vel=torch.zeros(n, 3),
    )


def test_torque_speed_envelope_is_the_stated_line():
    tau_max = np.array([23.7, 23.7, 35.55])
    qd_max = np.array([30.1, 30.1, 20.06])
    qd = np.array([[0.0, 0.0, 0.0], [15.05, -15.05, 10.03], [30.1, -30.1, 20.06], [60.2, -60.2, 40.12]])
    lo, hi = s2r.torque_speed_bounds(qd, tau_max, qd_max)
    np.testing.assert_allclose(hi[0], tau_max)
    np.testing.assert_allclose(lo[0], -tau_max)
    np.testing.assert_allclose(hi[1], [23.7 / 2, 23.7, 35.55 / 2])  # half the no-load speed: half the torque
    np.testing.assert_allclose(lo[1], [-23.7, -23.7 / 2, -35.55])  # braking keeps the full limit
    np.testing.assert_allclose(hi[2], [0.0, 23.7, 0.0], atol=1e-12)
    np.testing.assert_allclose(hi[3], [-23.7, 23.7, -35.55])  # past the no-load speed the motor brakes
    np.testing.assert_allclose(lo[3], [-23.7, 23.7, -35.55])


@pytest.mark.parametrize("limited", [True, False])
def test_full_torque_spins_a_calf_no_faster_than_its_no_load_speed(limited):
    """A floating robot, no gravity, every calf driven by +35.55 N m from its lower stop: with the envelope the
    calf's speed saturates below 20.06 rad/s, without it it keeps accelerating past it."""
    sim = _sim(1, torque_speed=s2r.TorqueSpeedConfig(enabled=limited))
    sim.batch.expand("opt.gravity")[:] = 0.0
    sim._qpos[0, 2] = 1.0
    sim._qpos[0, 7 + 2 :: 3] = -2.75
    sim.batch.forward(stage=sim._stage_vel)
    tau = np.tile([0.0, 0.0, 35.55], 4)[None]
    speeds = []
    for _ in range(60):  # the backend's substep, one 2 ms physics step at a time: the speed at every step
        qd = sim._qvel[0, 6 + 2 :: 3].copy()
        sim._ctrl[:] = sim._drive(tau)
        if limited:  # the torque that acts is on the envelope of the speed it acts at
            np.testing.assert_allclose(sim._ctrl[0, 2::3], np.minimum(35.55, 35.55 * (1 - qd / 20.06)))
        sim.batch.step(stage=sim._stage_vel)
        speeds.append(sim._qvel[0, 6 + 2 :: 3].max())
    top = max(speeds)
    if limited:
        assert 15.0 < top <= 20.06 + 1e-6, top
    else:
        assert top > 25.0, top


def test_randomisation_draws_per_env_within_ranges_and_keeps_the_model_consistent():
    n = 8
    r = s2r.RandomizationConfig(
        init_joints=s2r.Uniform(True, -0.1, 0.1),
        friction=s2r.Uniform(True, 0.4, 1.2),
        trunk_mass=s2r.Uniform(True, 0.85, 1.15),
        trunk_inertia=s2r.Uniform(True, 0.8, 1.2),
        motor_strength=s2r.Uniform(True, 0.9, 1.1),
        seed=3,
    )
    sim = _sim(n, randomize=r)
    floor = sim.model.geom("floor").id
    trunk = sim.model.body(go1.TRUNK_BODY).id
    bodies = [sim.model.body(b).id for b in go1.BODIES]
    fr = sim.batch.expand("geom_friction")[:, floor, 0].copy()
    mass = sim.batch.expand("body_mass")
    inertia = sim.batch.expand("body_inertia")
    m0, i0 = sim.model.body_mass[trunk], sim.model.body_inertia[trunk]
    sm = mass[:, trunk] / m0
    assert ((fr >= 0.4) & (fr <= 1.2)).all() and np.ptp(fr) > 0.1
    assert ((sm >= 0.85) & (sm <= 1.15)).all() and np.ptp(sm) > 0.05
    si = inertia[:, trunk] / (i0 * sm[:, None])
    assert ((si >= 0.8 - 1e-9) & (si <= 1.2 + 1e-9)).all() and np.ptp(si[:, 0]) > 0.05
    np.testing.assert_allclose(si, si[:, :1].repeat(3, 1))  # one factor on all three moments

    def subtree_ok():
        for i in range(n):
            total = mass[i, bodies].sum()
            assert abs(sim.batch.get_model(i).body_subtreemass[trunk] - total) < 1e-9

    subtree_ok()
    # initial joints: around home, no foot below the floor
    q = sim._qpos[:, 7:]
    dev = q - go1.HOME_JOINTS
    assert (np.abs(dev) <= 0.1 + 1e-12).all() and np.abs(dev).max() > 0.02
    assert (sim.state().feet[..., 2] >= go1.FOOT_RADIUS - 1e-4).all()
    # motor strength: delivered torque = command x the copy's factor
    sim.step_torque(np.full(12, 5.0))
    strength = sim._ctrl / 5.0
    assert ((strength >= 0.9) & (strength <= 1.1)).all() and np.ptp(strength) > 0.05
    # a reset redraws exactly the reset copies
    ids = torch.tensor([0, 1])
    sim.reset(ids, _home_init(2))
    fr2 = sim.batch.expand("geom_friction")[:, floor, 0]
    assert (fr2[:2] != fr[:2]).all() and (fr2[2:] == fr[2:]).all()
    subtree_ok()
    # lambda keeps the factors: the trunk is lambda's trunk times the copy's factor
    sm_now = mass[:, trunk] / m0
    sim.set_lambda(0.5)
    p = homotopy.params_at(sim._full, 0.5).bodies[go1.TRUNK_BODY]
    np.testing.assert_allclose(mass[:, trunk], p.mass * sm_now)
    subtree_ok()
    # seeded: the same seed draws the same environments
    twin = _sim(n, randomize=r)
    np.testing.assert_array_equal(twin.batch.expand("geom_friction")[:, floor, 0], fr)


def test_rotor_inertia_is_the_reflected_armature_at_every_lambda():
    sim = _sim(2, rotor=s2r.RotorInertiaConfig(enabled=True))
    dofs = [sim.model.jnt_dofadr[sim.model.joint(j).id] for j in go1.JOINT_NAMES]
    want = np.tile(1.11842e-4 * np.array([36.0, 36.0, 81.0]), 4)
    for lam in (1.0, 0.1):
        sim.set_lambda(lam)
        np.testing.assert_allclose(sim.batch.expand("dof_armature")[:, dofs], np.tile(want, (2, 1)))


def test_sensor_noise_is_bounded_seeded_and_leaves_the_truth_alone():
    noise = s2r.SensorNoiseConfig(enabled=True, seed=4)
    a, b = _sim(4, noise=noise), _sim(4, noise=noise)
    ref = _sim(4)
    for cmd in mild_commands(4, 5, seed=3):
        a.step(cmd)
        b.step(cmd)
        ref.step(cmd)
    sa, true = a.sensed_state(), a.state()
    assert torch.equal(true.pos, ref.state().pos)  # noise is on the sensing only
    assert torch.equal(sa.ang_vel, b.sensed_state().ang_vel)
    dw_b = ((sa.ang_vel - true.ang_vel).unsqueeze(1) @ true.rot)[:, 0]  # noise in base axes
    assert (dw_b.abs() <= 0.2 + 1e-5).all() and dw_b.abs().max() > 0.02
    dq = (sa.proprio - true.proprio)[:, :12]
    assert (dq.abs() <= 0.01 + 1e-6).all() and dq.abs().max() > 1e-3


def test_config_is_json_serialisable_and_reaches_the_backend_through_make_env():
    cfg = FullBodyConfig(num_envs=2, sim2real=s2r.Sim2RealConfig(latency=s2r.LatencyConfig(command_steps=2)))
    back = FullBodyConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg
    env = make_env(
        "trot", backend="fullbody", num_envs=2,
        sim2real={"latency": {"sensor_steps": 1}, "randomize": {"friction": {"enabled": True}}},
    )  # fmt: skip
    sim = env.backend  # one control period of sensor latency: n(lambda) substeps, read one period back
    assert sim._sensor_sub == sim.substeps and sim._sense_delay == 1 and sim._sample_at == sim.substeps
    assert sim.cfg.sim2real.randomize.friction.enabled
    assert env.config()["backend"]["sim2real"]["latency"]["sensor_steps"] == 1
    with pytest.raises(ValueError):
        s2r.Sim2RealConfig.from_dict({"latency": {"sensor_steps": -1}})
    with pytest.raises(TypeError, match="randomize.frction"):
        s2r.Sim2RealConfig.from_dict({"randomize": {"frction": {"enabled": True}}})
    # a partial dict keeps the field's own defaults (friction's range), not the bare class's
    part = s2r.Sim2RealConfig.from_dict({"randomize": {"friction": {"enabled": True}}})
    assert (part.randomize.friction.low, part.randomize.friction.high) == (0.4, 1.2)
    with pytest.raises(ValueError):
        s2r.Sim2RealConfig.from_dict({"randomize": {"friction": {"enabled": True, "low": 2.0, "high": 1.0}}})


def test_the_policy_sees_the_sensed_state_and_the_critic_the_truth():
    env = make_env("trot", backend="fullbody", num_envs=2, sim2real={"latency": {"sensor_steps": 2}})
    from mhit_core.observations import POLICY_DIM, policy_obs

    for _ in range(4):
        obs, *_ = env.step(torch.zeros(2, 12))
    true_pol = policy_obs(env.backend.state(), env.phase, env.commands).float()
    sensed_pol = policy_obs(env.backend.sensed_state(), env.phase, env.commands).float()
    assert torch.equal(obs["critic"][:, :POLICY_DIM], true_pol)
    assert torch.equal(obs["policy"], sensed_pol) and not torch.equal(obs["policy"], true_pol)


def test_a_randomised_trunk_mass_is_the_mass_the_physics_moves():
    """Zero gravity, the same trunk force on every copy: each copy's CoM accelerates by F over its own total mass
    (the nominal legs plus its randomised trunk), so the draw reaches MuJoCo's dynamics, not only the model arrays."""
    n = 4
    sim = _sim(n, randomize=s2r.RandomizationConfig(trunk_mass=s2r.Uniform(True, 0.7, 1.3), seed=2))
    sim.batch.expand("opt.gravity")[:] = 0.0
    sim._qpos[:, 2] = 1.0
    sim.batch.forward(stage=sim._stage_vel)
    trunk = sim.model.body(go1.TRUNK_BODY).id
    masses = np.array([sim.batch.get_model(i).body_subtreemass[trunk] for i in range(n)])
    assert np.ptp(masses) > 0.5
    sim.set_external_wrench(np.array([20.0, 0.0, 0.0]))
    com0 = sim.batch.bind("subtree_com")[:, trunk, 0].copy()
    for _ in range(10):
        sim.step_torque(np.zeros(12))
    k, h = 10 * sim.substeps, sim.dt
    moved = sim.batch.bind("subtree_com")[:, trunk, 0] - com0
    np.testing.assert_allclose(moved, 20.0 / masses * h * h * k * (k + 1) / 2, rtol=1e-3)


def test_a_randomised_friction_is_the_friction_the_contacts_use():
    """The robot lies folded on the floor (zero torques) and is pushed sideways by 50 N on its trunk: copies whose
    drawn friction gives mu M g well below 50 N slide away, those well above it stay (Coulomb's law per copy)."""
    n = 8
    sim = _sim(n, randomize=s2r.RandomizationConfig(friction=s2r.Uniform(True, 0.1, 1.2), seed=0))
    for _ in range(60):  # fold and settle on the floor
        sim.step_torque(np.zeros(12))
    mu = sim.batch.expand("geom_friction")[:, sim.model.geom("floor").id, 0]
    x0 = sim._qpos[:, 0].copy()
    sim.set_external_wrench(np.array([50.0, 0.0, 0.0]))
    for _ in range(50):
        sim.step_torque(np.zeros(12))
    moved = sim._qpos[:, 0] - x0
    ratio = mu * go1.TOTAL_MASS_M * 9.81 / 50.0  # friction limit over the push
    slips, holds = ratio < 0.7, ratio > 1.5
    assert slips.any() and holds.any(), ratio
    assert (moved[slips] > 0.5).all() and (moved[holds] < 0.15).all(), (ratio, moved)


# ------------------------------------------------------------------------ latency at substep resolution


class _SubstepLog:
    """Runs every `Batch.step(nstep=m)` of a backend as m single substeps and records after each one the delivered
    joint torques (`ctrl`, what the conversion wrote for that substep), the torque command before the drive model
    (the in-step conversion's output block, or the kernel's buffer) and `qpos`. Runs that are compared are split
    the same way."""

    def __init__(self, sim: FullBodySim) -> None:
        from mhit_core.fullbody import in_step

        self.sim, self.ctrl, self.tau, self.qpos = sim, [], [], []
        self._view = in_step.view
        self._step = sim.batch.step
        sim.batch.step = self  # the instance attribute shadows the method

    def __call__(self, ids=None, nstep: int = 1, stage: int = 0) -> None:
        sim = self.sim
        for _ in range(nstep):
            self._step(ids, nstep=1, stage=stage)
            self.ctrl.append(sim._ctrl.copy())
            self.tau.append(
                (self._view(sim._user, "tau") if sim.conversion == "in_step" else sim._tau).copy()
            )
            self.qpos.append(sim._qpos.copy())


@pytest.mark.parametrize(
    ("lam", "latency", "n", "k"),
    [
        (1.0, {"command_s": 0.012}, 5, 3),  # 12 ms at dt = 4 ms: 3 substeps, inside one period
        (1.0, {"command_s": 0.028}, 5, 7),  # 28 ms: one period and 2 substeps
        (0.05, {"command_s": 0.012}, 12, 7),  # dt(0.05) = 20/12 ms: 7.2 -> 7 substeps
        (0.05, {"command_steps": 1}, 12, 12),  # the older option: whole periods at any lambda
        (1.0, {}, 5, 0),  # no latency: the command acts at once
    ],
)
def test_a_command_latency_of_k_substeps_delays_the_applied_torque_by_exactly_k_substeps(lam, latency, n, k):
    """A step response: two identical backends get the same command A for 3 periods, then one of them switches to
    B. Their applied torques must agree bit for bit up to substep 3 n + k and differ from there on."""
    before = 3
    runs = []
    for switch in (False, True):
        cfg = FullBodyConfig(num_envs=2, threads=1, lam=lam, sim2real=s2r.Sim2RealConfig(latency=latency))
        sim = FullBodySim(cfg)
        assert (sim.substeps, sim._cmd_sub) == (n, k)
        feet = sim.state().feet
        stance = torch.ones(2, 4, dtype=torch.bool)
        a = LegCommand(stance, torch.tensor([0.0, 0.0, 31.0]).repeat(2, 4, 1), feet)
        b = LegCommand(stance, torch.tensor([8.0, -5.0, 55.0]).repeat(2, 4, 1), feet)
        log = _SubstepLog(sim)
        for t in range(before + 3):
            sim.step(b if switch and t >= before else a)
        runs.append(np.array(log.ctrl))
    assert runs[0].shape[0] == (before + 3) * n
    differs = np.flatnonzero((runs[0] != runs[1]).any(axis=(1, 2)))
    assert differs[0] == before * n + k, (differs[:3], before * n + k)
    assert np.abs(runs[0] - runs[1])[before * n + k :].max(axis=(1, 2)).min() > 1e-3  # B acts from then on


def test_latency_in_seconds_becomes_the_nearest_substep_count_at_every_lambda():
    """k = round(s / dt(lambda)), halves up; `*_steps` stays whole periods; the plan follows set_lambda."""
    lat = s2r.LatencyConfig(sensor_s=0.004, command_s=0.01)
    sim = _sim(1, latency=lat)
    expected = {1.0: (5, 1, 3), 0.25: (5, 1, 3), 0.1: (8, 2, 4), 0.05: (12, 2, 6), 0.01: (25, 5, 13)}
    for lam, (n, ks, kc) in expected.items():
        sim.set_lambda(lam)
        assert (sim.substeps, sim._sensor_sub, sim._cmd_sub) == (n, ks, kc), lam
        assert abs(kc * sim.dt - 0.01) <= sim.dt / 2 + 1e-12
    assert s2r.LatencyConfig(sensor_steps=2, command_steps=1).substeps(12, 0.02) == (24, 12)
    assert s2r.LatencyConfig(command_steps=1, command_s=0.004).substeps(5, 0.02) == (0, 1)  # seconds win


@pytest.mark.parametrize(
    ("lam", "sensor_s", "k"),
    [(1.0, 0.004, 1), (1.0, 0.028, 7), (0.05, 0.004, 2), (0.05, 0.04, 24)],
)
@pytest.mark.parametrize("conversion", ["in_step", "kernel"])
def test_a_sensor_latency_of_k_substeps_observes_the_state_k_substeps_before_the_period_end(
    lam, sensor_s, k, conversion
):
    """The observation is read once per control period, at its end; with a latency of k substeps it is the state
    the robot had k substeps before that moment (the sample is taken between two substeps of the running
    conversion, which it does not disturb: the physics is bit-identical to the undelayed backend's)."""
    cfg = dict(num_envs=2, threads=1, lam=lam, conversion=conversion)
    sim = FullBodySim(FullBodyConfig(**cfg, sim2real=s2r.Sim2RealConfig(latency={"sensor_s": sensor_s})))
    ref = FullBodySim(FullBodyConfig(**cfg))
    assert sim._sensor_sub == k
    log = _SubstepLog(sim)
    for t, cmd in enumerate(mild_commands(2, 6, seed=5)):
        sim.step(cmd)
        ref.step(cmd)
        seen, now = sim.sensed_state(), len(log.qpos) - 1
        if now - k < 0:  # before the first sample that old: the reset state
            continue
        old = log.qpos[now - k]
        assert torch.equal(seen.pos, torch.as_tensor(old[:, 0:3]).float()), t
        assert torch.equal(seen.proprio[:, :12], torch.as_tensor(old[:, 7:]).float()), t
    np.testing.assert_array_equal(sim._qpos, ref._qpos)
    assert not torch.equal(seen.pos, sim.state().pos)


# ------------------------------------------------------------- the latency plan inside the period's one call


def _blow_up(sim: FullBodySim, ids: list[int], after: list[float]) -> None:
    """Send copies `ids` up so fast that MuJoCo's own position check resets each of them (mj_resetData: its
    userdata block cleared, its time back to 0) `after` substeps into the next period, then recompute their stages
    as every writer of the state does."""
    v = 1e9  # m/s; |qpos| > 1e10 is MuJoCo's "bad" position
    for i, k in zip(ids, after, strict=True):
        sim._qpos[i, 2] = 1e10 - k * sim.dt * v
        sim._qvel[i, 2] = v
    sim.batch.forward(np.asarray(ids), stage=sim._stage_vel)


def _period_record(sim: FullBodySim) -> dict[str, np.ndarray]:
    """Everything a period leaves behind: the integration state (the userdata blocks aside: the plan's slots are
    written only by the planned form), the conversion's outputs, the latch rule's state, the guard's flags, the
    true and the sensed state."""
    state = ("time", "qpos", "qvel", "act", "qacc_warmstart", "ctrl", "qfrc_applied", "xfrc_applied")
    out = {k: sim.batch.bind(k).copy() for k in state}  # the integration state but the userdata blocks
    out |= {
        "tau": sim._tau.copy(), "grf": sim._grf_applied.copy(), "in_contact": sim._in_contact.copy(),
        "latched": sim._latched.copy(), "latch_b": sim._latch_b.copy(), "swing_b": sim._swing_b.copy(),
        "nonfinite": sim._nonfinite.copy(),
    }  # fmt: skip
    for name, seen in (("true", sim.state()), ("sensed", sim.sensed_state())):
        for key in ("pos", "rot", "lin_vel", "ang_vel", "feet", "contact", "proprio", "grf"):
            if seen is not None:  # no sensed state without a sensor latency or noise
                out[f"{name}.{key}"] = getattr(seen, key).numpy().copy()
    return out


@pytest.mark.parametrize("lam", [1.0, 0.05, 0.01])
@pytest.mark.parametrize(
    "sim2real",
    [
        {"latency": {"command_s": 0.0, "sensor_s": 0.004}},  # command 0, sensor 1-3 substeps
        {"latency": {"command_s": 0.004, "sensor_s": 0.0}},  # command 1-3 substeps, sensor 0
        {"latency": {"command_s": 0.012, "sensor_s": 0.008}},  # k substeps inside the period
        {"latency": {"command_s": 0.028, "sensor_s": 0.045}},  # more than one period (two for the sensor)
        {
            "latency": {"command_steps": 1, "sensor_steps": 1}
        },  # whole periods: no switch, the sample at the end
        {"profile": "go1"},  # with noise, randomisation and the drive model
    ],
)
@pytest.mark.parametrize("rule", ["latch", "hold"])
def test_the_latency_plan_inside_one_call_is_the_call_per_segment_period_bit_for_bit(lam, sim2real, rule):
    """With the in-step conversion a latency's command switch and sensor sample happen inside the period's one
    `Batch.step` call (`FullBodySim._period_planned`); the reference is the period cut into a call per segment
    (`planned_latency = False`, `_step_split`). Over periods with episode resets and copies that MuJoCo resets
    itself mid-period, before and after the switch and the sample (redone in the split form, `_replay_split`),
    the two leave the same states, torques, contacts, latch state, guard flags and true and sensed states."""
    n, periods = 5, 10
    cmds = mild_commands(n, periods, seed=9)
    runs = []
    for planned in (False, True):
        cfg = FullBodyConfig(
            num_envs=n, threads=1, lam=lam, control=ControlConfig(stance_no_contact=rule), sim2real=sim2real
        )
        sim = FullBodySim(cfg)
        assert sim.conversion == "in_step" and sim._split
        sim.planned_latency = planned
        calls, step = [], sim.batch.step

        def counted(ids=None, nstep=1, stage=0, step=step, calls=calls):
            calls.append(ids is None)
            step(ids, nstep=nstep, stage=stage)

        sim.batch.step = counted
        rec, lost = [], 0
        for t, cmd in enumerate(cmds):
            if t == 3:
                sim.reset(torch.tensor([1, 3]), _home_init(2))
            if t in (4, 7):  # MuJoCo resets these copies after 1, ~n / 2 and n - 1 substeps of the period
                _blow_up(sim, [0, 2, 4], [0.5, sim.substeps / 2, sim.substeps - 1.5])
            del calls[:]
            sim.step(cmd)
            if planned:  # one call for the whole batch a period; the copies MuJoCo reset redone alone
                assert sum(calls) == 1, calls
                lost += int(sim._lost.sum())
            rec.append(_period_record(sim))
        runs.append(rec)
    assert lost == 6, lost
    assert runs[0][4]["nonfinite"][[0, 2, 4]].all() and runs[0][7]["nonfinite"][[0, 2, 4]].all()
    for t, (ref, new) in enumerate(zip(*runs, strict=True)):
        for key, value in ref.items():
            np.testing.assert_array_equal(new[key], value, err_msg=f"period {t}: {key}")


# ------------------------------------------------------------------------------ the torque-speed envelope


@pytest.mark.parametrize("conversion", ["in_step", "kernel"])
def test_the_backend_delivers_the_envelopes_torque_at_zero_half_and_full_no_load_speed(conversion):
    """A floating robot in zero gravity, every joint spinning at f times its no-load speed, every foot driven to a
    far target so that every joint commands its full torque, +tau_max or -tau_max: the first substep delivers
    tau_max (1 - f) along the motion (capped at tau_max) and the full limit against it, in both conversions
    (the in-step kernel and `FullBodySim._drive` are separate implementations)."""
    lim = np.asarray(go1.TORQUE_LIMITS, float)
    q0 = np.tile([30.1, 30.1, 20.06], 4)
    # delivered / tau_max for a command of +tau_max (the line's value) and of -tau_max, at qd = f q0
    table = {0.0: (1.0, -1.0), 0.5: (0.5, -1.0), 1.0: (0.0, -1.0), -0.5: (1.0, -0.5), -1.0: (1.0, 0.0)}
    for f, (pos, neg) in table.items():
        signs = set()
        for side in (1.0, -1.0):
            sim = FullBodySim(
                FullBodyConfig(
                    num_envs=1, threads=1, conversion=conversion,
                    sim2real=s2r.Sim2RealConfig(torque_speed=s2r.TorqueSpeedConfig(enabled=True)),
                )
            )  # fmt: skip
            sim.batch.expand("opt.gravity")[:] = 0.0
            sim._qpos[0, 2] = 1.0
            sim._qvel[0, 6:] = f * q0
            sim.batch.forward(stage=sim._stage_vel)
            feet = sim.state().feet
            far = feet + side * torch.tensor([1.8, 1.2, 0.6])
            log = _SubstepLog(sim)
            sim.step(LegCommand(torch.zeros(1, 4, dtype=torch.bool), torch.zeros(1, 4, 3), far))
            tau, ctrl = log.tau[0][0], log.ctrl[0][0]
            np.testing.assert_allclose(np.abs(tau), lim, rtol=0, atol=1e-12)  # every joint saturated
            want = np.where(tau > 0, pos, neg) * lim
            np.testing.assert_allclose(ctrl, want, rtol=0, atol=1e-9, err_msg=f"f = {f}")
            signs |= set(np.sign(tau).tolist())
        assert signs == {1.0, -1.0}  # both torque signs met at this speed


# --------------------------------------------------------------------------- randomisation from the seed


def _draws(sim: FullBodySim) -> dict[str, np.ndarray]:
    """What each randomisation put into the simulation for the current episodes."""
    trunk = sim.model.body(go1.TRUNK_BODY).id
    mass = sim.batch.expand("body_mass")[:, trunk].copy()
    return {
        "init_joints": sim._qpos[:, 7:] - go1.HOME_JOINTS,
        "friction": sim.batch.expand("geom_friction")[:, sim.model.geom("floor").id, 0].copy(),
        "trunk_mass": mass / sim.model.body_mass[trunk],
        "trunk_inertia": sim.batch.expand("body_inertia")[:, trunk, 0]
        / (sim.model.body_inertia[trunk, 0])
        / (mass / sim.model.body_mass[trunk]),
        "motor_strength": sim._rand.motor_strength.copy(),
    }


def test_every_randomisation_draws_in_its_range_anew_each_episode_and_repeats_for_the_run_seed():
    """The go1 profile's randomisations, seeded the way a run seeds them (`sim2real_seeds`): three episodes of six
    environments. Every draw lies in its range, every environment's draws change from one episode to the next,
    the same run seed repeats the whole sequence, another run seed gives another; the same for the sensor noise."""
    from mhit_core.training.build import sim2real_seeds

    n = 6
    ranges = s2r.Sim2RealConfig(profile="go1").randomize

    def episodes(run_seed: int) -> tuple[list[dict[str, np.ndarray]], list[np.ndarray]]:
        # the profile without its sensor latency, so that sensed minus true is the noise alone
        given = {"sim2real": {"profile": "go1", "latency": {"sensor_s": 0.0}}}
        kw = sim2real_seeds(given, run_seed)["sim2real"]
        sim = FullBodySim(FullBodyConfig(num_envs=n, threads=1, sim2real=kw))
        out, noise = [_draws(sim)], []
        for _ in range(2):
            sim.reset(torch.arange(n), _home_init(n))  # a new episode for every environment
            out.append(_draws(sim))
        for cmd in mild_commands(n, 3, seed=1):
            sim.step(cmd)
            noise.append((sim.sensed_state().proprio - sim.state().proprio)[:, :12].numpy())
        return out, noise

    a, noise_a = episodes(3)
    b, noise_b = episodes(3)
    c, noise_c = episodes(4)
    for name in ("init_joints", "friction", "trunk_mass", "trunk_inertia", "motor_strength"):
        u = getattr(ranges, name)
        for ep in a:
            assert ((ep[name] >= u.low - 1e-9) & (ep[name] <= u.high + 1e-9)).all(), name
        for first, second in zip(a, a[1:], strict=False):
            assert (first[name] != second[name]).reshape(n, -1).all(1).all(), name  # new per episode
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x[name], y[name], err_msg=name)  # the run seed repeats
        assert not np.array_equal(a[0][name], c[0][name]), name  # another seed, other draws
    assert a[0]["friction"].std() > 0.05  # per environment, not one value for all
    for x, y in zip(noise_a, noise_b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert (np.abs(noise_a[0]) <= 0.01 + 1e-6).all() and not np.array_equal(noise_a[0], noise_a[1])
    assert not np.array_equal(noise_a[0], noise_c[0])


# --------------------------------------------------------------------------------- the deploy profile


def test_the_go1_profile_turns_every_option_on_at_or_above_the_floors():
    p = s2r.Sim2RealConfig(profile="go1")
    assert p.rotor.enabled and p.torque_speed.enabled and p.noise.enabled
    r = p.randomize
    assert all(getattr(r, k).enabled for k in ("init_joints", "friction", "trunk_mass", "trunk_inertia"))
    assert r.motor_strength.enabled and p.any_randomization
    assert r.motor_strength.low <= 0.9 and r.motor_strength.high >= 1.1
    assert r.friction.low <= 0.4 and r.friction.high >= 1.0
    default_noise = s2r.SensorNoiseConfig()
    for k in ("ang_vel", "gravity", "lin_vel", "feet", "joint_pos", "joint_vel"):
        assert getattr(p.noise, k) >= getattr(default_noise, k), k
    assert p.latency.sensor_on and p.latency.command_on
    # the command latency as realised: >= 5 ms at every substep count the dt(lambda) rule can choose
    ts = FullBodyConfig().timestep
    for n in range(ts.nominal_substeps, ts.max_substeps + 1):
        ks, kc = p.latency.substeps(n, ts.control_dt)
        assert kc * ts.control_dt / n >= 0.005 - 1e-12 and ks >= 1, n
    assert p.rotor.armature().min() > 0 and p.torque_speed.velocity_limits == (30.1, 30.1, 20.06)


def test_settings_beside_the_profile_override_it_key_by_key():
    d = s2r.Sim2RealConfig.from_dict(
        {"profile": "go1", "randomize": {"friction": {"low": 0.3}}, "latency": {"command_s": 0.02}}
    )
    go1_cfg = s2r.Sim2RealConfig(profile="go1")
    assert (d.randomize.friction.low, d.randomize.friction.high) == (0.3, go1_cfg.randomize.friction.high)
    assert d.randomize.friction.enabled and d.randomize.motor_strength == go1_cfg.randomize.motor_strength
    assert d.latency.command_s == 0.02 and d.latency.sensor_s == go1_cfg.latency.sensor_s
    assert d.noise == go1_cfg.noise and d.rotor == go1_cfg.rotor
    off = s2r.Sim2RealConfig.from_dict({"profile": "go1", "noise": {"enabled": False}})
    assert not off.noise.enabled and off.torque_speed.enabled
    whole = s2r.Sim2RealConfig(profile="go1", latency=s2r.LatencyConfig())  # an object replaces the section
    assert not whole.latency.command_on and whole.rotor.enabled
    # a recorded config (resolved values plus the name) reloads to the same values
    assert s2r.Sim2RealConfig.from_dict(json.loads(json.dumps(d.to_dict()))) == d
    # and it reaches the backend through make_env, seeded from the run by the trainer
    env = make_env("trot", backend="fullbody", num_envs=1, sim2real={"profile": "go1"})
    assert env.backend.cfg.sim2real == go1_cfg and env.backend._cmd_on and env.backend._split


def test_an_unknown_profile_is_refused_naming_the_field():
    with pytest.raises(
        ValueError, match=r"^sim2real\.profile: unknown profile 'nope' \(known profiles: go1\)$"
    ):
        s2r.Sim2RealConfig(profile="nope")
    with pytest.raises(ValueError, match="sim2real.profile"):
        FullBodyConfig.from_dict({"sim2real": {"profile": "nope"}})


def test_mhit_train_with_an_unknown_profile_exits_2_with_one_line(tmp_path):
    import os
    import subprocess
    import sys

    out = tmp_path / "run"
    res = subprocess.run(
        [sys.executable, "-m", "jobs.cli", "train", "--motion", "trot", "--method", "vanilla", "--envs", "2",
         "--iterations", "1", "--threads", "1", "--no-progress", "--out", str(out),
         "--set", "env.sim2real.profile=nope"],
        capture_output=True, text=True, timeout=300,
        env={**os.environ, "GIT_PYTHON_REFRESH": "quiet", "MHIT_TORCH_THREADS": "1"},
    )  # fmt: skip
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "sim2real.profile" in lines[0] and "nope" in lines[0], res.stderr
    assert not out.exists()  # nothing half-written


# --------------------------------------------------------------------------------- the profile's ramp-in


def test_the_ramp_scales_every_option_but_the_rotor_and_scale_one_is_the_profile_bit_for_bit():
    """`set_sim2real_scale`: at 1 the go1 profile's trajectory is bit for bit a backend never told a scale; at 0.5
    the latencies are round(0.5 s / dt) substeps at two lambdas, the no-load speeds doubled, every randomisation
    the same random numbers pulled halfway to its nominal value (so within the half-width ranges), the sensor
    noise halved; at 0 no latency, no envelope (infinite no-load speed), every draw nominal, no noise."""
    n, cmds = 4, mild_commands(4, 6, seed=2)

    def profile_sim(scale: float | None, lam: float = 1.0) -> FullBodySim:
        sim = FullBodySim(FullBodyConfig(num_envs=n, threads=1, lam=lam, sim2real={"profile": "go1"}))
        if scale is not None:
            sim.set_sim2real_scale(scale)
        sim.reset(torch.arange(n), _home_init(n))  # episodes drawn at the scale
        return sim

    plain, one = profile_sim(None), profile_sim(1.0)
    np.testing.assert_array_equal(_run(plain, cmds), _run(one, cmds))
    lat = s2r.Sim2RealConfig(profile="go1").latency
    vel = np.tile(np.asarray(s2r.Sim2RealConfig(profile="go1").torque_speed.velocity_limits), 4)
    full_draws = _draws(profile_sim(1.0))
    nominal = {
        "init_joints": 0.0,
        "friction": 0.8,
        "trunk_mass": 1.0,
        "trunk_inertia": 1.0,
        "motor_strength": 1.0,
    }
    for lam in (1.0, 0.05):
        half = profile_sim(0.5, lam)
        dt = half.dt
        assert (half._sensor_sub, half._cmd_sub) == (
            s2r.nearest_int(0.5 * lat.sensor_s / dt),
            s2r.nearest_int(0.5 * lat.command_s / dt),
        )
        np.testing.assert_allclose(half._qd_max, 2.0 * vel)
    half_draws = _draws(profile_sim(0.5))
    for name, x0 in nominal.items():
        np.testing.assert_allclose(
            half_draws[name], x0 + 0.5 * (full_draws[name] - x0), atol=1e-9, err_msg=name
        )
    zero = profile_sim(0.0)
    assert (zero._sensor_sub, zero._cmd_sub) == (0, 0) and np.isinf(zero._qd_max).all()
    for name, x0 in nominal.items():
        np.testing.assert_allclose(_draws(zero)[name], x0, atol=1e-9, err_msg=name)
    np.testing.assert_array_equal(zero.sensed_state().proprio, zero.state().proprio)  # no noise at 0
    assert zero.model.dof_armature[6:].min() > 0.0  # the rotor stays
    with pytest.raises(ValueError, match="scale"):
        zero.set_sim2real_scale(1.5)


def test_the_ramp_config_is_a_pure_function_of_the_iteration():
    from mhit_core.training.config import ConfigError, Sim2RealRampConfig, TrainConfig, apply_overrides

    assert Sim2RealRampConfig().scale(0, 900) == 1.0  # no ramp: the options along the whole path
    ramp = Sim2RealRampConfig(iterations=4)
    assert [ramp.scale(i, 900) for i in (0, 899, 900, 901, 902, 903, 2000)] == [0, 0, 0.25, 0.5, 0.75, 1, 1]
    assert [Sim2RealRampConfig(iterations=2, start=1).scale(i, 900) for i in range(4)] == [0, 0.5, 1, 1]
    with pytest.raises(ConfigError, match="sim2real_ramp.iterations"):
        apply_overrides(TrainConfig(), ["sim2real_ramp.iterations=-1"]).validate()


def test_a_run_ramps_the_profile_in_and_records_its_scale(tmp_path):
    """`mhit train --set sim2real_ramp.iterations=2` at a fixed lambda: the iterations' `sim2real/scale` are
    0.5, 1, 1 (the backend's options follow), and the config records the ramp."""
    import os
    import subprocess
    import sys

    out = tmp_path / "run"
    res = subprocess.run(
        [sys.executable, "-m", "jobs.cli", "train", "--motion", "trot", "--method", "vanilla", "--envs", "2",
         "--iterations", "3", "--threads", "1", "--no-progress", "--out", str(out),
         "--set", "env.sim2real.profile=go1", "--set", "sim2real_ramp.iterations=2", "--set", "rollout_s=0.2",
         "--set", "eval_every=0", "--set", "eval_episodes=1", "--set", "robustness.enabled=false"],
        capture_output=True, text=True, timeout=600,
        env={**os.environ, "GIT_PYTHON_REFRESH": "quiet", "MHIT_TORCH_THREADS": "1"},
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["metrics"]["sim2real/scale"] for r in rows] == [0.5, 1.0, 1.0]
    assert json.loads((out / "config.json").read_text())["sim2real_ramp"] == {"iterations": 2, "start": None}


@pytest.mark.parametrize("conversion", ["in_step", "kernel"])
def test_the_proprio_torque_under_sensor_latency_is_the_last_command_or_the_delayed_sample(conversion):
    """`latency.torque_reading`: "command" reports the torque the robot side commanded at the period's last
    substep (its controller knows it without delay), "sensor" the one of the delayed sample; the encoders are
    delayed either way and the physics is the same."""
    sims = {
        r: FullBodySim(
            FullBodyConfig(
                num_envs=2, threads=1, conversion=conversion,
                sim2real=s2r.Sim2RealConfig(latency={"sensor_s": 0.004, "torque_reading": r}),
            )
        )
        for r in ("command", "sensor")
    }  # fmt: skip
    differs = 0
    for cmd in mild_commands(2, 6, seed=3):
        for sim in sims.values():
            sim.step(cmd)
        cur, late = sims["command"].sensed_state(), sims["sensor"].sensed_state()
        assert torch.equal(cur.proprio[:, :24], late.proprio[:, :24])  # the encoders: delayed in both
        assert torch.equal(cur.proprio[:, 24:], torch.as_tensor(sims["command"]._tau).float())
        differs += not torch.equal(cur.proprio[:, 24:], late.proprio[:, 24:])
    np.testing.assert_array_equal(sims["command"]._qpos, sims["sensor"]._qpos)
    assert differs > 0, "the two readings never differed: the sensors' torque is not delayed"


def test_a_run_recorded_without_torque_reading_reloads_reading_the_torque_with_the_sensors():
    """The legacy rule (`training.legacy.upgrade_loaded`): a resolved full-body latency section without the key
    ran with the sensors' torque; a new config gets the default, "command"."""
    from mhit_core.training.config import TrainConfig

    old_latency = {"sensor_steps": 0, "command_steps": 0, "sensor_s": 0.004, "command_s": 0.008}
    d = {"motion": "trot", "method": "mhit", "env": {"sim2real": {"profile": "go1"}},
         "resolved": {"onednn_matmul": True, "env": {"backend": {"sim2real": {"latency": old_latency}}}}}  # fmt: skip
    cfg = TrainConfig.from_dict(d)
    assert cfg.env["sim2real"]["profile"] == "go1"
    assert cfg.env["sim2real"]["latency"] == {"torque_reading": "sensor"}
    assert s2r.Sim2RealConfig(**cfg.env["sim2real"]).latency.sensor_s == 0.004
    fresh = TrainConfig.from_dict(
        {"motion": "trot", "method": "mhit", "env": {"sim2real": {"profile": "go1"}}}
    )
    assert s2r.Sim2RealConfig(**fresh.env["sim2real"]).latency.torque_reading == "command"
