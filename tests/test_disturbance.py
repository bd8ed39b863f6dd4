"""The disturbance grid (paper Sec. V-B heatmaps): a continuous trunk wrench through xfrc_applied, 100 directions per
cell, the motion's success criterion. Checked: the wrench's physics (F = M a), uniform directions, and that a
policy that succeeds undisturbed loses success as the force grows, never gains it."""

import json

import numpy as np
import pytest
import torch

from mhit_core.evaluation.disturbance import DisturbanceConfig, disturbance_grid, sphere_directions
from mhit_core.fullbody.sim import FullBodyConfig, FullBodySim
from mhit_core.homotopy import nominal_composite
from mhit_core.observations import POLICY_SLICES as S

torch.set_num_threads(1)

# A standing task from the gait's own parameters: every foot in stance for the whole 1 s episode, zero commands;
# success is the trot's criterion (upright, no trunk contact, mean velocity and yaw-rate errors <= 0.3).
STAND = {
    "duration": 1.0, "stance_time": 1.0, "swing_time": 0.02, "pairs": (0, 0, 0, 0),
    "vx_range": (0.0, 0.0), "vy_range": (0.0, 0.0), "yaw_rate_range": (0.0, 0.0),
}  # fmt: skip


class StandController:
    """A scripted balance policy on the policy observation only: a PD body wrench (height, attitude, velocity and
    position over the feet), distributed over the four stance feet by least squares, as actions of the env's
    `ActionConfig` (offset m g / 4, scale (25, 25, 50)). It is the policy under test, not a stand-in for ours."""

    def __init__(self, m: float = 12.743448) -> None:
        self.m = m
        self.off = torch.tensor([0.0, 0.0, m * 9.81 / 4])
        self.scale = torch.tensor([25.0, 25.0, 50.0])

    def __call__(self, obs) -> torch.Tensor:
        o = obs["policy"]
        n, m = o.shape[0], self.m
        up, v, w = -o[:, S["gravity_b"]], o[:, S["lin_vel_b"]], o[:, S["ang_vel_b"]]
        p = o[:, S["feet_b"]].reshape(n, 4, 3)
        vz = (v * up).sum(-1, keepdim=True)
        c = p.mean(1)
        c = c - (c * up).sum(-1, keepdim=True) * up  # feet centroid offset, horizontal
        height = -p[..., 2].mean(1, keepdim=True)
        force = m * (9.81 + 60.0 * (0.28 - height) - 10.0 * vz) * up - 6.0 * m * (v - vz * up) + 40.0 * m * c
        torque = 100.0 * torch.linalg.cross(torch.tensor([0.0, 0.0, 1.0]).expand(n, 3), up) - 8.0 * w
        a = torch.zeros(n, 6, 12)
        for i in range(4):
            r = p[:, i]
            a[:, 0:3, 3 * i : 3 * i + 3] = torch.eye(3)
            k = torch.zeros(n, 3, 3)
            k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -r[:, 2], r[:, 1], -r[:, 0]
            k[:, 1, 0], k[:, 2, 0], k[:, 2, 1] = r[:, 2], -r[:, 1], r[:, 0]
            a[:, 3:6, 3 * i : 3 * i + 3] = k
        wrench = torch.cat([force, torque], -1).unsqueeze(-1)
        f = a.transpose(1, 2) @ torch.linalg.solve(a @ a.transpose(1, 2) + 1e-6 * torch.eye(6), wrench)
        return ((f.reshape(n, 4, 3) - self.off) / self.scale).reshape(n, 12)


def test_a_constant_trunk_force_accelerates_the_whole_robot_by_f_over_m():
    """Zero gravity, zero torques: the centre of mass moves by F t^2 / 2M whatever the legs do; the wrench
    survives a reset (MuJoCo's reset clears xfrc_applied, the backend writes it back)."""
    sim = FullBodySim(FullBodyConfig(num_envs=2, threads=1))
    sim.batch.expand("opt.gravity")[:] = 0.0
    sim._qpos[:, 2] = 1.0
    sim.batch.forward(stage=sim._stage_vel)
    force = np.array([[10.0, 0.0, 0.0], [0.0, -5.0, 8.0]])
    sim.set_external_wrench(force, np.zeros((2, 3)))
    trunk = sim.model.body("trunk").id
    sim.reset(torch.arange(2), _init_at(1.0))  # after a reset the wrench still acts
    com0 = sim.batch.bind("subtree_com")[:, trunk].copy()
    steps = 25
    for _ in range(steps):
        sim.step_torque(np.zeros(12))
    k, h = steps * sim.substeps, sim.dt
    com = sim.batch.bind("subtree_com")[:, trunk]
    # semi-implicit Euler of a constant acceleration: x_k = a h^2 k (k + 1) / 2 (-> a t^2 / 2)
    want = force / nominal_composite().mass * h * h * k * (k + 1) / 2
    np.testing.assert_allclose(
        com - com0, want, rtol=1e-4, atol=1e-5
    )  # internal joint forces: solver residuals only


def _init_at(z: float):
    from mhit_core.state import BodyInit

    return BodyInit(
        pos=torch.tensor([[0.0, 0.0, z]]).repeat(2, 1), rot=torch.eye(3).repeat(2, 1, 1),
        lin_vel=torch.zeros(2, 3), ang_vel=torch.zeros(2, 3),
    )  # fmt: skip


def test_directions_are_unit_uniform_and_seeded():
    d = sphere_directions(20000, np.random.default_rng(0))
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    assert np.abs(d.mean(0)).max() < 0.02  # no preferred direction
    np.testing.assert_allclose((d**2).mean(0), 1 / 3, atol=0.01)  # isotropic second moment
    np.testing.assert_array_equal(
        sphere_directions(5, np.random.default_rng(1)), sphere_directions(5, np.random.default_rng(1))
    )


@pytest.mark.parametrize("backend", ["fullbody", "srb"])
def test_success_does_not_rise_as_the_force_grows(backend):
    cfg = DisturbanceConfig(
        force_norms=[0.0, 30.0, 60.0, 120.0], torque_norms=[0.0, 6.0], directions=100, seed=0, backend=backend
    )
    kw = {"threads": 1} if backend == "fullbody" else {}
    res = disturbance_grid(StandController(), "trot", cfg, motion_overrides=STAND, env_overrides=kw)
    res = json.loads(json.dumps(res))  # JSON-serialisable as returned
    s = np.array(res["success"])
    assert s.shape == (4, 2) and res["force_norms"] == cfg.force_norms and res["directions"] == 100
    assert s[0, 0] >= 0.95, s  # the policy meets the success criterion undisturbed
    assert (np.diff(s, axis=0) <= 0.02).all(), s  # 0.02: two of 100 episodes of slack, never a real rise
    assert s[-1].max() < s[0, 0] - 0.5, s  # and the disturbance matters


def test_a_grid_without_norms_takes_the_motions_own():
    """Norms left None resolve to the motion's `disturbance_forces` / `disturbance_torques` (here set through the
    motion's overrides, as `--set env.motion.disturbance_forces=...` would); the classes' own grids: a flip's and
    a wall motion's forces and torques end far below a gait's (a 10 N push already fails most backflips)."""
    from mhit_core.motions import get_motion

    res = disturbance_grid(StandController(), "trot", DisturbanceConfig(directions=2, seed=0),
                           motion_overrides={**STAND, "disturbance_forces": [0.0, 7.0], "disturbance_torques": [0.5]},
                           env_overrides={"threads": 1})  # fmt: skip
    assert res["force_norms"] == [0.0, 7.0] and res["torque_norms"] == [0.5]
    assert np.array(res["success"]).shape == (2, 1)
    gait, flip, wall = get_motion("trot"), get_motion("backflip"), get_motion("wall_jump")
    assert gait.disturbance_forces[-1] == 100.0 and gait.disturbance_torques[-1] == 10.0
    for m in (flip, wall):
        assert (
            m.disturbance_forces[0] == 0.0 and m.disturbance_forces[-1] <= 0.2 * gait.disturbance_forces[-1]
        )
        assert m.disturbance_torques[-1] <= 0.2 * gait.disturbance_torques[-1]
