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

`in_step_torques` is the same arithmetic for one copy, called from inside MuJoCo's step by `fullbody.in_step`
(the default conversion); it also re-projects a GRF whose foot met another surface and applies the drive model.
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


def _cone(f0: float, f1: float, f2: float, n0: float, n1: float, n2: float, mu: float, f_max: float):
    """`control.project_friction_cone` for one force (the same operations, scalar)."""
    fn = f0 * n0 + f1 * n1 + f2 * n2
    t0, t1, t2 = f0 - fn * n0, f1 - fn * n1, f2 - fn * n2
    ft = np.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
    if ft <= mu * fn:
        o0, o1, o2 = f0, f1, f2
    elif mu * ft <= -fn:
        o0, o1, o2 = 0.0, 0.0, 0.0
    else:
        a = (mu * ft + fn) / (1.0 + mu * mu)
        inv = 1.0 / max(ft, 1e-12)
        o0 = a * n0 + mu * a * (t0 * inv)
        o1 = a * n1 + mu * a * (t1 * inv)
        o2 = a * n2 + mu * a * (t2 * inv)
    norm = np.sqrt(o0 * o0 + o1 * o1 + o2 * o2)
    if norm > f_max:
        s = f_max / max(norm, 1e-12)
        o0, o1, o2 = o0 * s, o1 * s, o2 * s
    return o0, o1, o2


_cone_jit = numba.njit(cache=True, nogil=True, inline="always")(_cone) if HAVE_NUMBA else _cone


def _in_step_torques(
    qpos: np.ndarray,  # (19,) this copy's MjData arrays
    qvel: np.ndarray,  # (18,)
    bias: np.ndarray,  # (18,)
    sens: np.ndarray,  # (>= 16,)
    ud: np.ndarray,  # (in_step.NUSERDATA,) the copy's command block (layout: in_step.SLOT)
    ctrl: np.ndarray,  # (12,) out
    hip: np.ndarray,
    side_y: np.ndarray,
    limits: np.ndarray,
    l1: float,
    l2: float,
) -> None:
    """One copy, one substep, called by MuJoCo (`fullbody.in_step`): the arithmetic of `_substep_torques`, plus the
    re-projection of a GRF whose foot met another surface and the drive model of `FullBodySim._drive`."""
    kp, kd, mu, f_max = ud[1], ud[2], ud[3], ud[4]
    zero_rule, gravity_comp = ud[5] > 0.5, ud[6] > 0.5
    ts_on, strength_on = ud[7] > 0.5, ud[8] > 0.5
    for leg in range(4):
        touch = ud[10 + leg] > 0.5 and sens[4 * leg] > 0.5
        ud[102 + leg] = 1.0 if touch else 0.0
        if touch:
            dn = 0.0
            for k in range(3):  # the sensor's normal points from the foot into the surface
                dn += abs(-sens[4 * leg + 1 + k] - ud[42 + 3 * leg + k])
            if dn > 1e-6:  # a stance foot met another surface (floor -> wall): its cone changes
                n0, n1, n2 = -sens[4 * leg + 1], -sens[4 * leg + 2], -sens[4 * leg + 3]
                c = 18 + 3 * leg
                g0, g1, g2 = _cone_jit(ud[c], ud[c + 1], ud[c + 2], n0, n1, n2, mu, f_max)
                ud[30 + 3 * leg], ud[31 + 3 * leg], ud[32 + 3 * leg] = g0, g1, g2
                ud[42 + 3 * leg], ud[43 + 3 * leg], ud[44 + 3 * leg] = n0, n1, n2
    w, x, y, z = qpos[3], qpos[4], qpos[5], qpos[6]
    r00 = 1 - 2 * (y * y + z * z)
    r01 = 2 * (x * y - w * z)
    r02 = 2 * (x * z + w * y)
    r10 = 2 * (x * y + w * z)
    r11 = 1 - 2 * (x * x + z * z)
    r12 = 2 * (y * z - w * x)
    r20 = 2 * (x * z - w * y)
    r21 = 2 * (y * z + w * x)
    r22 = 1 - 2 * (x * x + y * y)
    vb0 = r00 * qvel[0] + r10 * qvel[1] + r20 * qvel[2]
    vb1 = r01 * qvel[0] + r11 * qvel[1] + r21 * qvel[2]
    vb2 = r02 * qvel[0] + r12 * qvel[1] + r22 * qvel[2]
    w0, w1, w2 = qvel[3], qvel[4], qvel[5]
    for leg in range(4):
        j0 = 7 + 3 * leg
        a, t, c = qpos[j0], qpos[j0 + 1], qpos[j0 + 2]
        sa, ca = np.sin(a), np.cos(a)
        st, ct = np.sin(t), np.cos(t)
        stc, ctc = np.sin(t + c), np.cos(t + c)
        px = -l1 * st - l2 * stc
        pz = -l1 * ct - l2 * ctc
        py = side_y[leg]
        p0 = px + hip[leg, 0]
        p1 = ca * py - sa * pz + hip[leg, 1]
        p2 = sa * py + ca * pz + hip[leg, 2]
        j10 = -sa * py - ca * pz
        j20 = ca * py - sa * pz
        j01 = pz
        j11 = sa * px
        j21 = -ca * px
        j02 = -l2 * ctc
        j12 = -sa * l2 * stc
        j22 = ca * l2 * stc
        in_contact = ud[102 + leg] > 0.5
        zero_leg = zero_rule and ud[10 + leg] > 0.5 and not in_contact
        if zero_leg:
            f0 = 0.0
            f1 = 0.0
            f2 = 0.0
        elif in_contact:
            g0, g1, g2 = ud[30 + 3 * leg], ud[31 + 3 * leg], ud[32 + 3 * leg]
            f0 = -(r00 * g0 + r10 * g1 + r20 * g2)
            f1 = -(r01 * g0 + r11 * g1 + r21 * g2)
            f2 = -(r02 * g0 + r12 * g1 + r22 * g2)
        else:
            if ud[14 + leg] > 0.5:
                h = 66 + 3 * leg
                q0, q1, q2 = ud[h], ud[h + 1], ud[h + 2]
            else:
                h = 54 + 3 * leg
                d0 = ud[h] - qpos[0]
                d1 = ud[h + 1] - qpos[1]
                d2 = ud[h + 2] - qpos[2]
                q0 = r00 * d0 + r10 * d1 + r20 * d2
                q1 = r01 * d0 + r11 * d1 + r21 * d2
                q2 = r02 * d0 + r12 * d1 + r22 * d2
            qd0, qd1, qd2 = qvel[j0 - 1], qvel[j0], qvel[j0 + 1]
            s0 = vb0 + (w1 * p2 - w2 * p1) + 0.0 * qd0 + j01 * qd1 + j02 * qd2
            s1 = vb1 + (w2 * p0 - w0 * p2) + j10 * qd0 + j11 * qd1 + j12 * qd2
            s2 = vb2 + (w0 * p1 - w1 * p0) + j20 * qd0 + j21 * qd1 + j22 * qd2
            f0 = kp * (q0 - p0) - kd * s0
            f1 = kp * (q1 - p1) - kd * s1
            f2 = kp * (q2 - p2) - kd * s2
        for j in range(3):
            if j == 0:
                tau = 0.0 * f0 + j10 * f1 + j20 * f2
            elif j == 1:
                tau = j01 * f0 + j11 * f1 + j21 * f2
            else:
                tau = j02 * f0 + j12 * f1 + j22 * f2
            dof = j0 - 1 + j
            if gravity_comp and not zero_leg:
                tau += bias[dof]
            lim = limits[j]
            if tau > lim:
                tau = lim
            elif tau < -lim:
                tau = -lim
            elif tau != tau:  # NaN from a corrupted copy: the guard resets it after the period
                tau = 0.0
            k = 3 * leg + j
            ud[106 + k] = tau
            out = tau
            if ts_on:  # the DC-motor envelope at this substep's joint speed (sim2real.torque_speed_bounds)
                ratio = qvel[dof] / ud[78 + k]
                hi = min(lim, lim * (1.0 - ratio))
                lo = max(-lim, -lim * (1.0 + ratio))
                out = min(max(out, lo), hi)
            if strength_on:
                out = out * ud[90 + k]
            ctrl[k] = out


in_step_torques = numba.njit(cache=True, nogil=True)(_in_step_torques) if HAVE_NUMBA else None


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
