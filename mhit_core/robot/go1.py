"""The Unitree Go1 as the project models it: names, leg order, kinematic constants, limits and the home pose.

Numbers come from `shared/reference/go1.md` (the "M" mass set, Menagerie-equivalent, 12.743448 kg) and must agree
with `go1.xml`; `tests/test_robot.py` checks the two against each other so neither can drift. Everything here is
torch-free so that `mhit model` and the API can import it cheaply.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

MJCF_PATH: Path = Path(__file__).with_name("go1.xml")

LEGS: tuple[str, ...] = ("FR", "FL", "RR", "RL")
JOINTS_PER_LEG: tuple[str, ...] = ("hip", "thigh", "calf")

TRUNK_BODY = "trunk"
ROOT_JOINT = "root"
BODIES: tuple[str, ...] = (TRUNK_BODY,) + tuple(f"{leg}_{j}" for leg in LEGS for j in JOINTS_PER_LEG)
LEG_BODIES: tuple[str, ...] = BODIES[1:]
JOINT_NAMES: tuple[str, ...] = tuple(f"{leg}_{j}_joint" for leg in LEGS for j in JOINTS_PER_LEG)
ACTUATOR_NAMES: tuple[str, ...] = tuple(f"{leg}_{j}" for leg in LEGS for j in JOINTS_PER_LEG)
FOOT_SITES: tuple[str, ...] = tuple(f"{leg}_foot" for leg in LEGS)
FOOT_GEOMS: tuple[str, ...] = tuple(f"{leg}_foot_geom" for leg in LEGS)
CALF_BODIES: tuple[str, ...] = tuple(f"{leg}_calf" for leg in LEGS)
HOME_KEY = "home"

# Hip (abduction) axes in the trunk frame, FR FL RR RL: x = +-0.1881 (front/rear), y = -+0.04675 (right/left).
HIP_OFFSETS: np.ndarray = np.array(
    [[0.1881, -0.04675, 0.0], [0.1881, 0.04675, 0.0], [-0.1881, -0.04675, 0.0], [-0.1881, 0.04675, 0.0]]
)
# Sign of y per leg (right legs -1, left legs +1): the thigh offset points outward.
LEG_SIDE: np.ndarray = np.array([-1.0, 1.0, -1.0, 1.0])
THIGH_OFFSET: float = 0.08  # hip axis -> thigh axis, sideways (m)
THIGH_LENGTH: float = 0.213  # thigh axis -> knee (m)
CALF_LENGTH: float = 0.213  # knee -> foot centre (m)
FOOT_RADIUS: float = 0.023  # sphere foot (M); U uses 0.02

# Motor torque limits per joint (N m): hip abduction, thigh, calf (knee = 1.5 x hip motor).
TORQUE_LIMITS_PER_LEG: np.ndarray = np.array([23.7, 23.7, 35.55])
TORQUE_LIMITS: np.ndarray = np.tile(TORQUE_LIMITS_PER_LEG, 4)
JOINT_RANGES_PER_LEG: np.ndarray = np.array([[-0.863, 0.863], [-0.686, 4.501], [-2.818, -0.888]])

# Home pose: every leg at (0, 0.9, -1.8) rad; the trunk high enough that the feet touch without penetrating.
HOME_JOINTS_PER_LEG: np.ndarray = np.array([0.0, 0.9, -1.8])
HOME_JOINTS: np.ndarray = np.tile(HOME_JOINTS_PER_LEG, 4)
HOME_FOOT_DEPTH: float = THIGH_LENGTH * np.cos(0.9) + CALF_LENGTH * np.cos(0.9 - 1.8)  # 0.26480 m below hip
HOME_HEIGHT: float = 0.288  # trunk origin above the floor in the `home` keyframe (>= depth + radius)

# Nominal stance points (foot centres) of the home pose in the trunk frame, FR FL RR RL.
NOMINAL_FEET: np.ndarray = HIP_OFFSETS + np.stack(
    [np.zeros(4), LEG_SIDE * THIGH_OFFSET, np.full(4, -HOME_FOOT_DEPTH)], axis=1
)

TOTAL_MASS_M: float = 12.743448  # kg, the M set; the homotopy keeps it constant for every lambda


def leg_fk(q: np.ndarray, leg: int) -> np.ndarray:
    """Foot centre in the trunk frame for joint angles q = (hip, thigh, calf) of leg `leg` (analytic, no MuJoCo).

    Used by tests and by the SRB side to place feet; MuJoCo's kinematics must agree with it.
    """
    q = np.asarray(q, dtype=float)
    a, t, c = q[..., 0], q[..., 1], q[..., 2]
    # In the thigh frame (after the abduction rotation about x): planar 2-link in x-z.
    x = -THIGH_LENGTH * np.sin(t) - CALF_LENGTH * np.sin(t + c)
    z = -THIGH_LENGTH * np.cos(t) - CALF_LENGTH * np.cos(t + c)
    y = LEG_SIDE[leg] * THIGH_OFFSET
    # rotate (x, y, z) about the x axis by the abduction angle a
    yr = np.cos(a) * y - np.sin(a) * z
    zr = np.sin(a) * y + np.cos(a) * z
    return HIP_OFFSETS[leg] + np.stack([x, yr, zr], axis=-1)
