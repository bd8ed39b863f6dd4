"""Evaluation of a policy: success rate and the motion metrics of paper Sec. V-B.

Every environment runs exactly one episode with the deterministic policy (the Gaussian's mean action), so
`--episodes 100` is 100 independent episodes from the motion's initial-state distribution. Metrics, each the
mean over episodes (and reported with its standard deviation where useful):

- `success_rate`: the motion's success criterion at the end of the episode (`info["success"]`).
- `keyframe_orientation_error`: ||R - R_target||_F at the motion's orientation keyframes (the paper's
  ||R - R_target||), averaged over the keyframes an episode reaches.
- `rotation_rate`: alpha^T w, the angular velocity about the motion's axis alpha (world frame, as in the
  r_rot reward), averaged over the episode ("pitch rate" for the backflip).
- `cross_axis_error`: ||w - (alpha^T w) alpha||, averaged over the episode.
- `total_rotation`: the integral of alpha^T w over the episode, in radians (2*pi for a full flip).
- `return`, `episode_length`.
"""

from __future__ import annotations

import contextlib
import math
from typing import Any

import torch

from mhit_core.training.config import TrainConfig


def _body_state(env: Any) -> Any:
    for owner in (env, getattr(env, "backend", None)):
        if owner is None:
            continue
        fn = getattr(owner, "state", None)
        if callable(fn):
            return fn()
        if fn is not None and hasattr(fn, "rot"):
            return fn
    raise AttributeError("the environment exposes no body state (env.state() or env.backend.state())")


def _axis(env: Any) -> torch.Tensor | None:
    motion = getattr(env, "motion", None)
    for owner in (motion, env):
        for name in ("axis", "rotation_axis", "alpha"):
            a = getattr(owner, name, None)
            if a is not None:
                a = torch.as_tensor(
                    a, dtype=torch.float32, device=torch.device(getattr(env, "device", "cpu"))
                )
                if a.numel() == 3 and float(a.norm()) > 0:
                    return a.reshape(3) / a.norm()
                return None
    return None


def _orientation_targets(env: Any, info: dict, n: int) -> tuple[torch.Tensor, torch.Tensor] | None:
    """(mask (N,), R_target (N,3,3)) where this step is an orientation keyframe, from the env's info or motion."""
    tgt = info.get("keyframe_rot") if isinstance(info, dict) else None
    mask = info.get("keyframe") if isinstance(info, dict) else None
    if isinstance(tgt, torch.Tensor) and isinstance(mask, torch.Tensor):
        return mask.reshape(n).bool(), tgt.reshape(n, 3, 3)
    return None


@torch.no_grad()
def run_episodes(policy: Any, env: Any, venv: Any) -> dict[str, Any]:
    """Roll every env for one episode with `policy` (TensorDict -> mean action); per-episode tensors."""
    n = venv.num_envs
    dev = venv.device
    obs = venv.reset()
    alive = torch.ones(n, dtype=torch.bool, device=dev)
    ret = torch.zeros(n, device=dev)
    length = torch.zeros(n, device=dev)
    success = torch.zeros(n, device=dev)
    axis = _axis(env)
    rot_int = torch.zeros(n, device=dev)
    cross_sum = torch.zeros(n, device=dev)
    kf_err = torch.zeros(n, device=dev)
    kf_cnt = torch.zeros(n, device=dev)
    dt = venv.control_dt
    limit = int(venv.max_episode_length) + 2
    for _ in range(limit):
        state = _body_state(env)
        w = state.ang_vel
        a = policy(obs)
        obs, reward, done, extras = venv.step(a)
        info = getattr(venv, "last_info", {}) or {}
        live = alive.float()
        ret += reward * live
        length += live
        if axis is not None:
            rate = w @ axis
            rot_int += rate * dt * live
            cross_sum += (w - rate[:, None] * axis).norm(dim=-1) * live
        kf = _orientation_targets(env, info, n)
        if kf is not None:
            m, r_t = kf
            rot = info.get("keyframe_rot_actual", state.rot)
            m = m & alive
            kf_err += torch.linalg.matrix_norm(rot - r_t) * m.float()
            kf_cnt += m.float()
        d = done.bool() & alive
        if bool(d.any()):
            s = info.get("success")
            if isinstance(s, torch.Tensor):
                success[d] = s.reshape(n)[d].float()
        alive &= ~done.bool()
        if not bool(alive.any()):
            break
    out = {"return": ret, "length": length, "success": success}
    if axis is not None:
        out["total_rotation"] = rot_int
        out["rotation_rate"] = rot_int / (length * dt).clamp_min(dt)
        out["cross_axis_error"] = cross_sum / length.clamp_min(1)
    if bool((kf_cnt > 0).any()):
        out["keyframe_orientation_error"] = kf_err[kf_cnt > 0] / kf_cnt[kf_cnt > 0]
    return out


def summarise(per_episode: dict[str, torch.Tensor], dt: float) -> dict[str, Any]:
    def mean(x: torch.Tensor) -> float:
        return float(x.float().mean()) if x.numel() else math.nan

    def std(x: torch.Tensor) -> float:
        return float(x.float().std(unbiased=False)) if x.numel() else math.nan

    n = per_episode["return"].numel()
    res: dict[str, Any] = {
        "episodes": n,
        "success_rate": mean(per_episode["success"]),
        "return": mean(per_episode["return"]),
        "return_std": std(per_episode["return"]),
        "episode_length": mean(per_episode["length"]),
        "episode_length_s": mean(per_episode["length"]) * dt,
    }
    for key in ("keyframe_orientation_error", "rotation_rate", "cross_axis_error", "total_rotation"):
        if key in per_episode:
            res[key] = mean(per_episode[key])
            res[f"{key}_std"] = std(per_episode[key])
        else:
            res[key] = None
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in res.items()}


def evaluate_policy(
    policy: Any, cfg: TrainConfig, episodes: int = 100, seed: int = 0, device: str | None = None
) -> dict[str, Any]:
    """Evaluate an actor model (rsl-rl MLPModel) on `episodes` fresh environments of the run's motion."""
    from mhit_core.training.checkpoints import rng_state, seed_everything, set_rng_state
    from mhit_core.training.methods import METHOD_SPECS
    from mhit_core.training.runner import apply_lambda, build_env
    from mhit_core.training.vecenv import MotionVecEnv

    spec = METHOD_SPECS[cfg.method]
    saved = rng_state()
    seed_everything(seed)
    was_training = policy.training
    policy.eval()
    try:
        env = build_env(cfg, spec, num_envs=episodes, seed=seed)
        if spec.lam != "none":
            apply_lambda(env, cfg.schedule.lam_end)
        venv = MotionVecEnv(env)
        per = run_episodes(lambda o: policy(o.to(venv.device)), env, venv)
        res = summarise(per, venv.control_dt)
    finally:
        policy.train(was_training)
        set_rng_state(saved)
    res.update({"motion": cfg.motion, "method": cfg.method, "seed": seed, "deterministic": True})
    return res


def evaluate_checkpoint(
    path: str, episodes: int = 100, seed: int = 0, threads: int | None = None, overrides: dict | None = None
) -> dict[str, Any]:
    """`mhit eval`: rebuild the actor of a checkpoint (run or zoo file) from its config and evaluate it."""
    import io

    from rsl_rl.models import MLPModel
    from tensordict import TensorDict

    from mhit_core.training.checkpoints import load_checkpoint
    from mhit_core.training.runner import resolve_threads

    torch.set_num_threads(resolve_threads(threads))
    ckpt = load_checkpoint(path)
    cfg = TrainConfig.from_dict({k: v for k, v in ckpt["config"].items()})
    if overrides:
        cfg.env.update(overrides)
    dims = ckpt.get("obs_dims") or cfg.resolved.get("obs_dims")
    num_actions = int(ckpt.get("num_actions") or cfg.resolved.get("num_actions") or 12)
    obs = TensorDict({k: torch.zeros(1, d) for k, d in dims.items()}, batch_size=[1])
    q = cfg.policy
    with contextlib.redirect_stdout(io.StringIO()):
        actor = MLPModel(
            obs,
            {"actor": ["policy"]},
            "actor",
            num_actions,
            hidden_dims=list(q.actor_hidden_dims),
            activation=q.activation,
            obs_normalization=q.obs_normalization,
            distribution_cfg={
                "class_name": "GaussianDistribution",
                "init_std": q.init_std,
                "std_type": q.std_type,
            },
        )
    actor.load_state_dict(ckpt["actor_state_dict"])
    res = evaluate_policy(actor, cfg, episodes=episodes, seed=seed)
    res["checkpoint"] = str(path)
    res["iteration"] = int(ckpt.get("next_iteration", 0))
    return res
