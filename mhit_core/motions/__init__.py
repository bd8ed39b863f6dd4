"""The motion library (paper Sec. III-B-2), keyed by the names users type (`mhit_core.names.MOTIONS`)."""

from __future__ import annotations

from collections.abc import Callable

from mhit_core.motions.base import ContactPlan, Keyframe, Motion, MotionTables, MotionTracker, SuccessConfig
from mhit_core.motions.flips import Flip, backflip, sideflip, yawspin
from mhit_core.motions.gaits import Gait, trot
from mhit_core.motions.wall import WallMotion, wall_backflip, wall_jump, wall_turn
from mhit_core.names import MOTIONS

MOTION_FACTORIES: dict[str, Callable[..., Motion]] = {
    "trot": trot,
    "backflip": backflip,
    "sideflip": sideflip,
    "yawspin": yawspin,
    "wall_jump": wall_jump,
    "wall_turn": wall_turn,
    "wall_backflip": wall_backflip,
}
assert tuple(MOTION_FACTORIES) == MOTIONS, "the registry must list exactly mhit_core.names.MOTIONS"


def get_motion(name: str, **overrides) -> Motion:
    """The motion `name` with its documented defaults; keyword overrides replace dataclass fields."""
    if name not in MOTION_FACTORIES:
        raise ValueError(f"unknown motion {name!r}; choose one of {', '.join(MOTIONS)}")
    return MOTION_FACTORIES[name](**overrides)


__all__ = [
    "MOTION_FACTORIES",
    "ContactPlan",
    "Flip",
    "Gait",
    "Keyframe",
    "Motion",
    "MotionTables",
    "MotionTracker",
    "SuccessConfig",
    "WallMotion",
    "get_motion",
]
