"""The adaptive physics step dt(lambda) of paper Sec. IV-A.

At small lambda the legs carry a fraction lambda of their mass while the trunk carries the rest: the mass matrix is
ill-conditioned (its leg block shrinks like lambda) and the fastest leg modes speed up like 1/sqrt(lambda). The paper
starts "with finer time steps for small lambda and gradually increasing them to the nominal value". The rule here
keeps the control period fixed (the policy sees the same task at every lambda) and changes the integer number of
physics substeps per control period:

    n(lambda) = n_nom                                            for lambda >= lam_nominal
              = min(n_max, ceil(n_nom * (lam_nominal / lambda) ** exponent))  below it
    dt(lambda) = control_dt / n(lambda),      n_nom = control_dt / nominal_dt

exponent = 0.5 follows the sqrt(mass) scaling of a leg mode's period; what the nominal step does at lambda = 0.01
and what this rule does there are measured in docs/physics.md.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass


@dataclass
class TimestepConfig:
    """dt(lambda) rule (JSON-serialisable). Defaults: 50 Hz policy over a 4 ms nominal physics step (docs/physics.md gives the measurement)."""

    control_dt: float = 0.02  # s, policy period; fixed for the run
    nominal_dt: float = 0.004  # s, physics step at lambda >= lam_nominal (the MJCF's; docs/physics.md)
    lam_nominal: float = 0.25  # lambda from which the nominal step is used
    exponent: float = 0.5  # n grows like (lam_nominal / lambda) ** exponent below lam_nominal
    max_substeps: int = 40  # cap (0.5 ms at a 20 ms control period)

    def __post_init__(self) -> None:
        if not (self.control_dt > 0 and self.nominal_dt > 0):
            raise ValueError("control_dt and nominal_dt must be > 0")
        ratio = self.control_dt / self.nominal_dt
        if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
            raise ValueError(
                f"control_dt ({self.control_dt}) must be an integer multiple of nominal_dt ({self.nominal_dt})"
            )
        if not 0 < self.lam_nominal <= 1:
            raise ValueError(f"lam_nominal must be in (0, 1], got {self.lam_nominal}")
        if self.exponent < 0:
            raise ValueError(f"exponent must be >= 0, got {self.exponent}")
        if self.max_substeps < round(ratio):
            raise ValueError(
                f"max_substeps ({self.max_substeps}) must be >= control_dt / nominal_dt ({round(ratio)})"
            )

    @property
    def nominal_substeps(self) -> int:
        return round(self.control_dt / self.nominal_dt)

    def to_dict(self) -> dict:
        return asdict(self)


def substeps(lam: float, cfg: TimestepConfig | None = None) -> int:
    """Physics substeps per control period at lambda."""
    cfg = cfg or TimestepConfig()
    if not 0 < lam <= 1:
        raise ValueError(f"lambda must be in (0, 1], got {lam}")
    n_nom = cfg.nominal_substeps
    if lam >= cfg.lam_nominal:
        return n_nom
    return min(
        cfg.max_substeps, max(n_nom, math.ceil(n_nom * (cfg.lam_nominal / lam) ** cfg.exponent - 1e-9))
    )


def dt(lam: float, cfg: TimestepConfig | None = None) -> float:
    """Physics step at lambda: control_dt / substeps(lambda)."""
    cfg = cfg or TimestepConfig()
    return cfg.control_dt / substeps(lam, cfg)
