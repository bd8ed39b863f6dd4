"""The kinematic part of `FullBodySim.state()` for every copy in one compiled pass.

The env reads the full-body state twice per control period (after the physics, and again after the period's
resets), and its numpy form (`FullBodySim._state_np`: the rotation from the quaternion, the four legs' forward
kinematics, the feet in the world, the world angular velocity) is ~20 array calls on (N, 4, 3) arrays whose cost
is per call, not per copy. This kernel does the same arithmetic per copy and leg (tests/test_fullbody.py checks
the two agree to 1e-12); the numpy form stays the reference and the fallback without numba.
"""

from __future__ import annotations

import numpy as np

from mhit_core.fullbody import kernels

HAVE_NUMBA = kernels.HAVE_NUMBA


def _copy_kinematics(
    qpos: np.ndarray,  # (N, 19)
    qvel: np.ndarray,  # (N, 18)
    i: int,
    hip: np.ndarray,  # (4, 3)
    side_y: np.ndarray,  # (4,)
    l1: float,
    l2: float,
    rot: np.ndarray,  # (9,) out: the base rotation, row-major
    ang: np.ndarray,  # (3,) out: world angular velocity
    feet: np.ndarray,  # (12,) out: foot centres in the world, leg-major
    feet_b: np.ndarray,  # (12,) out: foot centres in the base frame
) -> None:
    """Copy i's kinematics, written into the given rows (both kernels' arithmetic, once)."""
    r = kernels._rotation(qpos[i, 3], qpos[i, 4], qpos[i, 5], qpos[i, 6])
    for a in range(9):
        rot[a] = r[a]
    for a in range(3):  # the free joint's angular velocity is in the body frame
        ang[a] = r[3 * a] * qvel[i, 3] + r[3 * a + 1] * qvel[i, 4] + r[3 * a + 2] * qvel[i, 5]
    for j in range(4):
        k = 7 + 3 * j
        lg = kernels._leg(
            qpos[i, k], qpos[i, k + 1], qpos[i, k + 2], side_y[j], hip[j, 0], hip[j, 1], hip[j, 2], l1, l2
        )
        for a in range(3):
            feet[3 * j + a] = qpos[i, a] + (r[3 * a] * lg[0] + r[3 * a + 1] * lg[1] + r[3 * a + 2] * lg[2])
            feet_b[3 * j + a] = lg[a]


def _state_kernel(
    qpos: np.ndarray,  # (N, 19)
    qvel: np.ndarray,  # (N, 18)
    sens: np.ndarray,  # (N, >= 16): per foot (found, normal)
    hip: np.ndarray,  # (4, 3)
    side_y: np.ndarray,  # (4,)
    l1: float,
    l2: float,
    rot_out: np.ndarray,  # (N, 9) the rotations, row-major
    ang_out: np.ndarray,  # (N, 3) world angular velocity
    feet_out: np.ndarray,  # (N, 12) foot centres in the world, leg-major
    found_out: np.ndarray,  # (N, 4) bool
    feet_b_out: np.ndarray,  # (N, 12) foot centres in the base frame
) -> None:
    for i in range(qpos.shape[0]):
        _copy_kinematics(
            qpos, qvel, i, hip, side_y, l1, l2, rot_out[i], ang_out[i], feet_out[i], feet_b_out[i]
        )
        for j in range(4):
            found_out[i, j] = sens[i, 4 * j] > 0.5


def _pack_kernel(
    qpos: np.ndarray,  # (N, 19)
    qvel: np.ndarray,  # (N, 18)
    sens: np.ndarray,  # (N, 16 + E): per foot (found, normal), then per environment geom its robot contacts
    n_env: int,  # E
    tau: np.ndarray,  # (N, 12) torque commands
    grf: np.ndarray,  # (N, 4, 3) applied GRFs
    nonfinite: np.ndarray,  # (N,) bool
    hip: np.ndarray,
    side_y: np.ndarray,
    l1: float,
    l2: float,
    flat: np.ndarray,  # (N * 78,) float32: pos, rot, lin_vel, ang_vel, feet, grf, proprio blocks, in that order
    flags: np.ndarray,  # (N * 6,) bool: contact (N, 4), trunk_contact (N,), nonfinite (N,) blocks
) -> None:
    n = qpos.shape[0]
    o_rot, o_lin, o_ang, o_feet, o_grf, o_pro = 3 * n, 12 * n, 15 * n, 18 * n, 30 * n, 42 * n
    feet_b = np.empty(12)  # not packed
    for i in range(n):
        _copy_kinematics(
            qpos, qvel, i, hip, side_y, l1, l2, flat[o_rot + 9 * i : o_rot + 9 * i + 9],
            flat[o_ang + 3 * i : o_ang + 3 * i + 3], flat[o_feet + 12 * i : o_feet + 12 * i + 12], feet_b,
        )  # fmt: skip
        for a in range(3):
            flat[3 * i + a] = qpos[i, a]
            flat[o_lin + 3 * i + a] = qvel[i, a]
        feet_found = 0
        for j in range(4):
            for a in range(3):
                flat[o_grf + 12 * i + 3 * j + a] = grf[i, j, a]
            found = sens[i, 4 * j] > 0.5
            flags[4 * i + j] = found
            feet_found += 1 if found else 0
        for k in range(12):
            flat[o_pro + 36 * i + k] = qpos[i, 7 + k]
            flat[o_pro + 36 * i + 12 + k] = qvel[i, 6 + k]
            flat[o_pro + 36 * i + 24 + k] = tau[i, k]
        robot_env = 0.0
        for g in range(n_env):
            robot_env += sens[i, 16 + g]
        flags[4 * n + i] = robot_env > feet_found + 0.5  # a robot contact that is not a foot's
        flags[5 * n + i] = nonfinite[i]


if HAVE_NUMBA:
    _copy_kinematics = kernels.numba.njit(cache=True, nogil=True, inline="always")(_copy_kinematics)
    _compiled = kernels.numba.njit(cache=True, nogil=True)(_state_kernel)
    _pack = kernels.numba.njit(cache=True, nogil=True)(_pack_kernel)


def kinematic_state(
    qpos: np.ndarray, qvel: np.ndarray, sens: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(rot (N, 3, 3), world angular velocity (N, 3), feet in the world (N, 4, 3), foot contact found (N, 4),
    feet in the base frame (N, 4, 3)), as `FullBodySim._kinematic_state_np` computes them. Requires numba."""
    n = qpos.shape[0]
    rot, ang = np.empty((n, 9)), np.empty((n, 3))
    feet, found, feet_b = np.empty((n, 12)), np.empty((n, 4), dtype=bool), np.empty((n, 12))
    _compiled(
        qpos,
        qvel,
        sens,
        kernels._HIP,
        kernels._SIDE_Y,
        kernels._L1,
        kernels._L2,
        rot,
        ang,
        feet,
        found,
        feet_b,
    )
    return rot.reshape(n, 3, 3), ang, feet.reshape(n, 4, 3), found, feet_b.reshape(n, 4, 3)


# `pack_state`'s float blocks: name, shape per copy, offset and width in floats per copy (the kernel's order)
PACKED_FLOATS: tuple[tuple[str, tuple[int, ...], int, int], ...] = (
    ("pos", (3,), 0, 3), ("rot", (3, 3), 3, 9), ("lin_vel", (3,), 12, 3), ("ang_vel", (3,), 15, 3),
    ("feet", (4, 3), 18, 12), ("grf", (4, 3), 30, 12), ("proprio", (36,), 42, 36),
)  # fmt: skip
PACKED_WIDTH = 78


def pack_state(
    qpos: np.ndarray,
    qvel: np.ndarray,
    sens: np.ndarray,
    n_env: int,
    tau: np.ndarray,
    grf: np.ndarray,
    nonfinite: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The whole `BodyState` of N copies in one pass: a float32 buffer of the `PACKED_FLOATS` blocks (each field
    contiguous, N x its width) and a bool buffer of contact (N, 4), trunk contact (N,), non-finite (N,), with the
    values `FullBodySim._compute_state_np` gives (its float64 arithmetic, then float32). Requires numba."""
    n = qpos.shape[0]
    flat, flags = np.empty(n * PACKED_WIDTH, dtype=np.float32), np.empty(n * 6, dtype=np.bool_)
    _pack(
        qpos, qvel, sens, int(n_env), tau, grf, nonfinite, kernels._HIP, kernels._SIDE_Y, kernels._L1, kernels._L2,
        flat, flags,
    )  # fmt: skip
    return flat, flags


__all__ = ["HAVE_NUMBA", "PACKED_FLOATS", "PACKED_WIDTH", "kinematic_state", "pack_state"]
