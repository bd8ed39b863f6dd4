"""The viewer: a viser server, its lanes (one robot each, side by side or overlaid) and the play loop.

`ViewerApp` composes the pieces and owns the only state that changes: the lanes' sources step together
(same start state, same control period), every step is recorded in a `Playback`, and the scene draws the
step the cursor points at. A background thread paces the steps at `speed` x real time; GUI callbacks (viser's
thread pool) and the thread share one lock, so a λ change or a reset never lands in the middle of a step.

`start_viewer(...)` is the entry point for the CLI and the service: it builds the lanes for runs or a motion,
starts the server and returns `(app, url)`; `app.load(...)` swaps the lanes of a running viewer so a service can
keep one server and reuse it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import viser

from mhit_core import homotopy
from mhit_core.robot import scenes
from mhit_core.viewer.host import Lane, ViewerConfig
from mhit_core.viewer.panel import Panel
from mhit_core.viewer.playback import Playback, Snapshot
from mhit_core.viewer.scene import WorldDrawing
from mhit_core.viewer.types import LaneSpec, SweepFn

# callers import the viewer from here, its options and lane types included (they live in `host` and `types`)
__all__ = ["Lane", "LaneSpec", "SweepFn", "ViewerApp", "ViewerConfig", "start_viewer"]


class ViewerApp:
    """One viser server showing a set of lanes; see the module docstring. Its panel and video writer see it as a
    `viewer.host.ViewerHost`."""

    def __init__(
        self,
        lanes: Sequence[LaneSpec],
        scene: scenes.SceneConfig | None = None,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        config: ViewerConfig | None = None,
        sweep: SweepFn | None = None,
        title: str = "mhit viewer",
    ) -> None:
        self.config = config or ViewerConfig()
        self.scene_cfg = scene or scenes.SceneConfig()
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.gui.configure_theme(control_width="large", titlebar_content=None)
        self.host = host
        self.port = self.server.get_port()  # viser silently moves on from a busy port
        self.title = title
        self.lock = threading.RLock()
        self.lanes: list[Lane] = []
        self.playback = Playback([])
        self.playback.speed = self.config.speed
        self.sweep_fn = sweep
        self.sweep_result: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.events: list[tuple[str, object]] = []  # what GUI callbacks did, newest last (tests, logs)
        self.draws = 0
        self._pushes = 0
        self._stop = threading.Event()
        self._model = scenes.build_model(self.scene_cfg)  # geometry only: world geoms and kinematics
        self.server.scene.set_up_direction("+z")
        # No HDRI: under the software WebGL of headless/remote machines it washes the scene out to white.
        self.server.scene.configure_environment_map(hdri=None)
        self.server.scene.add_light_ambient("/ambient", intensity=1.2)
        cam = self.server.initial_camera
        cam.position, cam.look_at = (0.6, -2.2, 0.9), (0.3, 0.0, 0.25)
        self.world = WorldDrawing(self.server, self._model, "")
        self.panel = Panel(self)
        self.load(lanes, sweep=sweep)
        self._thread = threading.Thread(target=self._loop, name="mhit-viewer", daemon=True)
        self._thread.start()

    # ----------------------------------------------------------------------------------------------------------
    # lanes

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def load(
        self,
        lanes: Sequence[LaneSpec],
        sweep: SweepFn | None = None,
        scene: scenes.SceneConfig | None = None,
        title: str | None = None,
    ) -> None:
        """Replace the lanes shown (a service reuses one viewer for different runs), and the scene if given."""
        with self.lock:
            for lane in self.lanes:
                self.server.scene.remove_by_name(lane.drawing.root)
            if scene is not None and scene != self.scene_cfg:
                self.scene_cfg = scene
                self._model = scenes.build_model(scene)
                self.server.scene.remove_by_name("/world")
                self.world = WorldDrawing(self.server, self._model, "")
            if title is not None:
                self.title = title
                self.panel.title.content = f"**{title}**"
            self.lanes = [
                Lane(self.server, i, spec, self._model, self.config.style) for i, spec in enumerate(lanes)
            ]
            speed = self.playback.speed
            self.playback = Playback([lane.track for lane in self.lanes])
            self.playback.speed = speed
            self.sweep_fn = sweep
            self.sweep_result = None
            self.set_layout(self.config.layout)
            self.panel.on_lanes_changed()
            self.reset()
            self.playback.playing = self.config.autoplay and bool(self.lanes)
        self.panel.sync()

    def fullbody_lanes(self) -> list[Lane]:
        return [lane for lane in self.lanes if lane.source.kind == "fullbody"]

    # ----------------------------------------------------------------------------------------------------------
    # controls (the panel calls these; so can a script)

    def play(self, playing: bool = True) -> None:
        with self.lock:
            self.playback.playing = playing
        self.panel.sync()

    def set_speed(self, speed: float) -> None:
        self.playback.speed = float(np.clip(speed, 0.01, 10.0))

    def reset(self) -> None:
        """Every lane back to the common start state; the recording starts over."""
        with self.lock:
            self.playback.clear()
            self.playback.record([lane.source.reset() for lane in self.lanes])
            self._draw()

    def step(self, draw: bool = True) -> bool:
        """Advance one control step: replay a recorded one, or simulate a new one at the live edge.

        Returns False when the episode had ended (the caller loops or pauses).
        """
        with self.lock:
            if not self.lanes:
                return False
            if not self.playback.at_live_edge:
                self.playback.seek(self.playback.index + 1)
            else:
                current = self.playback.current()
                if current is not None and all(s.done for s in current):
                    return False
                self.playback.record([lane.source.step() for lane in self.lanes])
            if draw:
                self._draw()
            return True

    def seek(self, index: int) -> None:
        with self.lock:
            self.playback.seek(index)
            self._draw()

    def set_lambda(self, lam: float) -> dict[str, dict[str, np.ndarray]]:
        """Re-parameterise every full-body lane's model in place (Eq. 2), redraw the inertia, replay from the start."""
        lam = homotopy.check_lam(lam)
        radii = {}
        with self.lock:
            for lane in self.fullbody_lanes():
                lane.source.set_lambda(lam)
                model = lane.source.inertia_model()
                if model is not None and lane.drawing.fullbody is not None:
                    radii[lane.spec.title] = lane.drawing.fullbody.refresh_inertia(model)
            self.reset()
        self.events.append(("lambda", lam))
        return radii

    def set_profile(self, profile: str | None) -> int:
        """Every policy-driven full-body lane under a deployment profile (`fullbody.sim2real.PROFILES`; None: off),
        replayed from the start; the number of lanes that switched."""
        n = 0
        with self.lock:
            for lane in self.fullbody_lanes():
                if lane.source.set_profile(profile):
                    n += 1
                    model = lane.source.inertia_model()
                    if model is not None and lane.drawing.fullbody is not None:
                        lane.drawing.fullbody.refresh_inertia(model)
            self.reset()
        self.events.append(("profile", profile))
        return n

    def push(self, force: Sequence[float], torque: Sequence[float], duration: float) -> int:
        """A wrench on every full-body trunk (xfrc_applied) for `duration` seconds, starting at the next step."""
        n = 0
        with self.lock:
            # The simulations are at the newest recorded step: a push acts from there, so a scrubbed-back
            # view jumps to the live edge first.
            self.playback.seek(self.playback.length - 1)
            for lane in self.fullbody_lanes():
                steps = max(1, round(duration / lane.source.control_dt))
                lane.source.push(np.asarray(force, float), np.asarray(torque, float), steps)
                n += 1
        self._pushes += 1
        self.events.append(("push", (tuple(force), tuple(torque), duration)))
        return n

    def set_layout(self, layout: str) -> None:
        self.config.layout = layout
        ghost = layout == "overlay"
        spacing = self.config.style.lane_spacing
        for i, lane in enumerate(self.lanes):
            offset = 0.0 if ghost else -spacing * (i - (len(self.lanes) - 1) / 2)
            lane.drawing.place(offset, ghost)
        self.panel.show_layout(layout)
        with self.lock:
            self._draw()

    def show_inertia(self, visible: bool) -> None:
        for lane in self.fullbody_lanes():
            if lane.drawing.fullbody is not None:
                lane.drawing.fullbody.show_inertia(visible)

    def run_sweep(self, lams: Sequence[float] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return and success of the policy against lambda (blocking; the panel runs it in a thread)."""
        if self.sweep_fn is None:
            raise RuntimeError(
                "no λ sweep for these lanes: it needs a motion environment and a full-body lane"
            )
        lam_arr = np.asarray(lams if lams is not None else self.config.sweep_lams, dtype=np.float64)
        returns, success = self.sweep_fn(lam_arr, self.panel.sweep_progress)
        self.sweep_result = (lam_arr, np.asarray(returns, float), np.asarray(success, float))
        self.panel.show_sweep(*self.sweep_result)
        self.events.append(("sweep", lam_arr.tolist()))
        return self.sweep_result

    def save_rollout(self, path: Path | None = None) -> tuple[Path, Path]:
        """Write the recorded rollout (npz + json) and return both paths."""
        with self.lock:
            if path is None:
                root = self.config.record_dir or Path("recordings")
                path = Path(root) / time.strftime("rollout-%Y%m%d-%H%M%S")
            meta = {"scene": self.scene_cfg.to_dict(), "lanes_meta": [lane.spec.meta for lane in self.lanes]}
            out = self.playback.save(path, meta)
        self.events.append(("save", str(out[0])))
        return out

    # ----------------------------------------------------------------------------------------------------------
    # drawing and the loop

    def _draw(self) -> None:
        snaps = self.playback.current()
        if snaps is None:
            return
        with self.server.atomic():
            for lane, snap in zip(self.lanes, snaps, strict=True):
                path = lane.track.com_path(self.playback.index, self.config.style.trail_points)
                lane.drawing.draw(snap, path)
            self.panel.show_state(snaps)
            self.panel.sync()
        self.draws += 1

    def current(self) -> list[Snapshot] | None:
        return self.playback.current()

    def _loop(self) -> None:
        next_t = last_draw = time.perf_counter()
        while not self._stop.is_set():
            if not self.playback.playing or not self.lanes:
                time.sleep(0.02)
                next_t = time.perf_counter()
                continue
            dt = min(lane.source.control_dt for lane in self.lanes) / max(self.playback.speed, 1e-3)
            now = time.perf_counter()
            draw = now - last_draw >= 1.0 / self.config.max_draw_hz
            try:
                advanced = self.step(draw=draw)
            except Exception as exc:  # a failing policy or backend pauses the viewer; it never kills the loop
                self.events.append(("error", f"{type(exc).__name__}: {exc}"))
                self.play(False)
                for client in self.server.get_clients().values():
                    client.add_notification("Rollout stopped", f"{type(exc).__name__}: {exc}", color="red")
                continue
            if draw:
                last_draw = now
            if not advanced:
                with self.lock:
                    self._draw()  # the end state, which the draw-rate cap may have skipped
                if self.config.loop:
                    time.sleep(0.5)
                    self.reset()
                else:
                    self.play(False)
            next_t += dt
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.25:  # far behind (slow simulation): do not try to catch up
                next_t = time.perf_counter()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.server.stop()


def start_viewer(
    lanes: Sequence[LaneSpec],
    scene: scenes.SceneConfig | None = None,
    host: str = "127.0.0.1",
    port: int = 8080,
    **kwargs,
) -> tuple[ViewerApp, str]:
    """Start a viewer on these lanes and return it with its address (the real port, read back from viser)."""
    app = ViewerApp(lanes, scene, host=host, port=port, **kwargs)
    return app, app.url
