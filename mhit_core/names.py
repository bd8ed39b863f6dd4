"""The names users type: motions and methods. Torch-free, so the API can validate input without the science."""

from __future__ import annotations

MOTIONS: tuple[str, ...] = (
    "trot",
    "backflip",
    "sideflip",
    "yawspin",
    "wall_jump",
    "wall_turn",
    "wall_backflip",
)

# Sec. V-B: SRB pretraining, MHIT (ours), direct transfer, imitation transfer, vanilla RL.
METHODS: tuple[str, ...] = ("srb", "mhit", "dt", "it", "vanilla")

# Methods that start from an SRB checkpoint (DT and MHIT fine-tune it; IT records its reference from it).
METHODS_FROM_SRB: tuple[str, ...] = ("mhit", "dt", "it")

LEGS: tuple[str, ...] = ("FR", "FL", "RR", "RL")
