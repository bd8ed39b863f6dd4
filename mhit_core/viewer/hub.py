"""One viewer per process, started on demand and reused: what the service calls from a run page.

`ViewerHub.open(runs)` starts the viser server on the first call and, on later calls, swaps the lanes of the
same server (same URL), so a dashboard can link every run to one address. Thread-safe; imports the science
lazily, so the API can hold a hub without importing torch at import time.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any


class ViewerHub:
    def __init__(self, host: str = "127.0.0.1", port: int = 8080, **viewer_config: Any) -> None:
        self.host = host
        self.port = port
        self.viewer_config = viewer_config  # ViewerConfig fields (speed, layout, record_dir, runs_root, ...)
        self.app = None
        self._lock = threading.Lock()
        self.opened: list[str] = []

    @property
    def url(self) -> str | None:
        return None if self.app is None else self.app.url

    def open(self, runs: Sequence[str | Path] = (), motion: str | None = None, show_srb: bool = True) -> str:
        """Show these runs (or a motion with the zero policy); returns the viewer's address.

        Raises `lanes.LaneError` (a ValueError, one-line message) for a run that cannot be shown.
        """
        from mhit_core.viewer.app import ViewerConfig, start_viewer
        from mhit_core.viewer.lanes import build_lanes, resolve_run

        refs = [resolve_run(str(r)) for r in runs]
        built = build_lanes(refs, motion=motion, show_srb=show_srb)
        with self._lock:
            if self.app is None:
                cfg = ViewerConfig(**self.viewer_config)
                if cfg.record_dir is None and refs and refs[0].run_dir is not None:
                    cfg.record_dir = refs[0].run_dir / "recordings"
                self.app, _ = start_viewer(
                    built.lanes, built.scene, host=self.host, port=self.port, config=cfg, sweep=built.sweep,
                    title=built.title,
                )  # fmt: skip
            else:
                if refs and refs[0].run_dir is not None and "record_dir" not in self.viewer_config:
                    self.app.config.record_dir = refs[0].run_dir / "recordings"
                self.app.load(built.lanes, sweep=built.sweep, scene=built.scene, title=built.title)
            self.opened = [str(r) for r in runs]
            return self.app.url

    def close(self) -> None:
        with self._lock:
            if self.app is not None:
                self.app.stop()
                self.app = None
