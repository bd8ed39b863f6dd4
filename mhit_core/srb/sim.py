"""The SRB backend (paper Sec. III-B-1): Eq. 1 plus virtual feet, a kinematic contact rule and world surfaces.

Per control period (`SRBConfig.control_dt`, split into `substeps` physics steps):

1. Swing feet (the plan says swing) are massless: each goes straight to its target, clipped first to the leg
   workspace (a sphere of `workspace_radius` about the leg's shoulder, the thigh joint in the home pose) and then
   pushed out of every surface so that its centre is at least one foot radius from it (no penetration).
2. Stance feet stay where they touched down ("pinned"). A stance foot not yet in contact moves rigidly with the
   base (its leg holds its pose, paper-notes item 4) until it touches a surface; it is then placed on the surface
   and pinned. A pinned foot that leaves the workspace (the body moved too far from it) is released and dragged
   onto the workspace sphere: a leg cannot push from a point it cannot reach.
3. Contact is kinematic: a foot is in contact when its centre is less than `foot_radius + contact_margin` from a
   surface (floor, wall, platform: axis-aligned boxes from the `SceneConfig` the full-body model uses).
4. The commanded GRF of a stance foot in contact is projected onto the friction cone of the surface it touches
   (its own normal; `control.project_friction_cone`, mu and the bound `f_max` configurable) and applied; every
   other foot gets no force.
5. Eq. 1 advances the body (srb/dynamics.py). The trunk is a box (`trunk_half_extents`) whose corners are tested
   against the surfaces every substep: `trunk_contact` is true if any corner entered a surface during the period.
6. Non-finite states are detected per environment, reset to the standing pose and reported in `nonfinite`.

Everything is batched: N environments x 4 feet in tensors, no Python loop over environments or feet.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from mhit_core.control import project_friction_cone
from mhit_core.robot import go1
from mhit_core.robot.scenes import SceneConfig
from mhit_core.srb.dynamics import (
    GRAVITY,
    RigidBodyParams,
    angular_momentum,
    angular_velocity,
    contact_wrench,
    cross,
    mtv,
    mv,
    rigid_body_step,
)
from mhit_core.state import BodyInit, BodyState, LegCommand

DTYPES = {"float32": torch.float32, "float64": torch.float64}


@dataclass
class SRBConfig:
    """Choices of the SRB simulator the paper leaves open (JSON-serialisable; documented in docs/srb.md)."""

    control_dt: float = 0.02  # s, policy period (50 Hz)
    substeps: int = 4  # physics steps per control period (5 ms each)
    mu: float | None = None  # friction coefficient of the cone; None = the scene's friction
    f_max: float = 250.0  # N, bound on the norm of one foot's GRF (about 2 x body weight)
    foot_radius: float = go1.FOOT_RADIUS  # m
    contact_margin: float = 0.002  # m, slack of the kinematic contact rule (see docs/srb.md)
    workspace_radius: float = 0.40  # m, leg workspace sphere about the shoulder (thigh + calf = 0.426 m)
    trunk_half_extents: tuple[float, float, float] = (0.25, 0.09, 0.057)  # m, trunk collision box
    gravity: tuple[float, float, float] = GRAVITY
    dtype: str = "float32"
    compile: bool = False  # torch.compile the substep loop (fuses ~100 small ops; first call compiles)
    scene: SceneConfig = field(default_factory=SceneConfig)

    def __post_init__(self) -> None:
        if isinstance(self.scene, dict):
            self.scene = SceneConfig(**self.scene)
        if not self.control_dt > 0:
            raise ValueError(f"control_dt must be > 0, got {self.control_dt}")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"substeps must be an integer >= 1, got {self.substeps}")
        if self.mu is not None and not self.mu > 0:
            raise ValueError(f"mu must be > 0, got {self.mu}")
        for name in ("f_max", "foot_radius", "workspace_radius"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {tuple(DTYPES)}, got {self.dtype!r}")
        self.trunk_half_extents = tuple(float(x) for x in self.trunk_half_extents)
        self.gravity = tuple(float(x) for x in self.gravity)

    @property
    def sim_dt(self) -> float:
        return self.control_dt / self.substeps

    @property
    def friction(self) -> float:
        return float(self.scene.friction if self.mu is None else self.mu)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# --- surfaces ----------------------------------------------------------------------------------------------

FLOOR_EXTENT = 1.0e3  # m, half-size of the floor box (an infinite plane for every practical purpose)


def scene_boxes(scene: SceneConfig) -> np.ndarray:
    """The scene's contact surfaces as axis-aligned boxes (K, 2, 3): [lower corner, upper corner].

    Same geometry as `robot/scenes.py` builds for MuJoCo: floor top at z = 0, the wall's face at x =
    `wall_distance`, the platform's top at `platform_height` over [platform_near_x, + platform_depth].
    """
    e = FLOOR_EXTENT
    boxes = [[[-e, -e, -1.0], [e, e, 0.0]]]
    if scene.kind in ("wall", "wall_platform"):
        w = scene.wall_width / 2
        x0 = scene.wall_distance
        boxes.append([[x0, -w, 0.0], [x0 + scene.wall_thickness, w, scene.wall_height]])
    if scene.kind == "wall_platform":
        w = scene.wall_width / 2
        x0 = scene.platform_near_x
        boxes.append([[x0, -w, 0.0], [x0 + scene.platform_depth, w, scene.platform_height]])
    return np.asarray(boxes, dtype=float)


_FACE_NORMALS = (
    (-1.0, 0.0, 0.0),
    (0.0, -1.0, 0.0),
    (0.0, 0.0, -1.0),
    (1.0, 0.0, 0.0),
    (0.0, 1.0, 0.0),
    (0.0, 0.0, 1.0),
)


def surface_distance(
    points: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, face_normals: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed distance from points (..., 3) to the nearest of K boxes (lo, hi: (K, 3)) and its outward normal.

    Outside a box the distance is to its closest point and the normal points from there to the point; inside,
    the distance is minus the depth below the nearest face and the normal is that face's. Returns d (...,) and
    n (..., 3) for the nearest box.
    """
    p = points.unsqueeze(-2)  # (..., 1, 3)
    q = torch.maximum(torch.minimum(p, hi), lo)
    diff = p - q
    d_out = diff.norm(dim=-1)  # (..., K)
    depth, face = torch.cat([p - lo, hi - p], dim=-1).min(dim=-1)
    outside = d_out > 0
    d = torch.where(outside, d_out, -depth)
    n = torch.where(outside.unsqueeze(-1), diff / d_out.clamp_min(1e-9).unsqueeze(-1), face_normals[face])
    if lo.shape[0] == 1:
        return d.squeeze(-1), n.squeeze(-2)
    d_min, k = d.min(dim=-1)
    n_min = torch.gather(n, -2, k[..., None, None].expand(*k.shape, 1, 3)).squeeze(-2)
    return d_min, n_min


def inside_any(points: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """Whether each point (..., 3) lies strictly inside any of the boxes: (...,) bool."""
    p = points.unsqueeze(-2)
    return ((p > lo) & (p < hi)).all(-1).any(-1)


def project_onto_sphere_ball(points: torch.Tensor, centres: torch.Tensor, radius: float) -> torch.Tensor:
    """Clip points into balls of `radius` about `centres` (both (..., 3)): inside unchanged, outside onto the
    sphere along the ray from the centre."""
    d = points - centres
    r = d.norm(dim=-1, keepdim=True)
    scale = torch.where(r > radius, radius / r.clamp_min(1e-9), torch.ones_like(r))
    return centres + d * scale


# --- the backend -------------------------------------------------------------------------------------------


class SRBSim:
    """N single rigid bodies with four virtual feet each; implements `mhit_core.state.Backend`."""

    def __init__(
        self,
        num_envs: int,
        cfg: SRBConfig | None = None,
        device: torch.device | str = "cpu",
        params: RigidBodyParams | None = None,
    ) -> None:
        self.cfg = cfg or SRBConfig()
        self.num_envs = int(num_envs)
        self.device = torch.device(device)
        self.dtype = DTYPES[self.cfg.dtype]
        self.control_dt = float(self.cfg.control_dt)
        self.sim_dt = self.cfg.sim_dt
        n, dev, dt = self.num_envs, self.device, self.dtype
        params = params if params is not None else RigidBodyParams.from_composite(dtype=dt, device=dev)
        self.params = params.to(dt, dev)
        self.mass = float(self.params.mass)
        self.com_b = self.params.com
        self.inertia = self.params.inertia
        self.inertia_inv = torch.linalg.inv(self.inertia)
        self.gravity = torch.tensor(self.cfg.gravity, dtype=dt, device=dev)
        self.mu = self.cfg.friction
        boxes = torch.as_tensor(scene_boxes(self.cfg.scene), dtype=dt, device=dev)
        self.box_lo, self.box_hi = boxes[:, 0].contiguous(), boxes[:, 1].contiguous()
        self.face_normals = torch.tensor(_FACE_NORMALS, dtype=dt, device=dev)
        hx, hy, hz = self.cfg.trunk_half_extents
        corners = [[sx * hx, sy * hy, sz * hz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
        self.trunk_corners_b = torch.tensor(corners, dtype=dt, device=dev)  # (8, 3)
        self.shoulders_b = torch.as_tensor(
            go1.HIP_OFFSETS + np.stack([np.zeros(4), go1.LEG_SIDE * go1.THIGH_OFFSET, np.zeros(4)], 1),
            dtype=dt,
            device=dev,
        )  # (4, 3) thigh joints in the home pose: the centre of each leg's workspace
        # Home stance centred under the composite CoM (a 2 mm shift of go1.NOMINAL_FEET), so that four equal
        # vertical forces m g / 4 balance the body exactly (tests/test_srb_sim.py).
        shift = torch.zeros(3, dtype=dt, device=dev)
        shift[:2] = self.com_b[:2]
        self.nominal_feet_b = torch.as_tensor(go1.NOMINAL_FEET, dtype=dt, device=dev) + shift  # (4, 3)
        self.home_height = float(go1.HOME_HEIGHT)

        z3 = torch.zeros(n, 3, dtype=dt, device=dev)
        self.com_pos = z3.clone()
        self.com_vel = z3.clone()
        self.rot = torch.eye(3, dtype=dt, device=dev).repeat(n, 1, 1)
        self.ang_mom = z3.clone()
        self.feet = torch.zeros(n, 4, 3, dtype=dt, device=dev)
        self.feet_b_hold = self.nominal_feet_b.expand(
            n, 4, 3
        ).clone()  # base-frame pose of unpinned stance feet
        self.pinned = torch.zeros(n, 4, dtype=torch.bool, device=dev)
        self.contact = torch.zeros(n, 4, dtype=torch.bool, device=dev)
        self.foot_normal = torch.zeros(n, 4, 3, dtype=dt, device=dev)
        self.grf = torch.zeros(n, 4, 3, dtype=dt, device=dev)
        self.trunk_contact = torch.zeros(n, dtype=torch.bool, device=dev)
        self.nonfinite = torch.zeros(n, dtype=torch.bool, device=dev)
        self.nonfinite_total = 0
        self._substeps_fn = self._substeps
        if self.cfg.compile:
            self._substeps_fn = torch.compile(self._substeps, dynamic=False)
        self.reset(torch.arange(n, device=dev), self.standing_init(n))

    # -- geometry helpers ---------------------------------------------------------------------------------

    def base_pos(self) -> torch.Tensor:
        return self.com_pos - mv(self.rot, self.com_b.expand_as(self.com_pos))

    def surface(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Signed distance and normal of the nearest surface for points (..., 3)."""
        return surface_distance(points, self.box_lo, self.box_hi, self.face_normals)

    def push_out(self, points: torch.Tensor, clearance: float) -> torch.Tensor:
        """Move points (..., 3) out of the surfaces until they are at least `clearance` from them."""
        d, n = self.surface(points)
        return points + n * (clearance - d).clamp_min(0.0).unsqueeze(-1)

    def standing_init(self, n: int) -> BodyInit:
        """Upright at the origin on four feet, at rest: the home pose (feet just touching the floor)."""
        dt, dev = self.dtype, self.device
        pos = torch.zeros(n, 3, dtype=dt, device=dev)
        pos[:, 2] = self.home_height
        return BodyInit(
            pos=pos,
            rot=torch.eye(3, dtype=dt, device=dev).repeat(n, 1, 1),
            lin_vel=torch.zeros(n, 3, dtype=dt, device=dev),
            ang_vel=torch.zeros(n, 3, dtype=dt, device=dev),
        )

    # -- Backend protocol ---------------------------------------------------------------------------------

    def reset(self, ids: torch.Tensor, init: BodyInit) -> None:
        """Place the bodies `ids` at `init` (base-origin state) with the feet at their nominal stance points,
        pushed out of any surface; feet that touch a surface start pinned."""
        if ids.dtype == torch.bool:
            ids = ids.nonzero().squeeze(-1)
        if ids.numel() == 0:
            return
        dt = self.dtype
        pos, rot = init.pos.to(dt), init.rot.to(dt)
        lin_vel, ang_vel = init.lin_vel.to(dt), init.ang_vel.to(dt)
        com_off = mv(rot, self.com_b.expand_as(pos))
        self.com_pos[ids] = pos + com_off
        self.com_vel[ids] = lin_vel + cross(ang_vel, com_off)  # v_com = v_base + w x (R c)
        self.rot[ids] = rot
        self.ang_mom[ids] = angular_momentum(rot, ang_vel, self.inertia)
        feet = pos.unsqueeze(1) + mv(rot.unsqueeze(1), self.nominal_feet_b.expand(len(ids), 4, 3))
        feet = self.push_out(feet, self.cfg.foot_radius)
        d, n = self.surface(feet)
        self.feet[ids] = feet
        self.feet_b_hold[ids] = self.nominal_feet_b.expand(len(ids), 4, 3)
        touching = d < self.cfg.foot_radius + self.cfg.contact_margin
        self.pinned[ids] = touching
        self.contact[ids] = touching
        self.foot_normal[ids] = n
        self.grf[ids] = 0.0
        self.trunk_contact[ids] = False

    def step(self, cmd: LegCommand) -> None:
        """Advance every environment by one control period under `cmd` (world-frame GRFs and swing targets)."""
        cfg = self.cfg
        stance = cmd.stance.to(torch.bool)
        grf_cmd = cmd.grf.to(self.dtype)
        target = cmd.foot_target.to(self.dtype)
        base = self.base_pos()
        # 1. Swing feet go to their clipped targets; they are no longer pinned.
        shoulders = base.unsqueeze(1) + mv(self.rot.unsqueeze(1), self.shoulders_b.expand_as(target))
        clipped = project_onto_sphere_ball(target, shoulders, cfg.workspace_radius)
        clipped = self.push_out(clipped, cfg.foot_radius)
        swing = ~stance
        self.feet = torch.where(swing.unsqueeze(-1), clipped, self.feet)
        self.pinned = self.pinned & stance
        # Stance feet not yet pinned hold their current pose in the base frame.
        self.feet_b_hold = mtv(self.rot.unsqueeze(1), self.feet - base.unsqueeze(1))
        out = self._substeps_fn(
            self.com_pos, self.com_vel, self.rot, self.ang_mom, self.feet, self.pinned, stance, grf_cmd,
            self.feet_b_hold,
        )  # fmt: skip
        self.com_pos, self.com_vel, self.rot, self.ang_mom, self.feet, self.pinned = out[:6]
        self.contact, self.foot_normal, self.grf, self.trunk_contact = out[6:]
        self._guard_nonfinite()

    def state(self) -> BodyState:
        base = self.base_pos()
        w = angular_velocity(self.rot, self.ang_mom, self.inertia_inv)
        lin_vel = self.com_vel - cross(w, mv(self.rot, self.com_b.expand_as(base)))  # base-origin velocity
        return BodyState(
            pos=base,
            rot=self.rot,
            lin_vel=lin_vel,
            ang_vel=w,
            feet=self.feet,
            contact=self.contact,
            grf=self.grf,
            trunk_contact=self.trunk_contact,
            nonfinite=self.nonfinite,
        )

    # -- internals ----------------------------------------------------------------------------------------

    def _substeps(
        self,
        com_pos: torch.Tensor,
        com_vel: torch.Tensor,
        rot: torch.Tensor,
        ang_mom: torch.Tensor,
        feet: torch.Tensor,
        pinned: torch.Tensor,
        stance: torch.Tensor,
        grf_cmd: torch.Tensor,
        feet_b_hold: torch.Tensor,
    ) -> tuple[torch.Tensor, ...]:
        """The physics steps of one control period, a pure function of tensors (so it can be compiled)."""
        cfg = self.cfg
        r_foot, margin, radius = cfg.foot_radius, cfg.contact_margin, cfg.workspace_radius
        h = self.sim_dt
        com_b = self.com_b.expand_as(com_pos)
        trunk_hit = torch.zeros_like(stance[:, 0])
        contact = torch.zeros_like(stance)
        normal = torch.zeros_like(feet)
        grf = torch.zeros_like(feet)
        for _ in range(cfg.substeps):
            d, normal = self.surface(feet)
            contact = d < r_foot + margin
            touch = stance & ~pinned & contact
            # Touch-down: place the foot on the surface it reached, then pin it there.
            feet = torch.where(
                touch.unsqueeze(-1), feet + normal * (r_foot - d).clamp_min(0.0).unsqueeze(-1), feet
            )
            pinned = pinned | touch
            active = (stance & contact).unsqueeze(-1)
            grf = torch.where(active, project_friction_cone(grf_cmd, normal, self.mu, cfg.f_max), 0.0)
            force, torque = contact_wrench(com_pos, feet, grf)
            com_pos, com_vel, rot, ang_mom = rigid_body_step(
                com_pos, com_vel, rot, ang_mom, force, torque, self.mass, self.inertia_inv, self.gravity, h
            )
            base = com_pos - mv(rot, com_b)
            rot4 = rot.unsqueeze(1)
            # Stance feet that have not touched down move with the body.
            held = base.unsqueeze(1) + mv(rot4, feet_b_hold)
            feet = torch.where((stance & ~pinned).unsqueeze(-1), held, feet)
            # Leg workspace: a pinned foot the body moved away from is released onto the workspace sphere.
            shoulders = base.unsqueeze(1) + mv(rot4, self.shoulders_b.expand_as(feet))
            reach = (feet - shoulders).norm(dim=-1)
            lost = pinned & (reach > radius)
            pinned = pinned & ~lost
            feet = torch.where(lost.unsqueeze(-1), project_onto_sphere_ball(feet, shoulders, radius), feet)
            feet_b_hold = torch.where(lost.unsqueeze(-1), mtv(rot4, feet - base.unsqueeze(1)), feet_b_hold)
            corners = base.unsqueeze(1) + mv(rot4, self.trunk_corners_b.expand(com_pos.shape[0], 8, 3))
            trunk_hit = trunk_hit | inside_any(corners, self.box_lo, self.box_hi).any(-1)
        d, normal = self.surface(feet)
        contact = d < r_foot + margin
        return com_pos, com_vel, rot, ang_mom, feet, pinned, contact, normal, grf, trunk_hit

    def _guard_nonfinite(self) -> None:
        bad = ~(
            torch.isfinite(self.com_pos).all(-1)
            & torch.isfinite(self.com_vel).all(-1)
            & torch.isfinite(self.ang_mom).all(-1)
            & torch.isfinite(self.rot).flatten(1).all(-1)
            & torch.isfinite(self.feet).flatten(1).all(-1)
        )
        self.nonfinite = bad
        if bool(bad.any()):
            ids = bad.nonzero().squeeze(-1)
            self.nonfinite_total += int(ids.numel())
            self.reset(ids, self.standing_init(int(ids.numel())))
            self.nonfinite = bad


def make_srb_backend(
    num_envs: int, cfg: SRBConfig | None = None, device: torch.device | str = "cpu"
) -> SRBSim:
    return SRBSim(num_envs, cfg, device)


__all__ = [
    "SRBConfig",
    "SRBSim",
    "inside_any",
    "make_srb_backend",
    "project_onto_sphere_ball",
    "scene_boxes",
    "surface_distance",
]
