"""Action conversion shared by both backends (paper Sec. III-B-1 and IV-B).

The friction cone projection lives here, once, so that the SRB and the full-body model clip GRFs identically.
"""

from __future__ import annotations

import torch


def project_friction_cone(f: torch.Tensor, normal: torch.Tensor, mu: float, f_max: float) -> torch.Tensor:
    """Project forces onto {f : |f_t| <= mu f_n, f_n >= 0} and then bound the norm by f_max.

    The projection is the Euclidean one onto the second-order cone: a force inside is unchanged, one in the
    polar cone (pulling) becomes zero, and any other lands on the cone's surface. `f` is (..., 3), `normal`
    broadcasts against it and is a unit vector.
    """
    fn = (f * normal).sum(-1, keepdim=True)
    ft_vec = f - fn * normal
    ft = ft_vec.norm(dim=-1, keepdim=True)
    inside = ft <= mu * fn
    polar = mu * ft <= -fn
    # Onto the surface: scalar a = (mu*ft + fn) / (1 + mu^2); f_n' = a, |f_t'| = mu*a.
    a = (mu * ft + fn) / (1.0 + mu * mu)
    t_dir = ft_vec / ft.clamp_min(1e-12)
    on_surface = a * normal + mu * a * t_dir
    out = torch.where(inside, f, torch.where(polar, torch.zeros_like(f), on_surface))
    norm = out.norm(dim=-1, keepdim=True)
    scale = torch.where(norm > f_max, f_max / norm.clamp_min(1e-12), torch.ones_like(norm))
    return out * scale
