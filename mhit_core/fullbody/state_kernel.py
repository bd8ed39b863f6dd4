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


def _state_kernel(
    qpos: np.ndarray,  # (N, 19)
    qvel: np.ndarray,  # (N, 18)
    sens: np.ndarray,  # (N, >= 16): per foot (found, normal)
    hip: np.ndarray,  # (4, 3)
    side_y: np.ndarray,  # (4,)
    l1: float,
    l2: float,
    rot_out: np.ndarray,  # (N, 3, 3)
    ang_out: np.ndarray,  # (N, 3) world angular velocity
    feet_out: np.ndarray,  # (N, 4, 3) foot centres in the world
    found_out: np.ndarray,  # (N, 4) bool
    feet_b_out: np.ndarray,  # (N, 4, 3) foot centres in the base frame
) -> None:
    for i in range(qpos.shape[0]):
        r = kernels._rotation(qpos[i, 3], qpos[i, 4], qpos[i, 5], qpos[i, 6])
        for a in range(3):
            for b in range(3):
                rot_out[i, a, b] = r[3 * a + b]
        w0, w1, w2 = (
            qvel[i, 3],
            qvel[i, 4],
            qvel[i, 5],
        )  # the free joint's angular velocity is in the body frame
        for a in range(3):
            ang_out[i, a] = r[3 * a] * w0 + r[3 * a + 1] * w1 + r[3 * a + 2] * w2
        for j in range(4):
            k = 7 + 3 * j
            lg = kernels._leg(
                qpos[i, k], qpos[i, k + 1], qpos[i, k + 2], side_y[j], hip[j, 0], hip[j, 1], hip[j, 2], l1, l2
            )
            for a in range(3):
                feet_out[i, j, a] = qpos[i, a] + (
                    r[3 * a] * lg[0] + r[3 * a + 1] * lg[1] + r[3 * a + 2] * lg[2]
                )
                feet_b_out[i, j, a] = lg[a]
            found_out[i, j] = sens[i, 4 * j] > 0.5


if HAVE_NUMBA:
    _compiled = kernels.numba.njit(cache=True, nogil=True)(_state_kernel)


def kinematic_state(
    qpos: np.ndarray, qvel: np.ndarray, sens: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(rot (N, 3, 3), world angular velocity (N, 3), feet in the world (N, 4, 3), foot contact found (N, 4),
    feet in the base frame (N, 4, 3)), as `FullBodySim._kinematic_state_np` computes them. Requires numba."""
    n = qpos.shape[0]
    rot, ang = np.empty((n, 3, 3)), np.empty((n, 3))
    feet, found, feet_b = np.empty((n, 4, 3)), np.empty((n, 4), dtype=bool), np.empty((n, 4, 3))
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
    return rot, ang, feet, found, feet_b


__all__ = ["HAVE_NUMBA", "kinematic_state"]
