"""The base state the full body's Sec. IV-B conversion reads (`sim2real.base_state`, paper Sec. V-C): the
simulator's, or the robot's own estimate ("odometry", the rule of sim2sim's `BaseState`), so that training
optimises a policy for what runs on the robot (docs/sim2real.md, "The base state in training")."""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from jobs.cli import main
from mhit_core.fullbody import sim2real as s2r
from mhit_core.fullbody.sim import FullBodyConfig, FullBodySim
from mhit_core.fullbody.userdata import EST_SIZE, SLOT
from mhit_core.training.config import TrainConfig
from tests.test_fullbody_support import mild_commands

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]


def _run(sim2real: s2r.Sim2RealConfig, conversion: str, planned: bool = True, steps: int = 25) -> FullBodySim:
    sim = FullBodySim(FullBodyConfig(num_envs=3, threads=1, conversion=conversion, sim2real=sim2real))
    sim.planned_latency = planned
    for i, cmd in enumerate(mild_commands(3, steps)):
        sim.step(cmd)
        if i == 12:  # a reset mid-way (the estimate starts again)
            sim.reset(torch.tensor([1]), _init(sim, [1]))
    return sim


def _init(sim: FullBodySim, ids: list[int]):
    from mhit_core.state import BodyInit

    s = sim._default_init(np.asarray(ids))
    return BodyInit(**{k: torch.as_tensor(v) for k, v in s.items()})


def _go1_sections(**extra) -> s2r.Sim2RealConfig:
    """The go1 profile's sections without naming the profile (so without a base_state of its own)."""
    d = s2r.Sim2RealConfig(profile="go1").to_dict()
    del d["profile"], d["base_state"]
    return s2r.Sim2RealConfig(**d, **extra)


# ------------------------------------------------------------------------------------------------ config


def test_the_field_resolves_validates_and_records():
    assert s2r.Sim2RealConfig().base_state == "simulator"
    assert s2r.Sim2RealConfig(profile="go1").base_state == "odometry"
    assert s2r.Sim2RealConfig(profile="go1", base_state="simulator").base_state == "simulator"
    assert s2r.Sim2RealConfig(profile="go1").to_dict()["base_state"] == "odometry"
    with pytest.raises(ValueError, match="sim2real.base_state must be one of simulator, odometry"):
        s2r.Sim2RealConfig(base_state="mocap")


def test_runs_recorded_before_the_field_reload_with_the_simulators_base_state():
    """zoo/trot-mhit-go1 trained under go1 before the field existed: its config (a profile, no base_state) reloads
    with "simulator" (`training.legacy`); a new run with the profile gets the robot's estimate."""
    cfg = TrainConfig.from_dict(json.loads((ROOT / "zoo" / "trot-mhit-go1" / "config.json").read_text()))
    assert s2r.Sim2RealConfig.from_dict(cfg.env["sim2real"]).base_state == "simulator"
    fresh = TrainConfig.from_dict(
        {"motion": "trot", "method": "mhit", "env": {"sim2real": {"profile": "go1"}}}
    )
    assert s2r.Sim2RealConfig.from_dict(fresh.env["sim2real"]).base_state == "odometry"


# ------------------------------------------------------------------------------------------------ bit identity


@pytest.mark.parametrize(("conversion", "planned"), [("in_step", True), ("in_step", False), ("kernel", True),
                                                     ("numpy", True)])  # fmt: skip
def test_simulator_base_state_is_bit_identical_to_the_field_absent(conversion, planned):
    """The go1 profile with base_state "simulator" against the same sections with the field absent (the code
    path every run had before it): identical states and sensed states, in every conversion and both latency forms,
    the estimate's userdata block never written; the same sections with "odometry" differ (the test can fail)."""
    a = _run(_go1_sections(), conversion, planned)
    b = _run(s2r.Sim2RealConfig(profile="go1", base_state="simulator"), conversion, planned)
    np.testing.assert_array_equal(a._qpos, b._qpos)
    np.testing.assert_array_equal(a._qvel, b._qvel)
    for k in ("pos", "lin_vel", "feet", "proprio"):
        assert torch.equal(getattr(a.sensed_state(), k), getattr(b.sensed_state(), k)), k
    start, size = SLOT["base_est"]
    assert size == EST_SIZE and not b._user[:, start : start + size].any()
    assert b.command_state() is None and b.base_estimate() is None
    c = _run(_go1_sections(base_state="odometry"), conversion, planned)
    assert np.abs(c._qpos - a._qpos).max() > 1e-6


def test_odometry_is_the_same_in_every_conversion():
    """The estimate's update runs inside MuJoCo's step (in-step), as a compiled pass per substep (kernel) and in
    array ops (numpy): the same states, and the in-step period with the latency's switch inside the step equals
    the call-per-segment form bit for bit."""
    cfg = s2r.Sim2RealConfig(profile="go1")
    ref = _run(cfg, "in_step")
    for conversion, planned, tol in (("in_step", False, 0.0), ("kernel", True, 0.0), ("numpy", True, 1e-9)):
        sim = _run(cfg, conversion, planned)
        np.testing.assert_allclose(sim._qpos, ref._qpos, rtol=0, atol=tol, err_msg=f"{conversion} {planned}")
        np.testing.assert_allclose(sim._est, ref._est, rtol=0, atol=tol, err_msg=f"{conversion} {planned}")


# ------------------------------------------------------------------------------------------------ the estimate


def test_odometry_tracks_the_velocity_in_stance_and_drifts_in_position():
    """The zoo's nominal trot, base_state "odometry", no noise or latency. At the periods' starts with the trot's
    stance pair on the ground the estimated velocity is within ~0.1 m/s of the true one (median; a foot's
    contact rolls and slips, which the rule cannot see) while the robot moves at ~0.5 m/s, and over the episode
    its mean follows the true mean velocity; the position, integrated, drifts away from the true one (odometry has
    no absolute reference), while its height, reset from the stance legs every period, stays close."""
    from mhit_core.training.build import apply_lambda, build_env
    from mhit_core.training.checkpoints import bind_policy, load_actor
    from mhit_core.training.methods import METHOD_SPECS
    from mhit_core.training.vecenv import MotionVecEnv

    actor, cfg, _ = load_actor(str(ROOT / "zoo" / "trot-mhit" / "policy.pt"))
    cfg.env["sim2real"] = {"base_state": "odometry"}
    env = build_env(cfg, METHOD_SPECS[cfg.method], num_envs=4, seed=0)
    apply_lambda(env, 1.0)
    wrapped, policy = bind_policy(actor, env)
    venv = MotionVecEnv(wrapped)
    sim = env.backend
    obs = venv.get_observations()
    est_v, true_v, touching, dxy, dz = [], [], [], [], []
    with torch.no_grad():
        for _ in range(120):
            obs, _, done, _ = venv.step(policy(obs))
            assert not bool(done.any())  # one episode each: the drift below is over 2.4 s
            pos, vel = sim.base_estimate()
            est_v.append(vel)
            true_v.append(sim._qvel[:, 0:3].copy())
            touching.append((sim._sens[:, 0:16:4] > 0.5).sum(1))
            dxy.append(np.linalg.norm(pos[:, 0:2] - sim._qpos[:, 0:2], axis=1))
            dz.append(np.abs(pos[:, 2] - sim._qpos[:, 2]))
    est_v, true_v, touching = np.array(est_v), np.array(true_v), np.array(touching)
    pair = touching == 2
    err = np.linalg.norm(est_v - true_v, axis=2)[pair]
    assert np.linalg.norm(true_v[..., 0:2], axis=2)[pair].mean() > 0.3
    assert 1e-3 < np.median(err) < 0.12, np.median(err)
    mean_err = np.linalg.norm(est_v[10:, :, 0:2].mean(0) - true_v[10:, :, 0:2].mean(0), axis=1)
    assert mean_err.max() < 0.3, mean_err
    dxy = np.array(dxy)
    assert dxy[-1].mean() > 3 * dxy[5].mean() and dxy[-1].mean() > 0.05, (dxy[5], dxy[-1])
    assert np.max(dz) < 0.03, np.max(dz)
    # the period's command reads the estimate: the command state's base is the estimate, its feet moved with it
    s, est = sim.state(), sim.command_state()
    assert torch.allclose(est.pos, torch.as_tensor(pos, dtype=torch.float32))
    assert torch.allclose(est.feet - est.pos[:, None], s.feet - s.pos[:, None], atol=1e-5)
    assert torch.equal(est.rot, s.rot)


def test_the_estimate_restarts_at_the_reset_pose():
    sim = FullBodySim(
        FullBodyConfig(num_envs=2, threads=1, sim2real=s2r.Sim2RealConfig(base_state="odometry"))
    )
    for cmd in mild_commands(2, 10):
        sim.step(cmd)
    sim.reset(torch.tensor([0]), _init(sim, [0]))
    pos, vel = sim.base_estimate()
    np.testing.assert_allclose(pos[0], sim._qpos[0, 0:3], atol=1e-12)  # no foot touches yet: the placement
    np.testing.assert_array_equal(vel[0], sim._qvel[0, 0:3])  # airborne: the (here true) stand-in velocity


def test_sim2sim_starts_its_estimate_at_its_standing_height():
    """sim2sim's `BaseState` at an episode's start with no contact switch closed yet: the legs' height, not 0
    (which put the first periods' swing targets a standing height off)."""
    from mhit_core.robot import go1
    from sim2sim.controller import BaseState, Legs
    from sim2sim.plant import Reading, Truth

    legs = Legs({"hip_offsets": go1.HIP_OFFSETS.tolist(), "thigh_offset_y": (go1.LEG_SIDE * go1.THIGH_OFFSET).tolist(),
                 "thigh_length": go1.THIGH_LENGTH, "calf_length": go1.CALF_LENGTH})  # fmt: skip
    p_b, jac = legs(go1.HOME_JOINTS)
    reading = Reading(quat=np.array([1.0, 0, 0, 0]), gyro=np.zeros(3), joint_pos=go1.HOME_JOINTS,
                      joint_vel=np.zeros(12), contact=np.zeros(4, bool), normal=np.tile([0, 0, 1.0], (4, 1)))  # fmt: skip
    truth = Truth(pos=np.array([0, 0, go1.HOME_HEIGHT]), rot=np.eye(3), lin_vel=np.zeros(3), ang_vel=np.zeros(3),
                  contact=np.zeros(4, bool), trunk_contact=False, finite=True)  # fmt: skip
    base = BaseState("odometry", go1.FOOT_RADIUS, np.array([0, 0, -9.81]))
    base.reset(truth, reading, np.eye(3), p_b, jac)
    assert base.pos[2] == pytest.approx(float(np.mean(go1.FOOT_RADIUS - p_b[:, 2])))
    assert abs(base.pos[2] - go1.HOME_HEIGHT) < 0.01


# ------------------------------------------------------------------------------------------------ agreement


def _cli(*args: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(args))
    return code, out.getvalue(), err.getvalue()


def _wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def test_training_and_the_robot_side_loop_agree_with_the_robots_base_state(tmp_path):
    """zoo/trot-mhit-go1, 20 episodes each: `mhit eval --set env.sim2real.base_state=odometry` (the training
    simulator with the robot's estimate in its conversion) and `mhit sim2sim --base-state odometry` on the
    export, both under the run's own go1 settings: sim2sim's success lies in the eval's 95 % Wilson interval."""
    n, policy = 20, str(ROOT / "zoo" / "trot-mhit-go1" / "policy.pt")
    code, out, err = _cli(
        "export", policy, "--format", "onnx", "--out", str(tmp_path / "e"), "--samples", "256"
    )
    assert code == 0, err
    code, out, err = _cli("eval", policy, "--episodes", str(n), "--threads", "1", "--json",
                          "--set", "env.sim2real.base_state=odometry")  # fmt: skip
    assert code == 0, err
    ev = json.loads(out)
    code, out, err = _cli("sim2sim", str(tmp_path / "e"), "--profile", "run", "--episodes", str(n),
                          "--base-state", "odometry", "--json")  # fmt: skip
    assert code == 0, err
    s2s = json.loads(out)
    lo, hi = _wilson(round(ev["success_rate"] * n), n)
    assert lo <= s2s["success_rate"] <= hi, (ev["success_rate"], s2s["success_rate"], (lo, hi))


def test_a_bad_set_on_mhit_eval_exits_2_with_one_line():
    policy = str(ROOT / "zoo" / "trot-mhit-go1" / "policy.pt")
    for extra in (["--set", "env.sim2real.base_state=mocap"], ["--robustness", "--set", "seed=1"]):
        code, out, err = _cli("eval", policy, "--episodes", "2", *extra)
        assert code == 2 and len(err.strip().splitlines()) == 1, (extra, err)
