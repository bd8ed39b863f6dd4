"""What the viewer's parts know of the app that hosts them: its options (`ViewerConfig`), its lanes (`Lane`)
and the surface the panel and the video writer call (`ViewerHost`, which `viewer.app.ViewerApp` provides).

Apart from `viewer.app` so that the panel and the video writer, which the app builds and calls, need not import
the app (type hints included): the app imports them, never the reverse. Apart from `viewer.types` too, whose
lane builders must not pull in viser's scene drawing.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import mujoco
import numpy as np
import viser

from mhit_core import homotopy
from mhit_core.robot import scenes
from mhit_core.viewer.playback import Playback, Track
from mhit_core.viewer.scene import LaneDrawing, SceneStyle
from mhit_core.viewer.types import LaneSpec, SweepFn


@dataclass
class ViewerConfig:
    """The viewer's options (JSON-serialisable; documented in docs/viewer.md)."""

    speed: float = 1.0  # simulated seconds per wall-clock second
    max_draw_hz: float = 60.0  # draws are skipped beyond this rate at high speed (steps never are)
    layout: str = "side by side"  # or "overlay" (SRB drawn as a ghost over the full body)
    autoplay: bool = True
    loop: bool = True  # restart from the start state when an episode ends
    sweep_lams: tuple[float, ...] = (0.01, 0.05, 0.1, 0.2, 0.4, 0.6, 0.8, 1.0)
    record_dir: Path | None = None  # where "save rollout" writes; None = ./recordings
    runs_root: Path | None = None  # a folder of run directories offered in the "Runs" dropdown
    style: SceneStyle = field(default_factory=SceneStyle)


class Lane:
    """A lane: its spec, its drawing and its recorded track."""

    def __init__(
        self, server: viser.ViserServer, index: int, spec: LaneSpec, model: mujoco.MjModel, style
    ) -> None:
        self.spec = spec
        self.source = spec.source
        self.track = Track(spec.title, spec.source.kind)
        self.drawing = LaneDrawing(
            server, index, spec.title, spec.source.kind, model, homotopy.nominal_composite(), style
        )


class ViewerHost(Protocol):
    """The app as its panel and video writer see it: its state and the controls they call (`viewer.app`)."""

    server: viser.ViserServer
    config: ViewerConfig
    title: str
    lock: threading.RLock
    lanes: list[Lane]
    playback: Playback
    sweep_fn: SweepFn | None
    events: list[tuple[str, object]]
    _model: mujoco.MjModel

    def load(
        self,
        lanes: Sequence[LaneSpec],
        sweep: SweepFn | None = None,
        scene: scenes.SceneConfig | None = None,
        title: str | None = None,
    ) -> None: ...

    def fullbody_lanes(self) -> list[Lane]: ...

    def play(self, playing: bool = True) -> None: ...

    def set_speed(self, speed: float) -> None: ...

    def reset(self) -> None: ...

    def step(self, draw: bool = True) -> bool: ...

    def seek(self, index: int) -> None: ...

    def set_lambda(self, lam: float) -> dict[str, dict[str, np.ndarray]]: ...

    def set_profile(self, profile: str | None) -> int: ...

    def push(self, force: Sequence[float], torque: Sequence[float], duration: float) -> int: ...

    def set_layout(self, layout: str) -> None: ...

    def show_inertia(self, visible: bool) -> None: ...

    def run_sweep(self, lams: Sequence[float] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...

    def save_rollout(self, path: Path | None = None) -> tuple[Path, Path]: ...
