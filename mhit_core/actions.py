"""The action layout (paper Sec. III-B-1 and IV-B, docs/architecture.md): 12 numbers, 3 per foot (FR FL RR RL),
in the base frame. In stance a GRF f = R (grf_offset + grf_scale * a) (world, the force the surface exerts on the
foot), in swing a residual dr = R (residual_scale * a) added to the nominal swing point. Both backends take the
same conversion; the scales are configuration recorded in every run.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from mhit_core.srb.dynamics import _rotate_t, mv

ACTION_DIM = 12
DEFAULT_GRF_SCALE = (25.0, 25.0, 50.0)  # N per unit action (x, y, z), a motion's default


@dataclass
class ActionConfig:
    """Scales from policy outputs (order 1) to physical units (docs/srb.md).

    grf_offset: N, base frame; None = (0, 0, m g / 4) for the model's mass: zero action stands the robot.
    grf_scale: N per unit action, base frame axes (x, y, z); None = the motion's `grf_scale` (gaits and wall
        motions (25, 25, 50): a = 1 asks for ~1.6 body weights per foot along z; flips (50, 50, 100), so that
        the exploration noise of an untrained policy reaches the forces a landing needs).
    residual_scale: m per unit action: a = 1 moves a swing foot 0.1 m off its nominal path.
    clip: actions are clipped to [-clip, clip] before scaling (bounds what a diverging policy can ask).
    """

    grf_offset: tuple[float, float, float] | None = None
    grf_scale: tuple[float, float, float] | None = None
    residual_scale: float = 0.1
    clip: float = 10.0

    def to_dict(self) -> dict:
        return asdict(self)


class ActionConverter:
    """Policy action (N, 12) -> world GRF for stance feet and world residual for swing feet."""

    def __init__(
        self, cfg: ActionConfig, mass: float, device: torch.device | str, dtype=torch.float32
    ) -> None:
        self.cfg = cfg
        offset = cfg.grf_offset if cfg.grf_offset is not None else (0.0, 0.0, mass * 9.81 / 4.0)
        self.grf_offset = torch.tensor(offset, dtype=dtype, device=device)
        scale = cfg.grf_scale if cfg.grf_scale is not None else DEFAULT_GRF_SCALE
        self.grf_scale = torch.tensor(scale, dtype=dtype, device=device)
        self.residual_scale = float(cfg.residual_scale)
        # the same float32 values as Python floats for the component-first path (a tensor re-assigned later is
        # picked up: the tuple remembers which tensor it came from)
        self._scales = (self.grf_offset, self.grf_scale, self.grf_offset.tolist(), self.grf_scale.tolist())

    def __call__(
        self, actions: torch.Tensor, rot: torch.Tensor, stance: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns (grf (N, 4, 3) world, zero in swing; residual (N, 4, 3) world, zero in stance)."""
        a = actions.reshape(-1, 4, 3).clamp(-self.cfg.clip, self.cfg.clip).to(self.grf_offset.dtype)
        if a.shape[0] != rot.shape[0] or rot.dim() != 3:
            rot4 = rot.unsqueeze(1)
            st = stance.unsqueeze(-1).to(a.dtype)  # 0/1 masks: cheaper than torch.where on a CPU
            grf = mv(rot4, self.grf_offset + self.grf_scale * a) * st
            res = mv(rot4, self.residual_scale * a) * (1.0 - st)
            return grf, res
        # The same arithmetic component-first ((3, 4, N), contiguous): the (N, 4, 1) mask and the (3,) scales
        # broadcast over strided views cost ~10x more on a CPU. Returns (N, 4, 3) views.
        at = a.permute(2, 1, 0).contiguous()
        st = stance.T.to(a.dtype)  # (4, N) 0/1 mask
        if self._scales[0] is not self.grf_offset or self._scales[1] is not self.grf_scale:
            off, sc = self.grf_offset.tolist(), self.grf_scale.tolist()
            self._scales = (self.grf_offset, self.grf_scale, off, sc)
        off, sc = self._scales[2], self._scales[3]
        grf_in = torch.stack([at[i] * sc[i] + off[i] for i in range(3)], 0)
        grf = _rotate_t(rot, grf_in, transpose=False) * st
        res = _rotate_t(rot, self.residual_scale * at, transpose=False) * (1.0 - st)
        return grf.permute(2, 1, 0), res.permute(2, 1, 0)
