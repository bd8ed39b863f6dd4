"""The viewer process of the service: one `ViewerHub` driven over a private pipe (`python -m mhit_core.viewer.control`).

The API keeps torch out of its own process and its event loop free of rollouts, so `mhit serve` runs the viewer
as a child process and tells it which runs to show. viser cannot read `?run=` from the page's URL, hence this
control channel: JSON lines on the child's stdin (requests) and on its original stdout (replies; anything else
the process prints is moved to stderr, so a stray print never corrupts the protocol). A pipe needs no port and
no authentication: only the parent can speak to it, and the child exits when the pipe closes (the API is gone).

    -> {"id": 1, "op": "open", "runs": ["/data/runs/run-000003"], "motion": "trot", "show_srb": true}
    <- {"id": 1, "ok": true, "url": "http://127.0.0.1:8001", "port": 8001, "pid": 4242, ...state}
    -> {"id": 2, "op": "state"}          <- the same state: lanes (title, kind, meta, scene nodes), title
    -> {"id": 3, "op": "close"}          <- {"ok": true}, then the process exits
    errors: {"id": n, "ok": false, "error": "one line", "kind": "lane" | "internal"}

The first line the child writes is `{"ready": true, "pid": ...}` (before any viser server exists; the server
starts at the first `open`). While no browser is connected the playback is paused, so a viewer that nobody
watches costs no CPU next to the training jobs; it resumes when a client connects.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import traceback
from pathlib import Path
from typing import Any, TextIO

from mhit_core.viewer.hub import ViewerHub


class IdlePause:
    """Pause the playback while no browser is connected; resume what was playing when one connects."""

    def __init__(self, hub: ViewerHub) -> None:
        self.hub = hub
        self.paused_idle = False
        self._hooked = None

    def hook(self) -> None:
        app = self.hub.app
        if app is None or self._hooked is app.server:
            return
        self._hooked = app.server
        app.server.on_client_connect(lambda _client: self._changed())
        app.server.on_client_disconnect(lambda _client: self._changed())

    def _changed(self) -> None:
        app = self.hub.app
        if app is None:
            return
        clients = len(app.server.get_clients())
        if clients == 0 and app.playback.playing:
            self.paused_idle = True
            app.play(False)
        elif clients > 0 and self.paused_idle:
            self.paused_idle = False
            app.play(True)

    def after_load(self) -> None:
        self.hook()
        self.paused_idle = False
        self._changed()


def state(hub: ViewerHub, idle: IdlePause) -> dict[str, Any]:
    app = hub.app
    out: dict[str, Any] = {"pid": os.getpid(), "url": hub.url, "opened": list(hub.opened)}
    if app is None:
        return out | {"port": None, "lanes": [], "title": None, "clients": 0}
    nodes = list(getattr(app.server.scene, "_handle_from_node_name", {}))
    lanes = []
    for lane in app.lanes:
        root = lane.drawing.root
        lanes.append(
            {
                "title": lane.spec.title,
                "kind": lane.source.kind,
                "meta": {k: v for k, v in lane.spec.meta.items() if isinstance(v, str | int | float | bool)},
                "root": root,
                "nodes": sum(1 for n in nodes if n == root or n.startswith(root + "/")),
            }
        )
    return out | {
        "port": app.port,
        "title": app.title,
        "lanes": lanes,
        "scene": app.scene_cfg.kind,
        "playing": bool(app.playback.playing),
        "paused_idle": idle.paused_idle,
        "clients": len(app.server.get_clients()),
    }


def handle(hub: ViewerHub, idle: IdlePause, req: dict[str, Any]) -> dict[str, Any]:
    from mhit_core.viewer.lanes import LaneError

    op = req.get("op")
    try:
        if op == "open":
            hub.open(
                [str(r) for r in req.get("runs") or []],
                motion=req.get("motion"),
                show_srb=bool(req.get("show_srb", True)),
            )
            idle.after_load()
            return {"ok": True} | state(hub, idle)
        if op == "state":
            return {"ok": True} | state(hub, idle)
        if op == "close":
            return {"ok": True}
        return {"ok": False, "kind": "internal", "error": f"unknown op {op!r}"}
    except LaneError as exc:
        return {"ok": False, "kind": "lane", "error": str(exc).splitlines()[0] if str(exc) else "cannot show"}
    except Exception as exc:  # noqa: BLE001 - the process stays up; the API gets one line
        traceback.print_exc(file=sys.stderr)
        return {"ok": False, "kind": "internal", "error": f"{type(exc).__name__}: {exc}".splitlines()[0]}


def serve(hub: ViewerHub, requests: TextIO, replies: TextIO) -> None:
    """Answer requests until `close` or the end of the pipe."""
    idle = IdlePause(hub)
    lock = threading.Lock()

    def reply(obj: dict[str, Any]) -> None:
        with lock:
            replies.write(json.dumps(obj, default=str) + "\n")
            replies.flush()

    reply({"ready": True, "pid": os.getpid()})
    try:
        for line in requests:
            line = line.strip()
            if not line:
                continue
            try:
                req = json.loads(line)
            except ValueError:
                reply({"ok": False, "kind": "internal", "error": "not a JSON request"})
                continue
            out = handle(hub, idle, req)
            reply({"id": req.get("id")} | out)
            if req.get("op") == "close":
                break
    finally:
        hub.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8080)
    parser.add_argument("--runs-root", default=None, help="run folders offered in the panel's Runs dropdown")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (one environment per lane)")
    args = parser.parse_args(argv)
    # The protocol owns the original stdout; every other write to fd 1 goes to stderr.
    replies = os.fdopen(os.dup(1), "w", buffering=1, encoding="utf-8")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(max(1, args.threads))
    kwargs: dict[str, Any] = {}
    if args.runs_root and Path(args.runs_root).is_dir():
        kwargs["runs_root"] = Path(args.runs_root)
    hub = ViewerHub(host=args.host, port=args.port, **kwargs)
    for sig in (signal.SIGTERM, signal.SIGINT):  # close the server cleanly, without a traceback
        signal.signal(sig, lambda *_: sys.exit(0))
    serve(hub, sys.stdin, replies)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
