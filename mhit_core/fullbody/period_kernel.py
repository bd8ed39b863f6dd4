"""The full-body control period's bookkeeping around MuJoCo's substeps, for every copy in one compiled pass.

With the in-step conversion (`fullbody.in_step`) a control period is one `Batch.step(nstep=substeps)` call, and
what surrounds it is array work whose cost is per call, not per copy (~30 numpy calls, ~0.55 ms a period at 100
copies): the contacts from the sensors, the cone projection of the commanded GRFs (`control.project_friction_cone`),
the feet in the base frame, the "latch" rule of stance feet in the air (`FullBodySim._latch_hold`), the command
into every copy's userdata block; after the substeps the outputs back out of it; then the non-finite guard's test.
These kernels do the same arithmetic per copy and leg (tests/test_fullbody.py checks them against the array form,
which stays the reference and the path for the "kernel" / "numpy" conversions and without numba).
"""

from __future__ import annotations

import math

import numpy as np

from mhit_core.fullbody import kernels
from mhit_core.fullbody.in_step import MAGIC, SLOT

HAVE_NUMBA = kernels.HAVE_NUMBA
_DBL_MAX = float(np.finfo(np.float64).max)  # np.nan_to_num's stand-in for +inf
# the userdata blocks' offsets (`in_step.SLOT`), as constants the compiled code folds in
_O_PAR, _O_ST, _O_HOLD, _O_CMD = SLOT["params"][0], SLOT["stance"][0], SLOT["use_hold"][0], SLOT["grf_cmd"][0]
_O_GRF, _O_NRM, _O_TGT, _O_HB = SLOT["grf"][0], SLOT["used_normal"][0], SLOT["target"][0], SLOT["hold_b"][0]
_O_IN, _O_TAU = SLOT["in_contact"][0], SLOT["tau"][0]


def _finite_or(x: float, fill: float) -> float:
    return x if math.isfinite(x) else fill


def _clean_target(x: float) -> float:
    """np.nan_to_num with its defaults: nan -> 0, +-inf -> +-the largest double."""
    if math.isnan(x):
        return 0.0
    if math.isinf(x):
        return _DBL_MAX if x > 0 else -_DBL_MAX
    return x


def _begin_kernel(
    qpos: np.ndarray,  # (N, 19)
    sens: np.ndarray,  # (N, >= 16)
    stance: np.ndarray,  # (N, 4) bool, the period's plan
    grf_cmd: np.ndarray,  # (N, 4, 3) commanded world GRFs (may be non-finite)
    target: np.ndarray,  # (N, 4, 3) world swing targets (may be non-finite)
    latch_on: bool,
    latched: np.ndarray,  # (N, 4) bool, in/out
    latch_b: np.ndarray,  # (N, 4, 3) in/out
    swing_b: np.ndarray,  # (N, 4, 3) in/out
    mu: float,
    f_max: float,
    params: np.ndarray,  # (9,) the conversion's gains and switches
    hip: np.ndarray,
    side_y: np.ndarray,
    l1: float,
    l2: float,
    u: np.ndarray,  # (N, NUSERDATA) out
) -> None:
    nan = math.nan
    for i in range(qpos.shape[0]):
        u[i, 0] = MAGIC
        for k in range(params.shape[0]):
            u[i, _O_PAR + k] = params[k]
        r = kernels._rotation(qpos[i, 3], qpos[i, 4], qpos[i, 5], qpos[i, 6])
        for j in range(4):
            k = 7 + 3 * j
            here = kernels._leg(
                qpos[i, k], qpos[i, k + 1], qpos[i, k + 2], side_y[j], hip[j, 0], hip[j, 1], hip[j, 2], l1, l2
            )
            found = sens[i, 4 * j] > 0.5
            if found:  # the sensor's normal points foot -> surface
                n0, n1, n2 = -sens[i, 4 * j + 1], -sens[i, 4 * j + 2], -sens[i, 4 * j + 3]
            else:
                n0, n1, n2 = 0.0, 0.0, 1.0
            g0 = _finite_or(grf_cmd[i, j, 0], 0.0)
            g1 = _finite_or(grf_cmd[i, j, 1], 0.0)
            g2 = _finite_or(grf_cmd[i, j, 2], 0.0)
            f = kernels._cone_jit(g0, g1, g2, n0, n1, n2, mu, f_max)
            t0, t1, t2 = target[i, j, 0], target[i, j, 1], target[i, j, 2]
            bad = not (math.isfinite(t0) and math.isfinite(t1) and math.isfinite(t2))
            st = stance[i, j]
            h0, h1, h2 = here[0], here[1], here[2]
            if latch_on:
                free = st and not found
                if free and not latched[i, j]:  # latch the previous period's swing target (where finite)
                    latch_b[i, j, 0] = swing_b[i, j, 0] if math.isfinite(swing_b[i, j, 0]) else h0
                    latch_b[i, j, 1] = swing_b[i, j, 1] if math.isfinite(swing_b[i, j, 1]) else h1
                    latch_b[i, j, 2] = swing_b[i, j, 2] if math.isfinite(swing_b[i, j, 2]) else h2
                latched[i, j] = free
                e0, e1, e2 = t0 - qpos[i, 0], t1 - qpos[i, 1], t2 - qpos[i, 2]
                s0 = r[0] * e0 + r[3] * e1 + r[6] * e2  # R^T (target - base)
                s1 = r[1] * e0 + r[4] * e1 + r[7] * e2
                s2 = r[2] * e0 + r[5] * e1 + r[8] * e2
                swing_b[i, j, 0] = s0 if (not st) and math.isfinite(s0) else nan
                swing_b[i, j, 1] = s1 if (not st) and math.isfinite(s1) else nan
                swing_b[i, j, 2] = s2 if (not st) and math.isfinite(s2) else nan
                if free:
                    h0, h1, h2 = latch_b[i, j, 0], latch_b[i, j, 1], latch_b[i, j, 2]
            u[i, _O_ST + j] = 1.0 if st else 0.0
            u[i, _O_HOLD + j] = 1.0 if (st or bad) else 0.0
            c = 3 * j
            u[i, _O_CMD + c], u[i, _O_CMD + c + 1], u[i, _O_CMD + c + 2] = g0, g1, g2
            u[i, _O_GRF + c], u[i, _O_GRF + c + 1], u[i, _O_GRF + c + 2] = f[0], f[1], f[2]
            u[i, _O_NRM + c], u[i, _O_NRM + c + 1], u[i, _O_NRM + c + 2] = n0, n1, n2
            u[i, _O_TGT + c] = _clean_target(t0)
            u[i, _O_TGT + c + 1] = _clean_target(t1)
            u[i, _O_TGT + c + 2] = _clean_target(t2)
            u[i, _O_HB + c], u[i, _O_HB + c + 1], u[i, _O_HB + c + 2] = h0, h1, h2


def _end_kernel(
    u: np.ndarray,  # (N, NUSERDATA) in; its flag is cleared
    tau: np.ndarray,  # (N, 12) out
    in_contact: np.ndarray,  # (N, 4) bool out
    grf_applied: np.ndarray,  # (N, 4, 3) out
) -> None:
    for i in range(u.shape[0]):
        u[i, 0] = 0.0  # the callback acts only inside the period's Batch.step
        for k in range(12):
            tau[i, k] = u[i, _O_TAU + k]
        for j in range(4):
            touch = u[i, _O_IN + j] > 0.5
            in_contact[i, j] = touch
            for a in range(3):
                grf_applied[i, j, a] = u[i, _O_GRF + 3 * j + a] if touch else 0.0


def _guard_kernel(
    qpos: np.ndarray, qvel: np.ndarray, time: np.ndarray, t_min: np.ndarray, max_qvel: float, bad: np.ndarray
) -> int:
    count = 0
    for i in range(qpos.shape[0]):
        b = time[i] < t_min[i]  # MuJoCo reset the copy itself during the period (its time went back)
        for k in range(qpos.shape[1]):
            if not math.isfinite(qpos[i, k]):
                b = True
        for k in range(qvel.shape[1]):
            x = qvel[i, k]
            if not math.isfinite(x) or abs(x) > max_qvel:
                b = True
        bad[i] = b
        count += 1 if b else 0
    return count


if HAVE_NUMBA:
    _inline = kernels.numba.njit(cache=True, nogil=True, inline="always")
    _finite_or, _clean_target = _inline(_finite_or), _inline(_clean_target)
    _begin = kernels.numba.njit(cache=True, nogil=True)(_begin_kernel)
    _end = kernels.numba.njit(cache=True, nogil=True)(_end_kernel)
    _guard = kernels.numba.njit(cache=True, nogil=True)(_guard_kernel)


def begin(
    qpos: np.ndarray,
    sens: np.ndarray,
    stance: np.ndarray,
    grf_cmd: np.ndarray,
    target: np.ndarray,
    latch_on: bool,
    latched: np.ndarray,
    latch_b: np.ndarray,
    swing_b: np.ndarray,
    mu: float,
    f_max: float,
    params: np.ndarray,
    u: np.ndarray,
) -> None:
    """The period's command into the userdata blocks (the in-step conversion's inputs; `qd_max` and `strength`
    are the caller's), with the "latch" rule's state updated in place when `latch_on` ("hold" otherwise)."""
    _begin(
        qpos, sens, np.ascontiguousarray(stance, dtype=np.bool_), np.ascontiguousarray(grf_cmd, dtype=np.float64),
        np.ascontiguousarray(target, dtype=np.float64), bool(latch_on), latched, latch_b, swing_b, float(mu),
        float(f_max), np.ascontiguousarray(params, dtype=np.float64), kernels._HIP, kernels._SIDE_Y, kernels._L1,
        kernels._L2, u,
    )  # fmt: skip


def end(u: np.ndarray, tau: np.ndarray, in_contact: np.ndarray, grf_applied: np.ndarray) -> None:
    """The in-step conversion's outputs out of the userdata blocks, its flag cleared."""
    _end(u, tau, in_contact, grf_applied)


def guard(
    qpos: np.ndarray, qvel: np.ndarray, time: np.ndarray, t_min: np.ndarray, max_qvel: float
) -> np.ndarray:
    """Copies whose state is non-finite, faster than `max_qvel`, or whose time fell below `t_min`."""
    bad = np.empty(qpos.shape[0], dtype=np.bool_)
    _guard(qpos, qvel, time, np.ascontiguousarray(t_min, dtype=np.float64), float(max_qvel), bad)
    return bad


__all__ = ["HAVE_NUMBA", "begin", "end", "guard"]
