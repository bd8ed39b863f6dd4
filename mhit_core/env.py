"""MotionEnv = a Motion + a physics backend (paper Sec. III-B): phase, contact plan, action conversion, nominal
swing paths, Table II rewards, success, termination and resets, batched over environments.

One `step(actions)`, in the order it runs:
  1. the plan row of each environment's step counter: stance mask, swing progress, keyframe, gates;
  2. lift-off bookkeeping: a foot that turns from stance to swing records where it left the ground;
  3. action conversion (actions.py): stance GRF f = R (offset + scale a), swing residual dr = R (scale a);
  4. the motion's nominal swing point + residual -> the swing target; `LegCommand` -> `backend.step`;
  5. rewards from the state after the step (Table II; every term returned), the per-episode tracker;
  6. termination: trunk contact (everything), a fall for gaits (R_z . z < `gait_fall_cos`), a non-finite state
     the backend had to reset; timeout at the motion's end (gaits: `episode_length_s`);
  7. success of the episodes that ended by timeout (the motion's criterion; a terminated episode failed);
  8. resets of the finished environments (motion initial state + `InitNoise`, new gait commands), observations.

Works with both backends: `make_env(..., backend="srb" | "fullbody")`.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from mhit_core.actions import ACTION_DIM, ActionConfig, ActionConverter
from mhit_core.motions import Motion, MotionTracker, get_motion
from mhit_core.motions.base import StepContext, orientation_error
from mhit_core.observations import CRITIC_DIM, POLICY_DIM, POLICY_SLICES, critic_obs, policy_obs
from mhit_core.rewards import RewardInputs, heading_velocity, total_reward
from mhit_core.robot import go1
from mhit_core.srb.dynamics import mtv_rel, so3_exp
from mhit_core.state import Backend, BodyInit, BodyState, LegCommand


@dataclass
class InitNoise:
    """Uniform noise on the motion's initial state (half-widths): keeps evaluation episodes distinct."""

    pos: float = 0.01  # m, per axis
    rot: float = 0.03  # rad, rotation vector per axis
    lin_vel: float = 0.05  # m/s, per axis
    ang_vel: float = 0.05  # rad/s, per axis


@dataclass
class MotionEnvConfig:
    """Task-side choices (JSON-serialisable; docs/motions.md)."""

    episode_length_s: float | None = None  # None: the motion's duration (gaits: 4 s, flips and wall: 2 s)
    action: ActionConfig = field(default_factory=ActionConfig)
    init_noise: InitNoise = field(default_factory=InitNoise)
    terminate_on_trunk_contact: bool = True
    gait_fall_cos: float = 0.5  # gaits end when R_z . z drops below this (60 degrees of tilt)
    wall_contact_tol: float = 0.01  # m, a foot in contact within foot radius + margin + tol of the wall face
    seed: int = 0
    compile: bool = False  # torch.compile the task's per-step math (and the SRB control period, via make_env)

    def __post_init__(self) -> None:
        if isinstance(self.action, dict):
            self.action = ActionConfig(**self.action)
        if isinstance(self.init_noise, dict):
            self.init_noise = InitNoise(**self.init_noise)
        if self.episode_length_s is not None and not self.episode_length_s > 0:
            raise ValueError(f"episode_length_s must be > 0, got {self.episode_length_s}")

    def to_dict(self) -> dict:
        return asdict(self)


class MotionEnv:
    """N environments of one motion on one backend. Observations are plain dicts of tensors:
    {"policy": (N, 30), "critic": (N, 49)} (+ "proprio" (N, 36) when the backend reports it)."""

    def __init__(self, motion: Motion, backend: Backend, cfg: MotionEnvConfig | None = None) -> None:
        self.motion = motion
        self.backend = backend
        self.cfg = cfg or MotionEnvConfig()
        self.num_envs = n = int(backend.num_envs)
        self.device = dev = torch.device(backend.device)
        self.control_dt = float(backend.control_dt)
        self.num_actions = ACTION_DIM
        self.num_obs = POLICY_DIM
        self.num_privileged_obs = CRITIC_DIM
        self.tables = motion.tables(self.control_dt, dev)
        length_s = self.cfg.episode_length_s if self.cfg.episode_length_s is not None else motion.duration
        self.max_episode_length = max(1, int(round(length_s / self.control_dt)))
        if motion.kind != "gait":
            self.max_episode_length = min(self.max_episode_length, self.tables.episode_steps)
        self.periodic = self.tables.period_steps != self.tables.episode_steps or motion.kind == "gait"
        self.mass = float(getattr(backend, "mass", None) or go1.TOTAL_MASS_M)
        self.converter = ActionConverter(self.cfg.action, self.mass, dev)
        f32 = torch.float32
        shoulders = getattr(backend, "shoulders_b", None)
        if shoulders is None:
            shoulders = go1.HIP_OFFSETS + np.stack(
                [np.zeros(4), go1.LEG_SIDE * go1.THIGH_OFFSET, np.zeros(4)], 1
            )
        self.shoulders_b = torch.as_tensor(shoulders, dtype=f32, device=dev)
        nominal = getattr(backend, "nominal_feet_b", None)
        self.nominal_feet_b = torch.as_tensor(
            go1.NOMINAL_FEET if nominal is None else nominal, dtype=f32, device=dev
        )
        self.axis = torch.tensor(motion.axis, dtype=f32, device=dev)
        self.scene = getattr(motion, "scene", None)
        self.generator = torch.Generator(device=dev)
        self.generator.manual_seed(int(self.cfg.seed))

        self.episode_length_buf = torch.zeros(n, dtype=torch.long, device=dev)
        self.commands = torch.zeros(n, 3, dtype=f32, device=dev)
        self.prev_stance = torch.ones(n, 4, dtype=torch.bool, device=dev)
        self.liftoff_world = torch.zeros(n, 4, 3, dtype=f32, device=dev)
        self.liftoff_base = self.nominal_feet_b.expand(n, 4, 3).clone()
        self.tracker = MotionTracker(n, dev)
        self.phase = torch.zeros(n, dtype=f32, device=dev)  # observation phase (read by the viewer)
        self.nonfinite_total = 0
        self._obs: dict[str, torch.Tensor] | None = None
        self._feet_b: tuple[BodyState, torch.Tensor] | None = None
        self._command_fn = _maybe_compile(self._command, self.cfg.compile)
        self._evaluate_fn = _maybe_compile(self._evaluate, self.cfg.compile)
        self._observe_fn = _maybe_compile(self._observe_groups, self.cfg.compile)
        self.reset()

    # -- plan lookup --------------------------------------------------------------------------------------

    def _row(self, step: torch.Tensor) -> torch.Tensor:
        p = self.tables.period_steps
        return step % p if self.periodic else step.clamp(max=p - 1)

    def _phase_at(self, step: torch.Tensor) -> torch.Tensor:
        p = self.tables.period_steps
        row = step % p if self.periodic else step.clamp(max=p)
        return self.tables.phase.index_select(0, row)

    # -- resets -------------------------------------------------------------------------------------------

    def _noisy_init(self, n: int) -> BodyInit:
        init = self.motion.initial_state(n, self.device)
        z = self.cfg.init_noise
        g = self.generator

        def u(scale: float, shape=(n, 3)) -> torch.Tensor:
            return (2.0 * torch.rand(shape, device=self.device, generator=g) - 1.0) * scale

        rot = so3_exp(u(z.rot)) @ init.rot
        return BodyInit(
            pos=init.pos + u(z.pos),
            rot=rot,
            lin_vel=init.lin_vel + u(z.lin_vel),
            ang_vel=init.ang_vel + u(z.ang_vel),
        )

    def reset(self, ids: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Reset the environments `ids` (all when None) and return the observations of every environment."""
        if ids is None:
            ids = torch.arange(self.num_envs, device=self.device)
        elif ids.dtype == torch.bool:
            ids = ids.nonzero().squeeze(-1)
        if ids.numel() > 0:
            self._reset_ids(ids)
        self._obs = self._observe()
        return self._obs

    def _reset_ids(self, ids: torch.Tensor) -> None:
        n = int(ids.numel())
        self.backend.reset(ids, self._noisy_init(n))
        self.episode_length_buf[ids] = 0
        self.commands[ids] = self.motion.sample_commands(n, self.device, self.generator).to(
            self.commands.dtype
        )
        self.prev_stance[ids] = True
        st = self.backend.state()
        feet = st.feet.index_select(0, ids)  # index_select: 3-6x cheaper than advanced indexing on a CPU
        self.liftoff_world[ids] = feet.to(self.liftoff_world.dtype)
        self.liftoff_base[ids] = mtv_rel(
            st.rot.index_select(0, ids), feet, st.pos.index_select(0, ids)
        ).float()
        self.tracker.reset(ids)

    # -- observations -------------------------------------------------------------------------------------

    def _observe(self, state: BodyState | None = None) -> dict[str, torch.Tensor]:
        s = state if state is not None else self.backend.state()
        self.phase, pol, crit = self._observe_fn(s, self.episode_length_buf, self.commands)
        obs = {"policy": pol, "critic": crit}
        # The next step's command starts from this very state: keep a copy of the feet in the base frame that
        # the policy group holds (the same arithmetic on the same tensors; float32 only, where they are equal).
        self._feet_b = None
        if s.rot.dtype == torch.float32 and pol.dtype == torch.float32:
            feet_b = pol[:, POLICY_SLICES["feet_b"]].reshape(-1, 4, 3)
            self._feet_b = (s, feet_b.clone(memory_format=torch.contiguous_format))
        if s.proprio is not None:
            obs["proprio"] = s.proprio.float()
        # Sim-to-real sensing (full body, docs/sim2real.md): the policy and proprio groups see the delayed, noisy
        # state; the critic keeps the truth. `sensed_state()` is None unless latency or noise is switched on.
        sensed_fn = getattr(self.backend, "sensed_state", None)
        sensed = sensed_fn() if callable(sensed_fn) else None
        if sensed is not None:
            obs["policy"] = policy_obs(sensed, self.phase, self.commands).float()
            obs["proprio"] = sensed.proprio.float()
        return obs

    def _observe_groups(
        self, s: BodyState, step: torch.Tensor, commands: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(phase, policy group, critic group) as a function of tensors (compiled with `compile`)."""
        phase = self._phase_at(step)
        pol = policy_obs(s, phase, commands).float()
        row = self._row(step)
        tb = self.tables
        target = tb.kf_pos.index_select(0, tb.keyframe.index_select(0, row))
        return phase, pol, critic_obs(pol, s, tb.stance.index_select(0, row), target).float()

    def get_observations(self) -> dict[str, torch.Tensor]:
        if self._obs is None:
            self._obs = self._observe()
        return self._obs

    # -- the step -----------------------------------------------------------------------------------------

    def step(self, actions: torch.Tensor) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor, dict]:
        actions = torch.nan_to_num(actions.to(self.device, torch.float32), nan=0.0, posinf=0.0, neginf=0.0)
        step = self.episode_length_buf
        s0 = self.backend.state()
        feet_b = self._feet_b[1] if self._feet_b is not None and self._feet_b[0] is s0 else None
        # 1-4. plan row, lift-off bookkeeping, action conversion, nominal swing + residual
        stance, grf, residual, target, self.liftoff_world, self.liftoff_base = self._command_fn(
            actions, step, s0, self.prev_stance, self.liftoff_world, self.liftoff_base, self.commands, feet_b
        )
        self.backend.step(LegCommand(stance=stance, grf=grf, foot_target=target))
        self.prev_stance = stance
        s1 = self.backend.state()
        # 5-6. rewards, tracker sums, termination, timeouts
        reward, terms, track, terminated, time_outs = self._evaluate_fn(
            s1, grf, residual, step, self.commands
        )
        self._apply_track(track, s1)
        self.episode_length_buf += 1
        done = terminated | time_outs
        nonfinite = s1.nonfinite.to(torch.bool)
        # 7. success of finished episodes (the motion's criterion on the final state), metrics
        success = time_outs
        if bool(time_outs.any()):
            success = self.motion.success(s1, self.tracker) & time_outs
        n_bad = int(nonfinite.sum())
        self.nonfinite_total += n_bad
        info: dict[str, Any] = {
            "reward_terms": terms,
            "time_outs": time_outs,
            "terminated": terminated,
            "success": success,
            "episode_done": done,
            "nonfinite": nonfinite,
            "nonfinite_count": n_bad,
        }
        # 8. resets, observations
        if bool(done.any()):
            info["episode_metrics"] = self.tracker.metrics()
            self._reset_ids(done.nonzero().squeeze(-1))
            s1 = None  # the backend state changed for the reset environments
        self._obs = self._observe(s1)
        return self._obs, reward, done, info

    def _command(
        self,
        actions: torch.Tensor,
        step: torch.Tensor,
        s0: BodyState,
        prev_stance: torch.Tensor,
        liftoff_world: torch.Tensor,
        liftoff_base: torch.Tensor,
        commands: torch.Tensor,
        feet_b: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, ...]:
        """Steps 1-4 as a function of tensors (compiled with `MotionEnvConfig.compile`). `feet_b`: the feet of
        `s0` in its base frame when the last observation already computed them (None: computed here)."""
        tb = self.tables
        row = self._row(step)
        stance = tb.stance.index_select(0, row)  # index_select: 3-6x cheaper than tb.stance[row] on a CPU
        kf = tb.keyframe.index_select(0, row)
        rot0 = s0.rot.float()
        lift = (prev_stance & ~stance).unsqueeze(-1).float()
        feet0 = s0.feet.float()
        liftoff_world = torch.addcmul(liftoff_world, lift, feet0 - liftoff_world)
        if feet_b is None:
            feet_b = mtv_rel(rot0, feet0, s0.pos.float())
        liftoff_base = torch.addcmul(liftoff_base, lift, feet_b - liftoff_base)
        grf, residual = self.converter(actions, rot0, stance)
        phase_mid = ((step.float() + 0.5) * self.control_dt / self.motion.duration).clamp(0.0, 1.0)
        ctx = StepContext(
            step=step, idx=row, state=s0, stance=stance, swing_s=tb.swing_s.index_select(0, row), command=commands,
            liftoff_world=liftoff_world, liftoff_base=liftoff_base, phase=phase_mid, kf=kf,
        )  # fmt: skip
        nominal = self.motion.nominal_swing(ctx, self.shoulders_b, self.nominal_feet_b)
        return stance, grf, residual, nominal + residual, liftoff_world, liftoff_base

    def _evaluate(
        self,
        s1: BodyState,
        grf: torch.Tensor,
        residual: torch.Tensor,
        step: torch.Tensor,
        commands: torch.Tensor,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor], dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
        """Steps 5-6 as a function of tensors: reward, its terms, tracker increments, terminated, timeouts."""
        tb = self.tables
        row = self._row(step)
        kf = tb.keyframe.index_select(0, row)
        inp = RewardInputs(
            pos=s1.pos.float(), rot=s1.rot.float(), lin_vel=s1.lin_vel.float(), ang_vel=s1.ang_vel.float(),
            grf=grf, residual=residual, command=commands, axis=self.axis,
            target_pos=tb.kf_pos.index_select(0, kf), target_rot=tb.kf_rot.index_select(0, kf),
            target_mask=tb.kf_mask.index_select(0, kf), air=tb.air.index_select(0, row),
            landing=tb.landing.index_select(0, row),
        )  # fmt: skip
        neg, pos = self.motion.reward_terms(inp)
        reward = torch.nan_to_num(total_reward(neg, pos), nan=0.0, posinf=0.0, neginf=0.0)
        terms = {**neg, **pos}
        track = self._track(inp, reward)
        terminated = s1.nonfinite.to(torch.bool)
        if self.cfg.terminate_on_trunk_contact:
            terminated = terminated | s1.trunk_contact.to(torch.bool)
        if self.motion.kind == "gait":
            terminated = terminated | (inp.rot[:, 2, 2] < self.cfg.gait_fall_cos)
        time_outs = ((step + 1) >= self.max_episode_length) & ~terminated
        return reward, terms, track, terminated, time_outs

    def _track(self, inp: RewardInputs, reward: torch.Tensor) -> dict[str, torch.Tensor]:
        """Per-step increments of the episode sums (Sec. V-B metrics)."""
        w = inp.ang_vel
        along = (w * self.axis).sum(-1)
        has_target = inp.target_mask.any(-1).float()
        out = {
            "rotation": along * self.control_dt,
            "rot_rate": along,
            "cross_axis": (w - along.unsqueeze(-1) * self.axis).norm(dim=-1),
            "ori_err": orientation_error(inp.rot, inp.target_rot, inp.target_mask) * has_target,
            "ori_steps": has_target,
            "return": reward,
        }
        if self.motion.has_commands:
            v = heading_velocity(inp.rot, inp.lin_vel)
            out["vel_err"] = (v[:, :2] - inp.command[:, :2]).norm(dim=-1)
            out["yaw_err"] = (w[:, 2] - inp.command[:, 2]).abs()
        return out

    def _apply_track(self, track: dict[str, torch.Tensor], s: BodyState) -> None:
        tr = self.tracker
        tr.rotation += track["rotation"]
        tr.ori_steps += track["ori_steps"]
        for key in ("rot_rate", "cross_axis", "ori_err", "return", "vel_err", "yaw_err"):
            if key in track:
                tr.sums[key] += track[key]
        tr.steps += 1.0
        tr.trunk_contact |= s.trunk_contact.to(torch.bool)
        if self.scene is not None and self.scene.kind in ("wall", "wall_platform"):
            tol = go1.FOOT_RADIUS + 0.002 + self.cfg.wall_contact_tol
            near_wall = s.feet[..., 0] > self.scene.wall_distance - tol
            tr.wall_contact |= (s.contact.to(torch.bool) & near_wall).any(-1)

    # -- helpers for tools --------------------------------------------------------------------------------

    def set_lambda(self, lam: float) -> None:
        fn = getattr(self.backend, "set_lambda", None)
        if not callable(fn):
            raise AttributeError(f"the {type(self.backend).__name__} backend has no lambda")
        fn(lam)

    def config(self) -> dict[str, Any]:
        """The resolved configuration of this environment (for a run's config.json)."""
        out = {"motion": _motion_dict(self.motion), "env": self.cfg.to_dict()}
        bcfg = getattr(self.backend, "cfg", None)
        if bcfg is not None and hasattr(bcfg, "to_dict"):
            out["backend"] = bcfg.to_dict()
        return out


def _maybe_compile(fn, enabled: bool):
    """`torch.compile(fn)` when enabled; if compiling fails (no C++ toolchain, an unsupported construct) the
    eager function is used, with a warning, so a run never fails for want of a compiler."""
    if not enabled:
        return fn
    compiled = torch.compile(fn, dynamic=False)
    state = {"fn": compiled}

    def call(*args, **kwargs):
        try:
            return state["fn"](*args, **kwargs)
        except Exception as exc:  # noqa: BLE001 - any compiler failure falls back to eager
            if state["fn"] is fn:
                raise
            warnings.warn(
                f"torch.compile failed ({type(exc).__name__}: {exc}); running eagerly", stacklevel=2
            )
            state["fn"] = fn
            return fn(*args, **kwargs)

    return call


def _motion_dict(motion: Motion) -> dict[str, Any]:
    d = {}
    for f in dataclasses.fields(motion):
        v = getattr(motion, f.name)
        d[f.name] = asdict(v) if dataclasses.is_dataclass(v) else v
    return d


def _split_overrides(overrides: dict[str, Any], *targets: type) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = [{} for _ in targets]
    for key, value in overrides.items():
        for i, t in enumerate(targets):
            if key in {f.name for f in dataclasses.fields(t)}:
                out[i][key] = value
                break
        else:
            raise TypeError(f"make_env() got an unexpected keyword argument {key!r}")
    return out


def make_env(
    motion_name: str,
    backend: str = "srb",
    num_envs: int = 100,
    device: str | torch.device = "cpu",
    seed: int = 0,
    motion: dict[str, Any] | None = None,
    **overrides: Any,
) -> MotionEnv:
    """Build a MotionEnv for `motion_name` on the SRB (`backend="srb"`) or full-body MuJoCo (`"fullbody"`) model.

    `motion` holds Motion field overrides (e.g. {"duration": 4.0}); any other keyword goes to the first of
    MotionEnvConfig, SRBConfig (srb) / FullBodyConfig (fullbody) that has a field of that name, e.g.
    `make_env("backflip", mu=0.6, action={"grf_scale": [30, 30, 60]}, substeps=8)`. The scene is the motion's
    unless `scene=` is given.
    """
    if not (isinstance(num_envs, int) and num_envs >= 1):
        raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
    m = get_motion(motion_name, **(motion or {}))
    if backend == "srb":
        from mhit_core.srb.sim import SRBConfig, SRBSim

        env_kw, be_kw = _split_overrides(overrides, MotionEnvConfig, SRBConfig)
        be_kw.setdefault("scene", m.scene)
        be_kw.setdefault("compile", bool(env_kw.get("compile", False)))
        sim = SRBSim(num_envs, SRBConfig(**be_kw), device=device)
    elif backend == "fullbody":
        from mhit_core.fullbody.sim import FullBodyConfig, FullBodySim

        env_kw, be_kw = _split_overrides(overrides, MotionEnvConfig, FullBodyConfig)
        be_kw.setdefault("scene", m.scene)
        be_kw.pop("num_envs", None)
        fb_cfg = FullBodyConfig.from_dict({**be_kw, "num_envs": num_envs, "device": str(device)})
        sim = FullBodySim(fb_cfg)
    else:
        raise ValueError(f"unknown backend {backend!r}; choose 'srb' or 'fullbody'")
    env_kw.setdefault("seed", seed)
    return MotionEnv(m, sim, MotionEnvConfig(**env_kw))


__all__ = ["InitNoise", "MotionEnv", "MotionEnvConfig", "make_env"]
