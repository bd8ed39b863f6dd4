"""Viewer updates per second: two robots (SRB + full body) with CoM lines and GRF arrows while the policies run.

An *update* is what the play loop does each control step: step every lane's policy and physics, record the
snapshots, and redraw every lane (body poses, feet, GRF arrows, CoM line over the last `trail_points` steps,
labels, panel) inside one `server.atomic()` block, with a websocket client connected that receives every
message (so viser really serialises and sends them). The baseline, measured in the same run, is the bare
simulation: the same lanes' `step()` without recording or drawing. The ratio updates/s ÷ bare steps/s is the
share of the step rate the viewer keeps; the bar is 30 updates/s. With `--browser` (default when Playwright and
Chromium are present) a third figure has a headless Chromium rendering the page on the same CPUs (worst case:
a user's browser normally runs on another machine).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

BAR = 30.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--motion", default="backflip", help="motion of the lanes (default backflip, zero policy)"
    )
    parser.add_argument(
        "runs", nargs="*", metavar="RUN_OR_CHECKPOINT", help="runs whose policies drive the lanes"
    )
    parser.add_argument("--seconds", type=float, default=6.0, help="seconds per measurement (default 6)")
    parser.add_argument(
        "--rounds", type=int, default=3, help="interleaved rounds, medians reported (default 3)"
    )
    parser.add_argument(
        "--browser", choices=("auto", "yes", "no"), default="auto", help="connect headless Chromium"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _rate(fn, seconds: float, warmup_s: float = 0.0, settle=None) -> float:
    """Calls per second of `fn`; `settle()` (counted in the time) waits for work `fn` left to other threads."""
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < warmup_s:
        fn()
    n, t0 = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        if time.perf_counter() - t0 >= seconds:
            break
    if settle is not None:
        settle()
    return n / (time.perf_counter() - t0)


def run(args: argparse.Namespace) -> int:
    import torch

    torch.set_num_threads(max(1, args.threads))
    from mhit_core.viewer.app import ViewerApp, ViewerConfig
    from mhit_core.viewer.lanes import build_lanes, resolve_run

    runs = [resolve_run(p) for p in args.runs]
    try:
        built = build_lanes(runs, motion=args.motion)
    except ImportError:  # no motion environment in this tree: two standing full-body lanes
        built = build_lanes(runs, motion=None)
        built.lanes = built.lanes * 1
        from mhit_core.viewer.app import LaneSpec
        from mhit_core.viewer.sources import StandingLane

        built.lanes.append(LaneSpec("stand 2", StandingLane(built.scene)))
    lanes = built.lanes
    app = ViewerApp(
        lanes, built.scene, port=0, config=ViewerConfig(autoplay=False, loop=False), sweep=built.sweep
    )
    browser = None
    update_browser = None
    try:

        def bare() -> None:  # the play loop's stepping without recording or drawing (finished lanes hold)
            if all([lane.source.step().done for lane in lanes]):
                for lane in lanes:
                    lane.source.reset()

        def update() -> None:
            if not app.step():
                app.reset()

        # Interleaved rounds, medians: on a shared machine the load changes between measurements. The drain
        # client receives every message, as a browser on another machine would.
        _rate(update, 0.0, warmup_s=3.0)  # first steps pay lazy initialisation (kernels, caches)
        drain = _DrainClient(app.port)
        bare_rates, update_rates = [], []
        try:
            for _ in range(args.rounds):
                bare_rates.append(_rate(bare, args.seconds / args.rounds))
                app.reset()
                # viser sends from its own thread: the round ends when the client has received everything.
                update_rates.append(_rate(update, args.seconds / args.rounds, settle=drain.settle))
        finally:
            drain.close()
        bare_rate, update_rate = float(np.median(bare_rates)), float(np.median(update_rates))
        sent_kib = drain.bytes / 1024 / max(drain.elapsed, 1e-9)
        if args.browser != "no":
            browser = _connect_browser(app, required=args.browser == "yes")
            if browser is not None:
                app.reset()
                update_browser = _rate(update, args.seconds)
        grf_on = sum(lane.drawing.grf.count for lane in app.lanes)
        trail = max(lane.drawing.trail.num_points for lane in app.lanes)
    finally:
        if browser is not None:
            browser[1].close()
            browser[0].stop()
        app.stop()
    best = update_rate  # the browser normally renders on the user's machine; the Chromium figure is the worst case
    out = {
        "machine": f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}",
        "lanes": [f"{lane.spec.title} ({lane.source.kind})" for lane in app.lanes],
        "bare_steps_per_s": round(bare_rate, 1),
        "updates_per_s": round(update_rate, 1),
        "updates_per_s_browser": None if update_browser is None else round(update_browser, 1),
        "ratio_vs_bare": round(update_rate / bare_rate, 3),
        "websocket_kib_per_s": round(sent_kib, 1),
        "bar_updates_per_s": BAR,
        "meets_bar": best >= BAR,
        "trail_points_at_end": trail,
        "grf_arrows_at_end": grf_on,
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(f"lanes: {', '.join(out['lanes'])}; {out['machine']}")
        print(
            f"bare simulation   {bare_rate:8.1f} steps/s   (baseline: the same lanes' steps, no recording or drawing)"
        )
        print(
            f"viewer updates    {update_rate:8.1f} updates/s = {update_rate / bare_rate:.2f} x baseline"
            f" (websocket client, {sent_kib:.0f} KiB/s)"
        )
        if update_browser is not None:
            print(
                f"  with Chromium   {update_browser:8.1f} updates/s = {update_browser / bare_rate:.2f} x baseline"
                " (headless client connected, rendering on the same CPUs)"
            )
        print(f"bar               {BAR:8.1f} updates/s -> {'met' if best >= BAR else 'NOT met'}")
    return 0


class _DrainClient:
    """Connects to the viewer like the web client (viser's subprotocol) and reads every message it is sent."""

    def __init__(self, port: int) -> None:
        import threading

        import viser
        from websockets.sync.client import connect

        self.bytes = 0
        self.elapsed = 0.0
        self._ws = connect(
            f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None
        )
        self._t0 = time.perf_counter()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def settle(self, quiet_s: float = 0.05, timeout_s: float = 10.0) -> None:
        """Wait until no message has arrived for `quiet_s` (the server's queue is flushed)."""
        t_end = time.perf_counter() + timeout_s
        last = -1
        while time.perf_counter() < t_end and last != self.bytes:
            last = self.bytes
            time.sleep(quiet_s)

    def _run(self) -> None:
        try:
            while True:
                self.bytes += len(self._ws.recv())
        except Exception:  # closed
            pass

    def close(self) -> None:
        self.elapsed = time.perf_counter() - self._t0
        self._ws.close()
        self._thread.join(timeout=5)


def _connect_browser(app, required: bool):
    try:
        from playwright.sync_api import sync_playwright

        from mhit_core.viewer.browser import CHROMIUM, CHROMIUM_ARGS
    except ImportError:
        if required:
            raise
        return None
    pw = sync_playwright().start()
    try:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
    except Exception:
        pw.stop()
        if required:
            raise
        return None
    page = browser.new_page(viewport={"width": 960, "height": 640})
    page.goto(app.url, wait_until="load")
    deadline = time.monotonic() + 30
    while not app.server.get_clients() and time.monotonic() < deadline:
        time.sleep(0.1)
    page.wait_for_timeout(1000)
    return pw, browser
