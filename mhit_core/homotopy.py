"""The model homotopy of paper Sec. IV-A, Eq. 2: moving mass and inertia between the trunk and the legs.

    m_leg(lam)   = lam * m_leg,full                      I_leg(lam)   = lam * I_leg,full
    m_trunk(lam) = lam * m_trunk,full + (1 - lam) m_comp  I_trunk(lam) = lam * I_trunk,full + (1 - lam) I_comp
    c_trunk(lam) = lam * c_trunk,full + (1 - lam) c_comp

The composite (m_comp, c_comp, I_comp) is the whole robot lumped into the trunk frame in the nominal standing pose,
computed here from the compiled model with MuJoCo's kinematics (never typed in). The total mass is m_comp for every
lam, so lam -> 0 is the SRB of Sec. III-A and lam = 1 is the MJCF's own robot. Leg CoMs and principal frames do not
change with lam; the trunk's interpolated tensor is re-diagonalised (MuJoCo stores principal moments plus a frame).

Torch-free (numpy + mujoco) so that `mhit model` starts fast.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import mujoco
import numpy as np

from mhit_core.robot import go1

if TYPE_CHECKING:  # pragma: no cover
    from mujoco.batch import Batch


@dataclass
class Composite:
    """Mass, CoM and inertia of a rigid group, in the trunk frame; `inertia` is about `com`."""

    mass: float
    com: np.ndarray  # (3,)
    inertia: np.ndarray  # (3, 3)

    def to_dict(self) -> dict[str, Any]:
        return {"mass": float(self.mass), "com": self.com.tolist(), "inertia": self.inertia.tolist()}


@dataclass
class HomotopyConfig:
    """Choices Eq. 2 leaves open (JSON-serialisable; see docs/physics.md).

    scale_armature: scale the leg joints' armature (reflected rotor inertia, 0.01 kg m^2) by lam as well. Default
      False: armature is a property of the drive, not of the link masses Eq. 2 moves, and keeping it bounds the
      joint-space mass matrix away from singular at small lam (the legs stay controllable by the swing PD).
    com_interpolation: "linear" (default) is Eq. 2 as written, c_trunk = lam c_trunk,full + (1 - lam) c_comp. Because
      the trunk mass changes with lam too, the whole robot's CoM (home pose) then wanders by up to 3.6 mm (at lam =
      0.5) from c_comp. "mass_weighted" interpolates the first moment instead, m_trunk(lam) c_trunk(lam) =
      lam m_trunk,full c_trunk,full + (1 - lam) m_comp c_comp, which keeps the whole-body CoM fixed at c_comp.
    """

    scale_armature: bool = False
    com_interpolation: Literal["linear", "mass_weighted"] = "linear"

    def __post_init__(self) -> None:
        if self.com_interpolation not in ("linear", "mass_weighted"):
            raise ValueError(
                f"com_interpolation must be 'linear' or 'mass_weighted', got {self.com_interpolation!r}"
            )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _body_ids(model: mujoco.MjModel, names: tuple[str, ...]) -> np.ndarray:
    return np.array([model.body(n).id for n in names], dtype=int)


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(q, dtype=float))
    return mat.reshape(3, 3)


def body_inertia_tensor(model: mujoco.MjModel, body: int) -> np.ndarray:
    """A body's 3x3 inertia about its CoM, in the body frame, from MuJoCo's principal moments and frame."""
    r = _quat_to_mat(model.body_iquat[body])
    return r @ np.diag(model.body_inertia[body]) @ r.T


def composite_of(model: mujoco.MjModel, qpos: np.ndarray) -> Composite:
    """The whole robot lumped into one rigid body at joint configuration `qpos`, in the trunk frame.

    Uses MuJoCo's forward kinematics (body CoM positions `xipos` and inertia frames `ximat`), then sums the
    parallel-axis terms about the composite CoM.
    """
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    trunk = model.body(go1.TRUNK_BODY).id
    ids = _body_ids(model, go1.BODIES)
    masses = model.body_mass[ids]
    mass = float(masses.sum())
    xipos = data.xipos[ids]
    com_w = (masses[:, None] * xipos).sum(0) / mass
    inertia_w = np.zeros((3, 3))
    for k, b in enumerate(ids):
        r = data.ximat[b].reshape(3, 3)
        d = xipos[k] - com_w
        inertia_w += r @ np.diag(model.body_inertia[b]) @ r.T + masses[k] * (
            d @ d * np.eye(3) - np.outer(d, d)
        )
    rt = data.xmat[trunk].reshape(3, 3)
    com_t = rt.T @ (com_w - data.xpos[trunk])
    inertia_t = rt.T @ inertia_w @ rt
    return Composite(mass=mass, com=com_t, inertia=0.5 * (inertia_t + inertia_t.T))


def home_qpos(model: mujoco.MjModel) -> np.ndarray:
    return model.key(go1.HOME_KEY).qpos.copy()


@functools.lru_cache(maxsize=1)
def _nominal_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(go1.MJCF_PATH))


@functools.lru_cache(maxsize=1)
def _nominal_composite_cached() -> Composite:
    model = _nominal_model()
    return composite_of(model, home_qpos(model))


def nominal_composite() -> Composite:
    """The SRB's mass, CoM (trunk frame) and inertia (about the CoM, trunk frame): go1.xml at the `home` keyframe.

    Cached; returns a fresh copy so callers may modify it.
    """
    c = _nominal_composite_cached()
    return Composite(mass=c.mass, com=c.com.copy(), inertia=c.inertia.copy())


# ---------------------------------------------------------------------------------------------------------------
# Eq. 2 at lambda


@dataclass
class BodyParams:
    """One body's inertial parameters as MuJoCo stores them (body frame): mass, CoM, principal moments and frame."""

    mass: float
    ipos: np.ndarray  # (3,)
    inertia: np.ndarray  # (3,) principal moments
    iquat: np.ndarray  # (4,) principal frame -> body frame

    @property
    def tensor(self) -> np.ndarray:
        r = _quat_to_mat(self.iquat)
        return r @ np.diag(self.inertia) @ r.T


@dataclass
class HomotopyParams:
    """Every robot body's parameters at one lambda, plus the armature of the leg joints."""

    lam: float
    bodies: dict[str, BodyParams]
    armature: np.ndarray  # (12,) leg joint armature
    composite: Composite = field(repr=False)

    @property
    def total_mass(self) -> float:
        return float(sum(b.mass for b in self.bodies.values()))


@dataclass
class FullParams:
    """The lam = 1 parameters read from a compiled model, kept so that lam can be changed again and again."""

    bodies: dict[str, BodyParams]
    armature: np.ndarray
    composite: Composite


def _principal(tensor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Principal moments and the quaternion of their frame (a proper rotation) for a symmetric tensor."""
    w, v = np.linalg.eigh(0.5 * (tensor + tensor.T))
    if np.linalg.det(v) < 0:
        v[:, 0] = -v[:, 0]
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(v).reshape(-1))
    return w, q


def _leg_dof_ids(model: mujoco.MjModel) -> np.ndarray:
    return np.array([model.jnt_dofadr[model.joint(n).id] for n in go1.JOINT_NAMES], dtype=int)


def full_params(model: mujoco.MjModel, qpos: np.ndarray | None = None) -> FullParams:
    """Read the lam = 1 parameters from a model that still holds the MJCF's values, and its composite."""
    bodies = {
        name: BodyParams(
            mass=float(model.body_mass[b]),
            ipos=model.body_ipos[b].copy(),
            inertia=model.body_inertia[b].copy(),
            iquat=model.body_iquat[b].copy(),
        )
        for name, b in zip(go1.BODIES, _body_ids(model, go1.BODIES), strict=True)
    }
    arm = model.dof_armature[_leg_dof_ids(model)].copy()
    comp = composite_of(model, home_qpos(model) if qpos is None else qpos)
    return FullParams(bodies=bodies, armature=arm, composite=comp)


def check_lam(lam: float) -> float:
    lam = float(lam)
    if not (np.isfinite(lam) and 0.0 < lam <= 1.0):
        raise ValueError(f"lambda must be in (0, 1], got {lam}")
    return lam


def params_at(full: FullParams, lam: float, cfg: HomotopyConfig | None = None) -> HomotopyParams:
    """Eq. 2 evaluated at lam. At lam = 1 every body gets back its own stored values exactly."""
    cfg = cfg or HomotopyConfig()
    lam = check_lam(lam)
    comp = full.composite
    out: dict[str, BodyParams] = {}
    for name, p in full.bodies.items():
        if lam == 1.0:
            out[name] = BodyParams(p.mass, p.ipos.copy(), p.inertia.copy(), p.iquat.copy())
        elif name == go1.TRUNK_BODY:
            tensor = lam * p.tensor + (1.0 - lam) * comp.inertia
            moments, quat = _principal(tensor)
            mass = lam * p.mass + (1.0 - lam) * comp.mass
            if cfg.com_interpolation == "linear":
                ipos = lam * p.ipos + (1.0 - lam) * comp.com
            else:
                ipos = (lam * p.mass * p.ipos + (1.0 - lam) * comp.mass * comp.com) / mass
            out[name] = BodyParams(
                mass=mass,
                ipos=ipos,
                inertia=moments,
                iquat=quat,
            )
        else:
            out[name] = BodyParams(lam * p.mass, p.ipos.copy(), lam * p.inertia, p.iquat.copy())
    arm = full.armature * (lam if cfg.scale_armature else 1.0)
    return HomotopyParams(lam=lam, bodies=out, armature=arm, composite=comp)


def _write(
    mass: np.ndarray,
    ipos: np.ndarray,
    inertia: np.ndarray,
    iquat: np.ndarray,
    armature: np.ndarray,
    ids: np.ndarray,
    dofs: np.ndarray,
    params: HomotopyParams,
) -> None:
    for name, b in zip(go1.BODIES, ids, strict=True):
        p = params.bodies[name]
        mass[..., b] = p.mass
        ipos[..., b, :] = p.ipos
        inertia[..., b, :] = p.inertia
        iquat[..., b, :] = p.iquat
    armature[..., dofs] = params.armature


def apply_to_model(model: mujoco.MjModel, params: HomotopyParams) -> None:
    """Write the parameters into a compiled model in place and recompute its derived constants.

    mj_setConst uses an MjData as scratch and overwrites its qpos with qpos0, so it gets a throwaway MjData
    here: callers' simulation states are never touched. Derived quantities in their MjData (subtree CoM, mass
    matrix, ...) become current at their next mj_forward / mj_step.
    """
    ids = _body_ids(model, go1.BODIES)
    _write(
        model.body_mass,
        model.body_ipos,
        model.body_inertia,
        model.body_iquat,
        model.dof_armature,
        ids,
        _leg_dof_ids(model),
        params,
    )
    mujoco.mj_setConst(model, mujoco.MjData(model))


def apply_to_batch(batch: Batch, model: mujoco.MjModel, params: HomotopyParams) -> None:
    """The same for every simulation of a `mujoco.batch.Batch` built from `model`, keeping their states.

    The fields are expanded per simulation (so a later per-copy lambda or randomisation is possible), then
    `set_const` recomputes the derived constants per simulation. Batch.set_const, like mj_setConst, resets the
    simulations' qpos to qpos0, so the state (qpos, qvel, act, warmstart) is saved and restored around it.
    """
    ids = _body_ids(model, go1.BODIES)
    fields = [
        batch.expand(n) for n in ("body_mass", "body_ipos", "body_inertia", "body_iquat", "dof_armature")
    ]
    _write(*fields, ids, _leg_dof_ids(model), params)
    saved = {n: batch.bind(n).copy() for n in ("qpos", "qvel", "act", "qacc_warmstart", "ctrl", "time")}
    batch.set_const()
    for n, v in saved.items():
        batch.bind(n)[:] = v


def lam_model(
    lam: float, model: mujoco.MjModel | None = None, cfg: HomotopyConfig | None = None
) -> mujoco.MjModel:
    """A fresh copy of `model` (default: go1.xml) with Eq. 2 applied at lam; the input model is not modified."""
    base = _nominal_model() if model is None else model
    m = base.__copy__()
    apply_to_model(m, params_at(full_params(base), lam, cfg))
    return m
