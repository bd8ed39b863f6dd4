"""MJCF geoms as triangle meshes, so viser can draw the project's own Go1 model.

viser has no MuJoCo loader and no capsule primitive, so every geom of the compiled `MjModel` is turned into a
`trimesh.Trimesh` in its own geom frame (MuJoCo's conventions: capsule and cylinder axes along the geom z,
half-lengths in `geom_size`). The caller places each mesh under its body's frame at `geom_pos`/`geom_quat`,
which keeps the per-step update to one pose per body instead of one per geom.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import trimesh

# A plane of size 0 is infinite in MuJoCo; the viewer draws it as a finite patch this many metres across.
INFINITE_PLANE_HALF_SIZE = 6.0


@dataclass(frozen=True)
class GeomMesh:
    """One geom of the model, ready to draw under its body's frame."""

    geom_id: int
    name: str
    body_id: int
    body_name: str
    geom_type: int
    mesh: trimesh.Trimesh  # in the geom frame
    pos: np.ndarray  # (3,) geom frame in the body frame
    quat: np.ndarray  # (4,) w, x, y, z
    rgba: np.ndarray  # (4,)


def primitive_mesh(geom_type: int, size: np.ndarray, sections: int = 16) -> trimesh.Trimesh | None:
    """A mesh of a MuJoCo primitive in its geom frame, or None for types the viewer does not draw."""
    t = mujoco.mjtGeom
    if geom_type == t.mjGEOM_BOX:
        return trimesh.creation.box(extents=2.0 * np.asarray(size[:3]))
    if geom_type == t.mjGEOM_SPHERE:
        return trimesh.creation.icosphere(subdivisions=2, radius=float(size[0]))
    if geom_type == t.mjGEOM_CAPSULE:
        return trimesh.creation.capsule(
            height=2.0 * float(size[1]), radius=float(size[0]), count=[sections, sections]
        )
    if geom_type == t.mjGEOM_CYLINDER:
        return trimesh.creation.cylinder(
            radius=float(size[0]), height=2.0 * float(size[1]), sections=sections
        )
    if geom_type == t.mjGEOM_ELLIPSOID:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        mesh.apply_scale(np.asarray(size[:3]))
        return mesh
    if geom_type == t.mjGEOM_PLANE:
        hx = float(size[0]) if size[0] > 0 else INFINITE_PLANE_HALF_SIZE
        hy = float(size[1]) if size[1] > 0 else INFINITE_PLANE_HALF_SIZE
        # A thin slab just below z = 0 so that the plane has a visible top face and never hides the feet.
        mesh = trimesh.creation.box(extents=(2 * hx, 2 * hy, 0.002))
        mesh.apply_translation((0.0, 0.0, -0.001))
        return mesh
    return None


def model_geom_meshes(model: mujoco.MjModel, world: bool | None = False) -> list[GeomMesh]:
    """Every drawable geom of `model`.

    `world=False` returns only geoms on moving bodies (the robot), `world=True` only those on the world
    body (floor, wall, platform), `None` all of them.
    """
    out: list[GeomMesh] = []
    for g in range(model.ngeom):
        body = int(model.geom_bodyid[g])
        if world is not None and (body == 0) != world:
            continue
        mesh = primitive_mesh(int(model.geom_type[g]), model.geom_size[g])
        if mesh is None:
            continue
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"
        body_name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body) or f"body{body}"
        out.append(
            GeomMesh(
                geom_id=g,
                name=name,
                body_id=body,
                body_name=body_name,
                geom_type=int(model.geom_type[g]),
                mesh=mesh,
                pos=np.array(model.geom_pos[g], dtype=np.float64),
                quat=np.array(model.geom_quat[g], dtype=np.float64),
                rgba=np.array(model.geom_rgba[g], dtype=np.float64),
            )
        )
    return out


def equivalent_box_dims(mass: float, principal_moments: np.ndarray) -> np.ndarray:
    """Full edge lengths of the uniform box with this mass and these principal moments of inertia.

    A solid box has I_x = m (b^2 + c^2) / 12, so b^2 + c^2 = 12 I_x / m and a^2 = 6 (I_y + I_z - I_x) / m.
    The triangle inequality of a physical inertia keeps every square non-negative (clamped for round-off).
    """
    i = np.asarray(principal_moments, dtype=np.float64)
    sq = 6.0 / mass * (i.sum() - 2.0 * i)
    return np.sqrt(np.clip(sq, 1e-8, None))


def equivalent_ellipsoid_radii(mass: float, principal_moments: np.ndarray) -> np.ndarray:
    """Semi-axes of the uniform solid ellipsoid with this mass and these principal moments.

    A solid ellipsoid has I_x = m (b^2 + c^2) / 5, so a^2 = 5 (I_y + I_z - I_x) / (2 m).
    """
    i = np.asarray(principal_moments, dtype=np.float64)
    sq = 2.5 / mass * (i.sum() - 2.0 * i)
    return np.sqrt(np.clip(sq, 1e-10, None))


def mass_scaled_ellipsoid_radii(mass: float, principal_moments: np.ndarray, density: float) -> np.ndarray:
    """The inertia ellipsoid's proportions at the volume `mass / density`.

    Scaling a leg's mass and inertia by the same lambda (paper Eq. 2) leaves its equivalent ellipsoid
    unchanged, so the drawn size follows the mass: a body of constant density shrinks as lambda takes its
    mass away and the trunk's grows as it takes the mass on.
    """
    if mass <= 0.0:
        return np.full(3, 1e-4)
    shape = equivalent_ellipsoid_radii(mass, principal_moments)
    volume = mass / density
    k = (3.0 * volume / (4.0 * np.pi * float(np.prod(shape)))) ** (1.0 / 3.0)
    return shape * k


def principal_axes(inertia: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Principal moments and a proper rotation (columns = axes) of a symmetric 3x3 inertia tensor."""
    w, v = np.linalg.eigh(0.5 * (inertia + inertia.T))
    if np.linalg.det(v) < 0:
        v[:, 0] = -v[:, 0]
    return w, v
