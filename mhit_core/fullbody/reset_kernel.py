"""The leg joints of a full-body reset (`FullBodySim._reset_joints`) for every reset copy in one compiled pass.

A reset puts the feet where the SRB's reset puts them: the home pose's stance points, pushed out of the scene's
surfaces to the foot radius, reached by the legs' inverse kinematics. Its array form (`_reset_joints_np`: the
boxes' signed distance in torch, `go1.leg_ik` for both abduction roots) is ~80 array calls whatever the number of
copies, and training resets about one copy per control period; this kernel does the same arithmetic per copy and
leg (tests/test_fullbody.py checks the two agree to 1e-12). The array form stays the reference and the fallback
without numba. `write_state` then writes the reset copies' base pose (the quaternion from the rotation), base
velocity and joints into the batch's rows in the same pass style (~13 numpy calls in `_write_state_np`).
"""

from __future__ import annotations

import math

import numpy as np

from mhit_core.fullbody import kernels
from mhit_core.robot import go1

HAVE_NUMBA = kernels.HAVE_NUMBA

_NOMINAL = np.ascontiguousarray(go1.NOMINAL_FEET, dtype=np.float64)
_HOME = np.ascontiguousarray(go1.HOME_JOINTS, dtype=np.float64)
_RANGES = np.ascontiguousarray(go1.JOINT_RANGES_PER_LEG, dtype=np.float64)
_FACES = np.ascontiguousarray(
    [[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
)  # srb.sim.FACE_NORMALS: the faces of (p - lo) then (hi - p), in that order


def _surface(p0: float, p1: float, p2: float, lo: np.ndarray, hi: np.ndarray, faces: np.ndarray):
    """`srb.sim.surface_distance` for one point: (d, n0, n1, n2) to the nearest of the boxes."""
    best_d, b0, b1, b2 = math.inf, 0.0, 0.0, 1.0
    for k in range(lo.shape[0]):
        q0 = max(min(p0, hi[k, 0]), lo[k, 0])
        q1 = max(min(p1, hi[k, 1]), lo[k, 1])
        q2 = max(min(p2, hi[k, 2]), lo[k, 2])
        e0, e1, e2 = p0 - q0, p1 - q1, p2 - q2
        d_out = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        if d_out > 0.0:
            d, s = d_out, max(d_out, 1e-9)
            n0, n1, n2 = e0 / s, e1 / s, e2 / s
        else:  # inside: the depth below the nearest face (the first of equals, as torch's min)
            gaps = (p0 - lo[k, 0], p1 - lo[k, 1], p2 - lo[k, 2], hi[k, 0] - p0, hi[k, 1] - p1, hi[k, 2] - p2)
            face, depth = 0, gaps[0]
            for f in range(1, 6):
                if gaps[f] < depth:
                    face, depth = f, gaps[f]
            d = -depth
            n0, n1, n2 = faces[face, 0], faces[face, 1], faces[face, 2]
        if d < best_d:
            best_d, b0, b1, b2 = d, n0, n1, n2
    return best_d, b0, b1, b2


def _wrap(x: float, lo: float) -> float:
    """x wrapped into [lo, lo + 2 pi) (numpy's floor modulo)."""
    two_pi = 2.0 * math.pi
    return (x - lo) - two_pi * math.floor((x - lo) / two_pi) + lo


def _ik_leg(px: float, py: float, pz: float, j: int, ranges: np.ndarray, hip: np.ndarray, side_y: np.ndarray):
    """`go1.leg_ik` for one foot (base frame): both abduction roots, the one that reaches the point within the
    joint ranges (ties: the smaller |a|). Returns (a, t, c)."""
    l1, l2, d = kernels._L1, kernels._L2, go1.THIGH_OFFSET
    y = side_y[j]
    rx, ry, rz = px - hip[j, 0], py - hip[j, 1], pz - hip[j, 2]
    best_a, best_t, best_c, best_err = 0.0, 0.0, 0.0, math.inf
    for root in range(2):
        sign = -1.0 if root == 0 else 1.0
        zp = sign * math.sqrt(max(ry * ry + rz * rz - d * d, 0.0))
        a = _wrap(math.atan2(rz, ry) - math.atan2(zp, y), -math.pi)
        reach = min(max(math.sqrt(rx * rx + zp * zp), abs(l1 - l2) + 1e-9), l1 + l2 - 1e-9)
        cos_c = min(max((reach * reach - l1 * l1 - l2 * l2) / (2.0 * l1 * l2), -1.0), 1.0)
        c = -math.acos(cos_c)
        t = math.atan2(-rx, -zp) - math.atan2(l2 * math.sin(c), l1 + l2 * math.cos(c))
        t = _wrap(t, ranges[1, 0])
        a = min(max(a, ranges[0, 0]), ranges[0, 1])
        t = min(max(t, ranges[1, 0]), ranges[1, 1])
        c = min(max(c, ranges[2, 0]), ranges[2, 1])
        lg = kernels._leg(a, t, c, y, hip[j, 0], hip[j, 1], hip[j, 2], l1, l2)
        err = math.sqrt((lg[0] - px) ** 2 + (lg[1] - py) ** 2 + (lg[2] - pz) ** 2)
        if root == 0 or err < best_err - 1e-9 or (abs(err - best_err) <= 1e-9 and abs(a) < abs(best_a)):
            best_a, best_t, best_c, best_err = a, t, c, err
    return best_a, best_t, best_c


def _reset_joints_kernel(
    pos: np.ndarray,  # (n, 3)
    rot: np.ndarray,  # (n, 3, 3)
    lo: np.ndarray,  # (K, 3)
    hi: np.ndarray,  # (K, 3)
    radius: float,
    nominal: np.ndarray,  # (4, 3)
    home: np.ndarray,  # (12,)
    ranges: np.ndarray,  # (3, 2)
    hip: np.ndarray,  # (4, 3)
    side_y: np.ndarray,  # (4,)
    faces: np.ndarray,  # (6, 3)
    out: np.ndarray,  # (n, 12)
) -> None:
    moved = np.empty((4, 3))
    for i in range(pos.shape[0]):
        pushed = False
        for j in range(4):
            x, y, z = nominal[j, 0], nominal[j, 1], nominal[j, 2]
            f0 = pos[i, 0] + (rot[i, 0, 0] * x + rot[i, 0, 1] * y + rot[i, 0, 2] * z)  # pos + R nominal
            f1 = pos[i, 1] + (rot[i, 1, 0] * x + rot[i, 1, 1] * y + rot[i, 1, 2] * z)
            f2 = pos[i, 2] + (rot[i, 2, 0] * x + rot[i, 2, 1] * y + rot[i, 2, 2] * z)
            d, n0, n1, n2 = _surface(f0, f1, f2, lo, hi, faces)
            push = max(radius - d, 0.0)
            pushed = pushed or push > 0.0
            moved[j, 0], moved[j, 1], moved[j, 2] = f0 + n0 * push, f1 + n1 * push, f2 + n2 * push
        if not pushed:  # the home pose exactly (mid-air restarts)
            for k in range(12):
                out[i, k] = home[k]
            continue
        for j in range(4):
            e0, e1, e2 = moved[j, 0] - pos[i, 0], moved[j, 1] - pos[i, 1], moved[j, 2] - pos[i, 2]
            b0 = rot[i, 0, 0] * e0 + rot[i, 1, 0] * e1 + rot[i, 2, 0] * e2  # R^T (moved - pos)
            b1 = rot[i, 0, 1] * e0 + rot[i, 1, 1] * e1 + rot[i, 2, 1] * e2
            b2 = rot[i, 0, 2] * e0 + rot[i, 1, 2] * e1 + rot[i, 2, 2] * e2
            out[i, 3 * j], out[i, 3 * j + 1], out[i, 3 * j + 2] = _ik_leg(b0, b1, b2, j, ranges, hip, side_y)


def _quat(m: np.ndarray):
    """`fullbody.sim.rot_to_quat` for one rotation (3, 3): Shepperd's choice of the largest of the four
    candidates in the denominator, w >= 0, normalised."""
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    k, best = 0, tr
    for c in range(3):
        if m[c, c] > best:
            k, best = c + 1, m[c, c]
    r = 2.0 * math.sqrt(max(1.0 + 2.0 * best - tr, 1e-12))  # = 4 |q_k|
    if k == 0:
        w, x, y, z = 0.25 * r, (m[2, 1] - m[1, 2]) / r, (m[0, 2] - m[2, 0]) / r, (m[1, 0] - m[0, 1]) / r
    elif k == 1:
        w, x, y, z = (m[2, 1] - m[1, 2]) / r, 0.25 * r, (m[0, 1] + m[1, 0]) / r, (m[0, 2] + m[2, 0]) / r
    elif k == 2:
        w, x, y, z = (m[0, 2] - m[2, 0]) / r, (m[0, 1] + m[1, 0]) / r, 0.25 * r, (m[1, 2] + m[2, 1]) / r
    else:
        w, x, y, z = (m[1, 0] - m[0, 1]) / r, (m[0, 2] + m[2, 0]) / r, (m[1, 2] + m[2, 1]) / r, 0.25 * r
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    return w / norm, x / norm, y / norm, z / norm


def _write_state_kernel(
    qpos: np.ndarray,  # (N, 19) the batch's bound state rows
    qvel: np.ndarray,  # (N, 18)
    idx: np.ndarray,  # (n,) the reset copies
    pos: np.ndarray,  # (n, 3)
    rot: np.ndarray,  # (n, 3, 3)
    lin_vel: np.ndarray,  # (n, 3)
    ang_vel: np.ndarray,  # (n, 3) world frame
    joints: np.ndarray,  # (n, 12)
) -> None:
    for i in range(idx.shape[0]):
        e = idx[i]
        w, x, y, z = _quat(rot[i])
        for a in range(3):
            qpos[e, a] = pos[i, a]
            qvel[e, a] = lin_vel[i, a]
            # the free joint's angular velocity is in the body frame: R^T omega
            qvel[e, 3 + a] = (
                rot[i, 0, a] * ang_vel[i, 0] + rot[i, 1, a] * ang_vel[i, 1] + rot[i, 2, a] * ang_vel[i, 2]
            )
        qpos[e, 3], qpos[e, 4], qpos[e, 5], qpos[e, 6] = w, x, y, z
        for k in range(12):
            qpos[e, 7 + k] = joints[i, k]
            qvel[e, 6 + k] = 0.0


if HAVE_NUMBA:
    _inline = kernels.numba.njit(cache=True, nogil=True, inline="always")
    _surface, _wrap, _ik_leg, _quat = _inline(_surface), _inline(_wrap), _inline(_ik_leg), _inline(_quat)
    _compiled = kernels.numba.njit(cache=True, nogil=True)(_reset_joints_kernel)
    _write_state = kernels.numba.njit(cache=True, nogil=True)(_write_state_kernel)


def reset_joints(
    pos: np.ndarray, rot: np.ndarray, lo: np.ndarray, hi: np.ndarray, radius: float
) -> np.ndarray:
    """Leg joints (n, 12) for reset base poses pos (n, 3), rot (n, 3, 3) among boxes lo, hi (K, 3), as
    `FullBodySim._reset_joints_np` computes them. Requires numba (`HAVE_NUMBA`)."""
    out = np.empty((pos.shape[0], 12))
    _compiled(
        np.ascontiguousarray(pos, dtype=np.float64), np.ascontiguousarray(rot, dtype=np.float64),
        np.ascontiguousarray(lo, dtype=np.float64), np.ascontiguousarray(hi, dtype=np.float64), float(radius),
        _NOMINAL, _HOME, _RANGES, kernels._HIP, kernels._SIDE_Y, _FACES, out,
    )  # fmt: skip
    return out


def write_state(
    qpos: np.ndarray,
    qvel: np.ndarray,
    idx: np.ndarray,
    pos: np.ndarray,
    rot: np.ndarray,
    lin_vel: np.ndarray,
    ang_vel: np.ndarray,
    joints: np.ndarray,
) -> None:
    """Write reset copies `idx`' base pose, base velocity (`ang_vel` in the world frame) and leg joints (at
    rest) into the batch's qpos (N, 19) and qvel (N, 18) rows, as `FullBodySim._write_state_np` does. Requires
    numba (`HAVE_NUMBA`)."""

    def f64(a: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(a, dtype=np.float64)

    _write_state(
        qpos, qvel, np.ascontiguousarray(idx, dtype=np.int64), f64(pos), f64(rot), f64(lin_vel), f64(ang_vel),
        f64(joints),
    )  # fmt: skip


__all__ = ["HAVE_NUMBA", "reset_joints", "write_state"]
