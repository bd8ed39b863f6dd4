"""`torch.compile` with an eager fallback: what the environment's compiled paths (the generic step's pieces in
env.py, the fused SRB step in srb_step.py) are built with, so a run never fails for want of a compiler."""

from __future__ import annotations

import warnings

import torch


def maybe_compile(fn, enabled: bool, fullgraph: bool = False):
    """`torch.compile(fn)` when enabled; if compiling fails (no C++ toolchain, an unsupported construct, a graph
    break under `fullgraph`) the eager function is used, with a warning, so a run never fails for want of a
    compiler."""
    if not enabled:
        return fn
    compiled = torch.compile(fn, dynamic=False, fullgraph=fullgraph)
    state = {"fn": compiled}

    def call(*args, **kwargs):
        try:
            return state["fn"](*args, **kwargs)
        except Exception as exc:  # noqa: BLE001 - any compiler failure falls back to eager
            if state["fn"] is fn:
                raise
            warnings.warn(
                f"torch.compile failed ({type(exc).__name__}: {exc}); running eagerly", stacklevel=2
            )
            state["fn"] = fn
            return fn(*args, **kwargs)

    return call


__all__ = ["maybe_compile"]
