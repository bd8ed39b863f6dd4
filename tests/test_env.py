"""MotionEnv: layout, resets, timeouts, termination, success plumbing, non-finite handling, make_env."""

from __future__ import annotations

import math

import pytest
import torch

from mhit_core.env import MotionEnv, MotionEnvConfig, make_env
from mhit_core.motions import get_motion
from mhit_core.names import MOTIONS
from mhit_core.observations import CRITIC_DIM, CRITIC_SLICES, POLICY_DIM, POLICY_SLICES, split
from mhit_core.srb.sim import SRBConfig, SRBSim
from mhit_core.state import BodyInit

torch.set_num_threads(1)


def test_layout_slices():
    assert POLICY_DIM == 30 and CRITIC_DIM == 49
    assert POLICY_SLICES["gravity_b"] == slice(0, 3)
    assert POLICY_SLICES["lin_vel_b"] == slice(3, 6)
    assert POLICY_SLICES["ang_vel_b"] == slice(6, 9)
    assert POLICY_SLICES["feet_b"] == slice(9, 21)
    assert POLICY_SLICES["contact"] == slice(21, 25)
    assert POLICY_SLICES["phase"] == slice(25, 27)
    assert POLICY_SLICES["command"] == slice(27, 30)
    assert CRITIC_SLICES["target_pos_err"].stop == CRITIC_DIM


@pytest.mark.parametrize("name", MOTIONS)
def test_every_motion_steps_with_the_documented_shapes(name):
    env = make_env(name, num_envs=3)
    obs = env.get_observations()
    assert obs["policy"].shape == (3, 30) and obs["critic"].shape == (3, 49)
    assert torch.equal(obs["critic"][:, :30], obs["policy"])
    obs, rew, done, info = env.step(torch.zeros(3, 12))
    assert rew.shape == (3,) and done.shape == (3,) and done.dtype == torch.bool
    assert torch.isfinite(rew).all()
    for key in ("reward_terms", "time_outs", "success", "nonfinite", "terminated"):
        assert key in info
    assert {"r_p", "r_o", "r_grf", "r_res"} <= set(info["reward_terms"])
    assert all(v.shape == (3,) for v in info["reward_terms"].values())


def test_standing_observation_values():
    env = make_env("trot", num_envs=2, init_noise={"pos": 0, "rot": 0, "lin_vel": 0, "ang_vel": 0})
    p = split(env.get_observations()["policy"])
    assert torch.allclose(p["gravity_b"], torch.tensor([[0.0, 0.0, -1.0]] * 2))
    assert torch.allclose(p["feet_b"].reshape(2, 4, 3), env.backend.nominal_feet_b.expand(2, 4, 3), atol=1e-5)
    assert p["contact"].eq(1.0).all()
    assert torch.allclose(p["phase"], torch.tensor([[0.0, 1.0]] * 2))  # sin 0, cos 0
    assert torch.equal(p["command"], env.commands)


def test_gait_commands_are_sampled_per_env_within_ranges():
    env = make_env("trot", num_envs=256, seed=3)
    m = env.motion
    c = env.commands
    assert (c[:, 0] >= m.vx_range[0]).all() and (c[:, 0] <= m.vx_range[1]).all()
    assert (c[:, 2] >= m.yaw_rate_range[0]).all() and (c[:, 2] <= m.yaw_rate_range[1]).all()
    assert c[:, 0].std() > 0.3  # distinct per environment
    assert torch.equal(make_env("trot", num_envs=256, seed=3).commands, c)  # seeded


def test_timeout_at_the_motion_end_and_reset():
    env = make_env("backflip", num_envs=2, terminate_on_trunk_contact=False)
    assert env.max_episode_length == 100
    for k in range(99):
        _, _, done, info = env.step(torch.zeros(2, 12))
        assert not done.any(), k
    assert env.episode_length_buf.tolist() == [99, 99]
    _, _, done, info = env.step(torch.zeros(2, 12))
    assert done.all() and info["time_outs"].all() and not info["terminated"].any()
    assert "episode_metrics" in info and info["episode_metrics"]["episode_length"].tolist() == [100.0, 100.0]
    assert env.episode_length_buf.tolist() == [0, 0]  # reset
    assert torch.allclose(env.backend.state().pos[:, 2], torch.full((2,), 0.288), atol=0.011)


def test_trunk_contact_terminates_and_fails():
    env = make_env("backflip", num_envs=2)
    init = BodyInit(pos=torch.tensor([[0.0, 0.0, 0.03]]), rot=torch.eye(3)[None], lin_vel=torch.zeros(1, 3),
                    ang_vel=torch.zeros(1, 3))  # fmt: skip
    env.backend.reset(torch.tensor([1]), init)
    _, _, done, info = env.step(torch.zeros(2, 12))
    assert done.tolist() == [False, True]
    assert info["terminated"].tolist() == [False, True] and not info["success"].any()


def test_success_is_evaluated_on_the_final_state_of_finished_episodes():
    """Envs reach their last step; one is given a full rotation and placed standing at 0.3 m: only it succeeds."""
    env = make_env("backflip", num_envs=3, terminate_on_trunk_contact=False)
    for _ in range(99):
        env.step(torch.zeros(3, 12))
    pos = torch.tensor([[0.0, 0.0, 0.2648 + 0.023 + 0.01]] * 3)
    env.backend.reset(
        torch.arange(3), BodyInit(pos, torch.eye(3).repeat(3, 1, 1), torch.zeros(3, 3), torch.zeros(3, 3))
    )
    env.tracker.rotation[:] = torch.tensor([2 * math.pi, 1.0, 2 * math.pi])
    env.tracker.trunk_contact[:] = torch.tensor([False, False, True])
    _, _, done, info = env.step(torch.zeros(3, 12))
    assert done.all()
    assert info["success"].tolist() == [True, False, False]
    assert info["episode_metrics"]["total_rotation"][0] == pytest.approx(2 * math.pi, abs=0.05)


def test_nonfinite_action_never_crashes_and_nonfinite_state_resets():
    env = make_env("trot", num_envs=3)
    a = torch.zeros(3, 12)
    a[0, 0] = float("nan")  # sanitised by the env
    _, rew, _, info = env.step(a)
    assert torch.isfinite(rew).all() and info["nonfinite_count"] == 0
    env.backend.com_vel[2, 0] = float("inf")  # a blown-up state: the backend resets it, the env ends it
    _, rew, done, info = env.step(torch.zeros(3, 12))
    assert info["nonfinite"].tolist() == [False, False, True] and done[2] and not info["success"][2]
    assert torch.isfinite(rew).all() and torch.isfinite(env.get_observations()["policy"]).all()
    assert env.nonfinite_total == 1


def test_make_env_routes_overrides_and_rejects_unknown():
    env = make_env(
        "wall_turn", num_envs=1, mu=0.5, substeps=2, episode_length_s=1.0, action={"residual_scale": 0.05}
    )
    assert isinstance(env.backend, SRBSim) and env.backend.mu == 0.5 and env.backend.cfg.substeps == 2
    assert env.backend.cfg.scene.kind == "wall"
    assert env.max_episode_length == 50 and env.cfg.action.residual_scale == 0.05
    with pytest.raises(TypeError, match="unexpected keyword argument 'bogus'"):
        make_env("trot", num_envs=1, bogus=1)
    with pytest.raises(ValueError, match="unknown motion"):
        make_env("moonwalk", num_envs=1)
    with pytest.raises(ValueError, match="unknown backend"):
        make_env("trot", backend="quantum", num_envs=1)
    env = MotionEnv(get_motion("sideflip"), SRBSim(2, SRBConfig()), MotionEnvConfig(seed=1))
    assert env.num_envs == 2 and env.num_actions == 12
