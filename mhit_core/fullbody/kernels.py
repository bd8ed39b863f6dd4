"""The Sec. IV-B conversion of one physics substep for every copy, fused into one compiled loop.

`mhit_core.control` holds the reference (numpy, one array op per term); at N = 256 its ~60 array calls per substep
cost about as much as MuJoCo's step itself, so the backend runs this numba kernel instead, which does the same
arithmetic per copy and leg in one pass (tests/test_fullbody.py checks the two agree to 1e-12). Without numba the
backend falls back to the numpy path (`HAVE_NUMBA`).

Per copy: R from the base quaternion; per leg: foot position p_b and Jacobian J_b in the base frame (analytic, equal
to MuJoCo's), the foot's world velocity in base axes s_b = R^T v + omega_b x p_b + J_b qdot, then
  in contact and stance: F_b = -R^T f
  otherwise:             F_b = Kp (r_hat_b - p_b) - Kd s_b, r_hat_b = R^T (target - base) or the hold point,
tau = J_b^T F_b (+ the leg rows of MuJoCo's bias forces if gravity compensation is on), clipped to the limits.
"""

from __future__ import annotations

import numpy as np

from mhit_core.robot import go1

try:
    import numba

    HAVE_NUMBA = True
except (
    ImportError
):  # pragma: no cover - numba is a declared dependency; the numpy path keeps working without it
    numba = None
    HAVE_NUMBA = False

_HIP = np.ascontiguousarray(go1.HIP_OFFSETS, dtype=np.float64)
_SIDE_Y = np.ascontiguousarray(go1.LEG_SIDE * go1.THIGH_OFFSET, dtype=np.float64)
_LIMITS = np.ascontiguousarray(go1.TORQUE_LIMITS_PER_LEG, dtype=np.float64)
_L1 = float(go1.THIGH_LENGTH)
_L2 = float(go1.CALF_LENGTH)


def _substep_torques(
    qpos: np.ndarray,  # (N, 19)
    qvel: np.ndarray,  # (N, 18)
    bias: np.ndarray,  # (N, 18)
    sens: np.ndarray,  # (N, >= 16): per foot (found, normal foot -> surface)
    stance: np.ndarray,  # (N, 4) bool
    used_normal: np.ndarray,  # (N, 4, 3) surface normal each GRF was projected with
    zero_rule: bool,  # stance-not-in-contact legs get zero torque (else they hold)
    in_contact: np.ndarray,  # out (N, 4) bool: stance and touching
    moved: np.ndarray,  # out (N, 4) bool: in contact with a surface whose normal differs from used_normal
    use_hold: np.ndarray,  # (N, 4) bool: PD toward hold_b (base frame) instead of target (world)
    grf: np.ndarray,  # (N, 4, 3) world, projected
    target: np.ndarray,  # (N, 4, 3) world
    hold_b: np.ndarray,  # (N, 4, 3) base frame
    kp: float,
    kd: float,
    gravity_comp: bool,
    hip: np.ndarray,
    side_y: np.ndarray,
    limits: np.ndarray,
    l1: float,
    l2: float,
    tau_out: np.ndarray,  # (N, 12)
) -> int:
    n = qpos.shape[0]
    n_moved = 0
    for e in range(n):
        for leg in range(4):
            touch = stance[e, leg] and sens[e, 4 * leg] > 0.5
            in_contact[e, leg] = touch
            mv = False
            if touch:
                dn = 0.0
                for k in range(3):  # the sensor's normal points from the foot into the surface
                    dn += abs(-sens[e, 4 * leg + 1 + k] - used_normal[e, leg, k])
                mv = dn > 1e-6
            moved[e, leg] = mv
            n_moved += mv
    if n_moved > 0:  # the caller re-projects those GRFs onto the new cone and calls again
        return n_moved
    rot = np.empty((3, 3))
    jac = np.empty((3, 3))
    for e in range(n):
        w, x, y, z = qpos[e, 3], qpos[e, 4], qpos[e, 5], qpos[e, 6]
        rot[0, 0] = 1 - 2 * (y * y + z * z)
        rot[0, 1] = 2 * (x * y - w * z)
        rot[0, 2] = 2 * (x * z + w * y)
        rot[1, 0] = 2 * (x * y + w * z)
        rot[1, 1] = 1 - 2 * (x * x + z * z)
        rot[1, 2] = 2 * (y * z - w * x)
        rot[2, 0] = 2 * (x * z - w * y)
        rot[2, 1] = 2 * (y * z + w * x)
        rot[2, 2] = 1 - 2 * (x * x + y * y)
        # R^T v (base linear velocity in base axes); omega is already in base axes (free joint)
        vb0 = rot[0, 0] * qvel[e, 0] + rot[1, 0] * qvel[e, 1] + rot[2, 0] * qvel[e, 2]
        vb1 = rot[0, 1] * qvel[e, 0] + rot[1, 1] * qvel[e, 1] + rot[2, 1] * qvel[e, 2]
        vb2 = rot[0, 2] * qvel[e, 0] + rot[1, 2] * qvel[e, 1] + rot[2, 2] * qvel[e, 2]
        w0, w1, w2 = qvel[e, 3], qvel[e, 4], qvel[e, 5]
        for leg in range(4):
            j0 = 7 + 3 * leg
            a, t, c = qpos[e, j0], qpos[e, j0 + 1], qpos[e, j0 + 2]
            sa, ca = np.sin(a), np.cos(a)
            st, ct = np.sin(t), np.cos(t)
            stc, ctc = np.sin(t + c), np.cos(t + c)
            px = -l1 * st - l2 * stc
            pz = -l1 * ct - l2 * ctc
            py = side_y[leg]
            p0 = px + hip[leg, 0]
            p1 = ca * py - sa * pz + hip[leg, 1]
            p2 = sa * py + ca * pz + hip[leg, 2]
            jac[0, 0] = 0.0
            jac[1, 0] = -sa * py - ca * pz
            jac[2, 0] = ca * py - sa * pz
            jac[0, 1] = pz
            jac[1, 1] = sa * px
            jac[2, 1] = -ca * px
            jac[0, 2] = -l2 * ctc
            jac[1, 2] = -sa * l2 * stc
            jac[2, 2] = ca * l2 * stc
            zero_leg = zero_rule and stance[e, leg] and not in_contact[e, leg]
            if zero_leg:
                f0 = 0.0
                f1 = 0.0
                f2 = 0.0
            elif in_contact[e, leg]:
                g0, g1, g2 = grf[e, leg, 0], grf[e, leg, 1], grf[e, leg, 2]
                f0 = -(rot[0, 0] * g0 + rot[1, 0] * g1 + rot[2, 0] * g2)
                f1 = -(rot[0, 1] * g0 + rot[1, 1] * g1 + rot[2, 1] * g2)
                f2 = -(rot[0, 2] * g0 + rot[1, 2] * g1 + rot[2, 2] * g2)
            else:
                if use_hold[e, leg]:
                    r0, r1, r2 = hold_b[e, leg, 0], hold_b[e, leg, 1], hold_b[e, leg, 2]
                else:
                    d0 = target[e, leg, 0] - qpos[e, 0]
                    d1 = target[e, leg, 1] - qpos[e, 1]
                    d2 = target[e, leg, 2] - qpos[e, 2]
                    r0 = rot[0, 0] * d0 + rot[1, 0] * d1 + rot[2, 0] * d2
                    r1 = rot[0, 1] * d0 + rot[1, 1] * d1 + rot[2, 1] * d2
                    r2 = rot[0, 2] * d0 + rot[1, 2] * d1 + rot[2, 2] * d2
                qd0, qd1, qd2 = qvel[e, j0 - 1], qvel[e, j0], qvel[e, j0 + 1]
                s0 = vb0 + (w1 * p2 - w2 * p1) + jac[0, 0] * qd0 + jac[0, 1] * qd1 + jac[0, 2] * qd2
                s1 = vb1 + (w2 * p0 - w0 * p2) + jac[1, 0] * qd0 + jac[1, 1] * qd1 + jac[1, 2] * qd2
                s2 = vb2 + (w0 * p1 - w1 * p0) + jac[2, 0] * qd0 + jac[2, 1] * qd1 + jac[2, 2] * qd2
                f0 = kp * (r0 - p0) - kd * s0
                f1 = kp * (r1 - p1) - kd * s1
                f2 = kp * (r2 - p2) - kd * s2
            for j in range(3):
                tau = jac[0, j] * f0 + jac[1, j] * f1 + jac[2, j] * f2
                if gravity_comp and not zero_leg:
                    tau += bias[e, j0 - 1 + j]
                lim = limits[j]
                if tau > lim:
                    tau = lim
                elif tau < -lim:
                    tau = -lim
                elif tau != tau:  # NaN from a corrupted copy: the guard resets it after the period
                    tau = 0.0
                tau_out[e, 3 * leg + j] = tau
    return 0


_kernel = numba.njit(cache=True, nogil=True)(_substep_torques) if HAVE_NUMBA else None


def substep_torques(
    qpos: np.ndarray,
    qvel: np.ndarray,
    bias: np.ndarray,
    sens: np.ndarray,
    stance: np.ndarray,
    used_normal: np.ndarray,
    zero_rule: bool,
    in_contact: np.ndarray,
    moved: np.ndarray,
    use_hold: np.ndarray,
    grf: np.ndarray,
    target: np.ndarray,
    hold_b: np.ndarray,
    kp: float,
    kd: float,
    gravity_comp: bool,
    tau_out: np.ndarray,
) -> int:
    """Contacts of this substep into `in_contact`; then, unless a stance foot's surface normal changed (returns
    how many did, flagged in `moved`, torques not written), the clipped joint torques into `tau_out` (N, 12).
    Requires numba (`HAVE_NUMBA`)."""
    return _kernel(
        qpos, qvel, bias, sens, stance, used_normal, bool(zero_rule), in_contact, moved, use_hold, grf, target,
        hold_b, float(kp), float(kd), bool(gravity_comp), _HIP, _SIDE_Y, _LIMITS, _L1, _L2, tau_out,
    )  # fmt: skip
