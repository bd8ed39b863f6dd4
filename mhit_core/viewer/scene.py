"""What the viewer draws: the world, the full-body Go1, the SRB, feet, GRF arrows and CoM trails (paper Fig. 5).

Each robot lives in a *lane*: a root frame `/lane<i>` offset sideways (side by side) or at the origin (overlaid,
the SRB then drawn as a translucent ghost). Under it everything is in that robot's own world coordinates. The
motion's scene (floor, wall, platform) is drawn once at the origin: its walls and platform span `wall_width`
along y, so every lane stands in front of the same wall (one copy per lane would z-fight where they overlap).

Node names, which tests and users can rely on:
  /world/<geom>                         static scene geoms of the model (floor, wall, platform), drawn once
  /lane<i>/fullbody/<body>/<geom>       one mesh per MJCF geom, under a frame posed from MuJoCo's kinematics
  /lane<i>/fullbody/<body>/inertia      the body's inertia ellipsoid (size follows its mass, see meshes.py)
  /lane<i>/srb/base/box                 the SRB box with the composite inertia's proportions
  /lane<i>/srb/feet/<leg>               the SRB's four virtual feet
  /lane<i>/grf                          GRF arrows at the stance feet
  /lane<i>/com_line                     the CoM trajectory
  /lane<i>/label                        name, time, phase and lambda
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import mujoco
import numpy as np
import viser

from mhit_core.homotopy import Composite
from mhit_core.robot import go1
from mhit_core.viewer.meshes import (
    equivalent_box_dims,
    mass_scaled_ellipsoid_radii,
    model_geom_meshes,
    principal_axes,
)
from mhit_core.viewer.playback import Snapshot

RGB = tuple[int, int, int]


@dataclass
class SceneStyle:
    """Drawing choices (JSON-serialisable; documented in docs/viewer.md)."""

    lane_spacing: float = 1.2  # m between lanes, side by side along y
    trail_points: int = 600  # CoM trail length (control steps)
    trail_thickness: float = 0.008  # m
    grf_scale: float = 0.004  # m of arrow per N
    inertia_density: float = (
        2500.0  # kg/m^3 of the drawn ellipsoids (size follows the mass); ~ the trunk box at λ→0
    )
    show_inertia: bool = True
    ghost_opacity: float = 0.35  # the SRB in overlay mode
    foot_color: RGB = (40, 40, 45)
    contact_color: RGB = (235, 60, 50)
    srb_color: RGB = (70, 130, 220)
    inertia_color: RGB = (250, 180, 40)
    grf_color: RGB = (235, 60, 50)

    def to_dict(self) -> dict:
        return asdict(self)


LANE_COLORS: tuple[RGB, ...] = ((30, 120, 230), (230, 120, 30), (40, 170, 80), (170, 60, 190), (200, 60, 60))

_BODY_COLORS: dict[str, RGB] = {"trunk": (70, 72, 80), "hip": (200, 200, 205), "thigh": (90, 92, 100)}
_DEFAULT_BODY_COLOR: RGB = (160, 162, 170)


def quat_from_mat(rot: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(rot, dtype=np.float64).reshape(-1))
    return q


def _body_color(body_name: str) -> RGB:
    for key, color in _BODY_COLORS.items():
        if body_name == key or body_name.endswith("_" + key):
            return color
    return _DEFAULT_BODY_COLOR


def _rgb(rgba: np.ndarray) -> RGB:
    return tuple(int(255 * float(c)) for c in rgba[:3])  # type: ignore[return-value]


class WorldDrawing:
    """The motion's static scene, drawn from the world body's geoms of the model (what the physics collides with)."""

    def __init__(self, server: viser.ViserServer, model: mujoco.MjModel, root: str) -> None:
        self.handles: dict[str, viser.SceneNodeHandle] = {}
        for g in model_geom_meshes(model, world=True):
            name = f"{root}/world/{g.name}"
            is_plane = g.geom_type == mujoco.mjtGeom.mjGEOM_PLANE
            self.handles[g.name] = server.scene.add_mesh_simple(
                name,
                vertices=g.mesh.vertices.astype(np.float32),
                faces=g.mesh.faces.astype(np.uint32),
                color=(170, 176, 184) if is_plane else _rgb(g.rgba),
                position=g.pos,
                wxyz=g.quat,
                flat_shading=True,
                cast_shadow=not is_plane,
            )
            if is_plane:
                extent = 2.0 * float(np.abs(g.mesh.vertices[:, :2]).max())
                server.scene.add_grid(
                    f"{root}/world/{g.name}_grid",
                    width=extent,
                    height=extent,
                    cell_size=0.25,
                    section_size=1.0,
                    position=(g.pos[0], g.pos[1], g.pos[2] + 0.0005),
                )


class FullBodyDrawing:
    """The Go1 from its MJCF geoms; one frame per body posed by MuJoCo's forward kinematics of a `qpos`."""

    def __init__(
        self, server: viser.ViserServer, model: mujoco.MjModel, root: str, style: SceneStyle
    ) -> None:
        self.model = model
        self.style = style
        self.data = mujoco.MjData(model)
        self.root = f"{root}/fullbody"
        self.body_ids = np.array([model.body(n).id for n in go1.BODIES], dtype=int)
        self.frames: dict[str, viser.FrameHandle] = {}
        self.geoms: dict[str, viser.MeshHandle] = {}
        self.inertia: dict[str, viser.IcosphereHandle] = {}
        self.foot_geoms: list[viser.MeshHandle] = []
        for body in go1.BODIES:
            self.frames[body] = server.scene.add_frame(f"{self.root}/{body}", show_axes=False)
        for g in model_geom_meshes(model, world=False):
            self.geoms[g.name] = server.scene.add_mesh_simple(
                f"{self.root}/{g.body_name}/{g.name}",
                vertices=g.mesh.vertices.astype(np.float32),
                faces=g.mesh.faces.astype(np.uint32),
                color=style.foot_color if g.name in go1.FOOT_GEOMS else _body_color(g.body_name),
                position=g.pos,
                wxyz=g.quat,
            )
        self.foot_geoms = [self.geoms[n] for n in go1.FOOT_GEOMS]
        for body, b in zip(go1.BODIES, self.body_ids, strict=True):
            self.inertia[body] = server.scene.add_icosphere(
                f"{self.root}/{body}/inertia",
                radius=1.0,
                color=style.inertia_color,
                subdivisions=2,
                opacity=0.35,
                position=model.body_ipos[b],
                wxyz=model.body_iquat[b],
                scale=tuple(self._radii(model, b)),
                visible=style.show_inertia,
                cast_shadow=False,
            )
        self._contact = np.zeros(4, dtype=bool)

    def _radii(self, model: mujoco.MjModel, b: int) -> np.ndarray:
        return mass_scaled_ellipsoid_radii(
            float(model.body_mass[b]), model.body_inertia[b], self.style.inertia_density
        )

    def refresh_inertia(self, model: mujoco.MjModel) -> dict[str, np.ndarray]:
        """Redraw every body's inertia ellipsoid from `model` (after lambda moved mass); returns the radii."""
        out = {}
        for body, b in zip(go1.BODIES, self.body_ids, strict=True):
            radii = self._radii(model, b)
            h = self.inertia[body]
            h.scale = tuple(float(r) for r in radii)
            h.position = tuple(model.body_ipos[b])
            h.wxyz = tuple(model.body_iquat[b])
            out[body] = radii
        return out

    def show_inertia(self, visible: bool) -> None:
        for h in self.inertia.values():
            h.visible = visible

    def pose(self, qpos: np.ndarray) -> None:
        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)
        for body, b in zip(go1.BODIES, self.body_ids, strict=True):
            f = self.frames[body]
            f.position = self.data.xpos[b].copy()  # copies: the handle keeps what it is given
            f.wxyz = self.data.xquat[b].copy()

    def body_pose(self, body: str) -> tuple[np.ndarray, np.ndarray]:
        f = self.frames[body]
        return np.array(f.position, dtype=float), np.array(f.wxyz, dtype=float)

    def set_contact(self, contact: np.ndarray) -> None:
        contact = np.asarray(contact, dtype=bool)
        for i in np.flatnonzero(contact != self._contact):
            self.foot_geoms[i].color = self.style.contact_color if contact[i] else self.style.foot_color
        self._contact = contact.copy()

    def set_opacity(self, opacity: float | None) -> None:
        for h in self.geoms.values():
            h.opacity = opacity


class SrbDrawing:
    """The single rigid body: a uniform box with the composite's mass and inertia, and four virtual feet.

    The box sits at the composite CoM `c_comp` in the base frame, along the composite's principal axes, with edge
    lengths of the uniform box of equal inertia (meshes.equivalent_box_dims): what the SRB model "is".
    """

    def __init__(
        self, server: viser.ViserServer, composite: Composite, root: str, style: SceneStyle, color: RGB
    ) -> None:
        self.style = style
        moments, axes = principal_axes(composite.inertia)
        self.dims = equivalent_box_dims(composite.mass, moments)
        self.base = server.scene.add_frame(f"{root}/srb/base", show_axes=False)
        self.box = server.scene.add_box(
            f"{root}/srb/base/box",
            color=color,
            dimensions=tuple(float(d) for d in self.dims),
            position=composite.com,
            wxyz=quat_from_mat(axes),
            flat_shading=False,
        )
        server.scene.add_frame(
            f"{root}/srb/base/axes", show_axes=True, axes_length=0.12, axes_radius=0.006, origin_radius=0.012
        )
        self.feet = [
            server.scene.add_icosphere(
                f"{root}/srb/feet/{leg}", radius=go1.FOOT_RADIUS, color=style.foot_color, subdivisions=2
            )
            for leg in go1.LEGS
        ]
        self._contact = np.zeros(4, dtype=bool)

    def pose(self, pos: np.ndarray, rot: np.ndarray, feet: np.ndarray) -> None:
        self.base.position = pos
        self.base.wxyz = quat_from_mat(rot)
        for h, p in zip(self.feet, feet, strict=True):
            h.position = p

    def set_contact(self, contact: np.ndarray) -> None:
        contact = np.asarray(contact, dtype=bool)
        for i in np.flatnonzero(contact != self._contact):
            self.feet[i].color = self.style.contact_color if contact[i] else self.style.foot_color
        self._contact = contact.copy()

    def set_opacity(self, opacity: float | None) -> None:
        self.box.opacity = opacity


class GrfArrows:
    """Arrows from each stance foot along the applied GRF, `grf_scale` metres per newton."""

    def __init__(self, server: viser.ViserServer, root: str, style: SceneStyle) -> None:
        self.scale = style.grf_scale
        self.handle = server.scene.add_arrows(
            f"{root}/grf",
            points=np.zeros((1, 2, 3), dtype=np.float32) + np.array([0, 0, 1e-3]) * np.array([[0], [1]]),
            colors=style.grf_color,
            shaft_radius=0.006,
            head_radius=0.016,
            head_length=0.035,
            visible=False,
        )
        self.count = 0

    def update(self, feet: np.ndarray, grf: np.ndarray, contact: np.ndarray) -> None:
        mag = np.linalg.norm(grf, axis=-1)
        on = np.asarray(contact, dtype=bool) & (mag > 1e-3)
        self.count = int(on.sum())
        if not on.any():
            if self.handle.visible:
                self.handle.visible = False
            return
        pts = np.stack([feet[on], feet[on] + self.scale * grf[on]], axis=1).astype(np.float32)
        self.handle.points = pts
        if not self.handle.visible:
            self.handle.visible = True


class ComTrail:
    """The CoM trajectory as connected line segments (paper Fig. 5)."""

    def __init__(self, server: viser.ViserServer, root: str, style: SceneStyle, color: RGB) -> None:
        self.handle = server.scene.add_line_segments(
            f"{root}/com_line",
            points=np.zeros((1, 2, 3), dtype=np.float32),
            colors=color,
            thickness=style.trail_thickness,
        )
        self.num_points = 0

    def update(self, path: np.ndarray) -> None:
        self.num_points = len(path)
        if len(path) < 2:
            path = np.repeat(path.reshape(-1, 3)[:1], 2, axis=0) if len(path) else np.zeros((2, 3))
        segs = np.stack([path[:-1], path[1:]], axis=1).astype(np.float32)
        self.handle.points = segs


class LaneDrawing:
    """One robot's lane: its root frame, scene copy, body (full body or SRB), GRF arrows, CoM trail and label."""

    def __init__(
        self,
        server: viser.ViserServer,
        index: int,
        title: str,
        kind: str,
        model: mujoco.MjModel,
        composite: Composite,
        style: SceneStyle,
    ) -> None:
        self.index = index
        self.title = title
        self.kind = kind
        self.style = style
        self.root = f"/lane{index}"
        self.color = LANE_COLORS[index % len(LANE_COLORS)]
        self.frame = server.scene.add_frame(self.root, show_axes=False)
        self.fullbody: FullBodyDrawing | None = None
        self.srb: SrbDrawing | None = None
        if kind == "fullbody":
            self.fullbody = FullBodyDrawing(server, model, self.root, style)
        else:
            self.srb = SrbDrawing(server, composite, self.root, style, style.srb_color)
        self.grf = GrfArrows(server, self.root, style)
        self.trail = ComTrail(server, self.root, style, self.color)
        self._label_lift = 0.45
        self.label = server.scene.add_label(
            f"{self.root}/label", title, position=(0.0, 0.0, 0.75), anchor="bottom-center"
        )

    def place(self, offset_y: float, ghost: bool) -> None:
        self.frame.position = (0.0, float(offset_y), 0.0)
        self._label_lift = 0.45 + (0.12 * self.index if ghost else 0.0)  # overlaid lanes: stack the labels
        body = self.srb or self.fullbody
        if body is not None:
            body.set_opacity(self.style.ghost_opacity if ghost and self.kind == "srb" else None)

    def draw(self, snap: Snapshot, path: np.ndarray) -> None:
        if self.fullbody is not None and snap.qpos is not None:
            self.fullbody.pose(snap.qpos)
            self.fullbody.set_contact(snap.contact)
        elif self.srb is not None:
            self.srb.pose(snap.pos, snap.rot, snap.feet)
            self.srb.set_contact(snap.contact)
        self.grf.update(snap.feet, snap.grf, snap.contact)
        self.trail.update(path)
        self.label.position = (float(snap.pos[0]), float(snap.pos[1]), float(snap.pos[2]) + self._label_lift)
        lam = "SRB" if self.kind == "srb" else f"λ {snap.lam:.3f}"
        self.label.text = f"{self.title}\nt {snap.t:5.2f} s · phase {snap.phase:4.2f} · {lam}"
