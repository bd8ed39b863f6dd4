"""Runs recorded before a default changed rebuild what produced them: every such rule in one place.

A run's config.json records `resolved.env.backend`, the backend's whole config as the run built it. When a default
changes later, a recorded run must not pick up the new value silently. Two kinds of rule:

- `upgrade_loaded(cfg)`, applied by `TrainConfig.from_dict` to every loaded config (resume, eval, export, the
  viewer, the zoo's entries): an option that did not exist when the run was recorded is set to the behaviour the
  run had then;
- `pin_recorded_backend(cfg)`, applied when a full-body run resumes: each physics section the run did not set in
  `env` is set from what it recorded, so a changed default (the 4 ms nominal step of 2026-12-14) never changes a
  run halfway; its config.json then names them.

A new rule belongs here, with the date of the change it undoes for old runs.
"""

from __future__ import annotations

from typing import Any, Protocol, TypeVar


class RecordedConfig(Protocol):
    """The fields of a `training.config.TrainConfig` these rules read and set. `TrainConfig.from_dict` applies
    them, so this module names the fields instead of importing the config (no import circle)."""

    resolved: dict[str, Any]
    env: dict[str, Any]
    onednn_matmul: bool
    imitation: Any  # DeepMimicConfig: `feasibility.enabled`


Config = TypeVar("Config", bound=RecordedConfig)  # the rules hand back the config they were given

# go1.xml's solver options until 2026-12-14 12:50 UTC: what `physics: {..: null}` in a run's config.json meant
LEGACY_MJCF_PHYSICS: dict[str, Any] = {"cone": "elliptic", "impratio": 100.0, "joint_frictionloss": 0.2}

# the full-body backend's sections whose defaults a later version may change (the nominal step did)
PINNED_BACKEND_SECTIONS: tuple[str, ...] = ("timestep", "physics", "control", "homotopy")


def recorded_backend(cfg: RecordedConfig) -> dict[str, Any]:
    """`resolved.env.backend` of a loaded config ({} for a config that never ran)."""
    backend = ((cfg.resolved.get("env") or {}).get("backend") or {}) if cfg.resolved else {}
    return backend if isinstance(backend, dict) else {}


def upgrade_loaded(cfg: Config) -> Config:
    """Options newer than the recorded run, set to what the run did without them:
    - the SRB's motor-torque bound (2026-12-14 16:40 UTC): a resolved SRB backend (it has `workspace_radius`)
      without `torque_limited` ran unbounded, so `env.torque_limited` is set false;
    - the full body's swing damping (2026-12-14 18:35 UTC; both defaults changed at 19:10 UTC): a resolved
      `control` section without `swing_damping` is kept as recorded (its `stance_no_contact` "hold" included),
      with the world-velocity damping every run before it used (`ControlConfig`);
    - oneDNN's fp32 products (`training.matmul`, 2026-12-21): a config that ran (`resolved` written) without
      `resolved.onednn_matmul` multiplied with MKL, so `onednn_matmul` is set false (its evaluations reproduce);
    - IT's feasibility step (`training.feasibility`, 2026-12-24): a run whose `resolved.imitation_reference` has
      no `feasibility` report imitated the raw reference, so `imitation.feasibility.enabled` is set false (a
      resume re-recording a lost reference.npz records what the run had);
    - the proprio torque under sensor latency (`LatencyConfig.torque_reading`, 2026-12-25): a resolved full-body
      `sim2real.latency` without `torque_reading` read the torque delayed with the sensors, so "sensor" is set;
    - the full body's base state (`Sim2RealConfig.base_state`, 2026-12-25; the go1 profile reads the robot's
      estimate, "odometry"): a resolved `sim2real` section without `base_state` converted with the simulator's
      base state whatever its profile, so a run whose `env.sim2real` names a profile and no `base_state` gets
      "simulator" (a section without a profile means it already)."""
    if cfg.resolved and "onednn_matmul" not in cfg.resolved:
        cfg.onednn_matmul = False
    ref = cfg.resolved.get("imitation_reference") if cfg.resolved else None
    if isinstance(ref, dict) and "feasibility" not in ref:
        cfg.imitation.feasibility.enabled = False
    backend = recorded_backend(cfg)
    if "workspace_radius" in backend and "torque_limited" not in backend:
        cfg.env.setdefault("torque_limited", False)
    control = backend.get("control")
    if isinstance(control, dict) and "swing_damping" not in control:
        cfg.env["control"] = {**control, "swing_damping": "world", **(cfg.env.get("control") or {})}
    latency = (
        (backend.get("sim2real") or {}).get("latency") if isinstance(backend.get("sim2real"), dict) else None
    )
    if isinstance(latency, dict) and "torque_reading" not in latency:
        s2r = dict(cfg.env.get("sim2real") or {})
        s2r["latency"] = {"torque_reading": "sensor", **(s2r.get("latency") or {})}
        cfg.env["sim2real"] = s2r
    recorded_s2r, given_s2r = backend.get("sim2real"), cfg.env.get("sim2real")
    if (
        isinstance(recorded_s2r, dict)
        and "base_state" not in recorded_s2r
        and isinstance(given_s2r, dict)
        and given_s2r.get("profile") is not None
        and "base_state" not in given_s2r
    ):
        cfg.env["sim2real"] = {**given_s2r, "base_state": "simulator"}
    return cfg


def pin_recorded_backend(cfg: Config) -> Config:
    """A resumed full-body run keeps the physics it was recorded with (`PINNED_BACKEND_SECTIONS`); a recorded
    `physics` value None meant "the MJCF's own" while `PhysicsOptions` held no values (`LEGACY_MJCF_PHYSICS`)."""
    recorded = recorded_backend(cfg)
    for key in PINNED_BACKEND_SECTIONS:
        if key not in cfg.env and isinstance(recorded.get(key), dict):
            section = dict(recorded[key])
            if key == "physics":
                section = {k: LEGACY_MJCF_PHYSICS[k] if v is None else v for k, v in section.items()}
            cfg.env[key] = section
    return cfg
