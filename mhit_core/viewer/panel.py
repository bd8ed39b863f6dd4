"""The viewer's GUI panel: playback, the λ slider and sweep plot, disturbances, comparison and recording.

The panel holds no simulation state: every control calls a method of the app (`viewer.host.ViewerHost`, which
`viewer.app.ViewerApp` provides), and `sync()` / `show_*()` write the app's state back into the widgets. Writes from the app set `_syncing`, because viser runs a
handle's update callbacks on programmatic assignment too, and a scrub slider following playback must not
be mistaken for the user scrubbing.
"""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING

import numpy as np
import viser
import viser.uplot

from mhit_core.viewer.playback import Snapshot

if TYPE_CHECKING:  # pragma: no cover
    from mhit_core.viewer.host import ViewerHost


class Panel:
    def __init__(self, app: ViewerHost) -> None:
        self.app = app
        gui = app.server.gui
        self._syncing = False
        self._compare_t = 0.0
        self._sweep_thread: threading.Thread | None = None
        self.title = gui.add_markdown(f"**{app.title}**")
        self.status = gui.add_markdown("")
        self.runs: viser.GuiDropdownHandle | None = None
        if app.config.runs_root is not None:
            with gui.add_folder("Runs"):
                self.runs = gui.add_dropdown("Open run", options=("—",) + tuple(self._run_names()))
                self.runs_refresh = gui.add_button("Refresh list", icon=viser.Icon.REFRESH)

        with gui.add_folder("Playback"):
            self.play_btn = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
            self.step_btn = gui.add_button("Step", icon=viser.Icon.PLAYER_TRACK_NEXT)
            self.reset_btn = gui.add_button("Reset", icon=viser.Icon.REFRESH)
            self.speed = gui.add_slider("Speed", min=0.05, max=2.0, step=0.05, initial_value=app.config.speed)
            self.scrub = gui.add_slider("Step #", min=0, max=1, step=1, initial_value=0)
            self.loop = gui.add_checkbox("Loop episodes", initial_value=app.config.loop)
            self.layout = gui.add_dropdown(
                "Layout", options=("side by side", "overlay"), initial_value=app.config.layout
            )
            self.inertia = gui.add_checkbox("Inertia ellipsoids", initial_value=app.config.style.show_inertia)

        with gui.add_folder("Homotopy λ"):
            self.lam = gui.add_slider("λ", min=0.01, max=1.0, step=0.01, initial_value=1.0)
            self.sweep_btn = gui.add_button("Run λ sweep", icon=viser.Icon.CHART_LINE)
            self.sweep_bar = gui.add_progress_bar(0.0, visible=False)
            self.sweep_plot = gui.add_uplot(
                data=(np.array([0.01, 1.0]), np.array([np.nan, np.nan]), np.array([np.nan, np.nan])),
                series=(
                    viser.uplot.Series(label="λ"),
                    viser.uplot.Series(label="return", stroke="#1e78e6", width=2, scale="y"),
                    viser.uplot.Series(label="success", stroke="#e6781e", width=2, scale="s"),
                ),
                scales={"x": {"time": False}, "y": {"auto": True}, "s": {"auto": False, "range": (0.0, 1.0)}},
                axes=(
                    viser.uplot.Axis(label="λ"),
                    viser.uplot.Axis(label="return", scale="y"),
                    viser.uplot.Axis(label="success", scale="s", side=1),
                ),
                title="policy vs λ",
                aspect=1.6,
            )

        with gui.add_folder("Sim-to-real"):
            from mhit_core.fullbody.sim2real import PROFILES

            self.profile = gui.add_dropdown("Deploy profile", options=("off", *PROFILES), initial_value="off")
            self.profile_note = gui.add_markdown("")

        with gui.add_folder("Disturbance"):
            self.force = [gui.add_slider(f"F{a} (N)", -300.0, 300.0, 5.0, 0.0) for a in "xyz"]
            self.torque = [gui.add_slider(f"τ{a} (N·m)", -40.0, 40.0, 1.0, 0.0) for a in "xyz"]
            self.push_s = gui.add_slider("duration (s)", 0.02, 0.5, 0.02, 0.1)
            self.push_btn = gui.add_button("Push", icon=viser.Icon.HAND_STOP)

        with gui.add_folder("Compare"):
            self.compare = gui.add_markdown("")

        with gui.add_folder("Record"):
            self.save_btn = gui.add_button("Save rollout", icon=viser.Icon.DEVICE_FLOPPY)
            self.video_btn = gui.add_button("Save video", icon=viser.Icon.MOVIE)
            self.saved = gui.add_markdown("")

        self._wire()
        self._wire_runs()

    # ----------------------------------------------------------------------------------------------------------

    def _wire(self) -> None:
        app = self.app

        @self.play_btn.on_click
        def _(event: viser.GuiEvent) -> None:
            app.events.append(("play", event.client_id))
            app.play(not app.playback.playing)

        @self.step_btn.on_click
        def _(event: viser.GuiEvent) -> None:
            app.play(False)
            app.step()
            self.sync()
            app.events.append(("step", event.client_id))

        @self.reset_btn.on_click
        def _(event: viser.GuiEvent) -> None:
            app.reset()
            self.sync()
            app.events.append(("reset", event.client_id))

        @self.speed.on_update
        def _(_: viser.GuiEvent) -> None:
            app.set_speed(self.speed.value)

        @self.scrub.on_update
        def _(_: viser.GuiEvent) -> None:
            if self._syncing:
                return
            app.play(False)
            app.seek(int(self.scrub.value))

        @self.loop.on_update
        def _(_: viser.GuiEvent) -> None:
            app.config.loop = bool(self.loop.value)

        @self.layout.on_update
        def _(_: viser.GuiEvent) -> None:
            if not self._syncing:
                app.set_layout(str(self.layout.value))

        @self.inertia.on_update
        def _(_: viser.GuiEvent) -> None:
            app.show_inertia(bool(self.inertia.value))

        @self.lam.on_update
        def _(_: viser.GuiEvent) -> None:
            if self._syncing:
                return
            app.set_lambda(float(self.lam.value))
            app.play(True)

        @self.profile.on_update
        def _(event: viser.GuiEvent) -> None:
            if self._syncing:
                return
            name = None if self.profile.value == "off" else str(self.profile.value)
            n = app.set_profile(name)
            self.profile_note.content = (
                f"{n} full-body lane(s) under `{name}`: rotor, envelope, latency, randomisation, noise"
                if name and n
                else ("no policy-driven full-body lane" if name else "")
            )
            app.play(True)

        @self.sweep_btn.on_click
        def _(event: viser.GuiEvent) -> None:
            app.events.append(("sweep_click", event.client_id))
            if self._sweep_thread is not None and self._sweep_thread.is_alive():
                return
            self._sweep_thread = threading.Thread(target=self._sweep, daemon=True)
            self._sweep_thread.start()

        @self.push_btn.on_click
        def _(event: viser.GuiEvent) -> None:
            force = [h.value for h in self.force]
            torque = [h.value for h in self.torque]
            n = app.push(force, torque, float(self.push_s.value))
            if n == 0 and event.client is not None:
                event.client.add_notification("No push", "pushes act on full-body lanes only", color="yellow")
            app.play(True)

        @self.save_btn.on_click
        def _(event: viser.GuiEvent) -> None:
            npz, js = app.save_rollout()
            self.saved.content = f"saved `{npz}`"
            if event.client is not None:
                event.client.send_file_download(npz.name, npz.read_bytes())

        @self.video_btn.on_click
        def _(event: viser.GuiEvent) -> None:
            from mhit_core.viewer.video import VideoUnavailable, save_video

            try:
                path = save_video(app)
            except VideoUnavailable as exc:
                self.saved.content = f"no video: {exc}"
                return
            self.saved.content = f"saved `{path}`"
            if event.client is not None:
                event.client.send_file_download(path.name, path.read_bytes())

    def _run_names(self) -> list[str]:
        root = self.app.config.runs_root
        if root is None or not root.is_dir():
            return []
        found = {p.parent.parent for p in root.glob("**/checkpoints/latest.pt")}
        return sorted(str(p.relative_to(root)) for p in found)

    def _wire_runs(self) -> None:
        app = self.app
        if self.runs is None:
            return

        @self.runs.on_update
        def _(event: viser.GuiEvent) -> None:
            if self._syncing or self.runs.value == "—":
                return
            from mhit_core.viewer.lanes import LaneError, build_lanes, resolve_run

            try:
                built = build_lanes([resolve_run(str(app.config.runs_root / self.runs.value))])
            except (LaneError, ImportError, ValueError, KeyError) as exc:
                if event.client is not None:
                    event.client.add_notification("Cannot open run", str(exc), color="red")
                return
            app.load(built.lanes, sweep=built.sweep, scene=built.scene, title=built.title)
            app.events.append(("open_run", self.runs.value))

        @self.runs_refresh.on_click
        def _(_: viser.GuiEvent) -> None:
            self.runs.options = ("—",) + tuple(self._run_names())

    def _sweep(self) -> None:
        self.sweep_bar.visible = True
        self.sweep_btn.disabled = True
        try:
            self.app.run_sweep()
        except Exception as exc:  # the GUI thread must survive a failed sweep; the user sees why
            self.app.events.append(("sweep_error", str(exc)))
            self.saved.content = f"λ sweep failed: {exc}"
        finally:
            self.sweep_bar.visible = False
            self.sweep_btn.disabled = False

    # ----------------------------------------------------------------------------------------------------------
    # app -> widgets

    def on_lanes_changed(self) -> None:
        has_full = bool(self.app.fullbody_lanes())
        self.lam.disabled = not has_full
        self.push_btn.disabled = not has_full
        self.sweep_btn.disabled = self.app.sweep_fn is None
        self.sweep_btn.hint = None if self.app.sweep_fn else "needs a motion environment and a full-body lane"

    def sync(self) -> None:
        pb = self.app.playback
        self._syncing = True
        try:
            label = "Pause" if pb.playing else "Play"
            if self.play_btn.label != label:
                self.play_btn.label = label
                self.play_btn.icon = viser.Icon.PLAYER_PAUSE if pb.playing else viser.Icon.PLAYER_PLAY
            top = max(pb.length - 1, 1)
            if self.scrub.max != top:
                self.scrub.max = top
            if pb.index >= 0 and self.scrub.value != pb.index:
                self.scrub.value = pb.index
        finally:
            self._syncing = False

    def show_state(self, snaps: list[Snapshot]) -> None:
        lanes = self.app.lanes
        lam = next(
            (s.lam for lane, s in zip(lanes, snaps, strict=True) if lane.source.kind == "fullbody"), None
        )
        lam_txt = f"{lam:.3f}" if lam is not None else "—"
        # The longest-running lane's clock: a lane whose episode ended early holds its last state.
        live = max(snaps, key=lambda s: s.t)
        ended = sum(s.done for s in snaps)
        self.status.content = (
            f"t **{live.t:.2f} s** · phase **{live.phase:.2f}** · λ **{lam_txt}** · step {self.app.playback.index}"
            + (f" · {ended}/{len(snaps)} lanes ended" if ended else "")
        )
        # The comparison table is a large message: refresh it a few times a second, and always at an end.
        now = time.perf_counter()
        if now - self._compare_t < 0.25 and not ended:
            return
        self._compare_t = now
        rows = ["| lane | kind | return | success | peak CoM z |", "|---|---|---|---|---|"]
        for lane, s in zip(lanes, snaps, strict=True):
            ok = "—" if s.success is None else ("yes" if s.success else "no")
            peak = lane.track.peak_height(self.app.playback.index)
            rows.append(f"| {lane.spec.title} | {lane.source.kind} | {s.ret:.2f} | {ok} | {peak:.2f} m |")
        extra = [
            f"- **{lane.spec.title}**: " + ", ".join(f"{k} {v}" for k, v in lane.spec.meta.items())
            for lane in lanes
            if lane.spec.meta
        ]
        self.compare.content = "\n".join(rows + ([""] + extra if extra else []))

    def show_layout(self, layout: str) -> None:
        self._syncing = True
        try:
            if self.layout.value != layout:
                self.layout.value = layout
        finally:
            self._syncing = False

    def sweep_progress(self, fraction: float) -> None:
        self.sweep_bar.value = float(np.clip(100.0 * fraction, 0.0, 100.0))

    def show_sweep(self, lams: np.ndarray, returns: np.ndarray, success: np.ndarray) -> None:
        self.sweep_plot.data = (lams, returns, success)
