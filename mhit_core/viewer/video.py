"""A video of the recorded full-body rollout, where an offscreen GL backend exists.

MuJoCo's `Renderer` needs an OpenGL context (EGL or OSMesa without a display; set `MUJOCO_GL` before
mujoco is imported to choose). Where none can be made the viewer says so and carries on: the rollout file
(playback.py) is the primary record, the video a convenience. Frames are written as an animated GIF with
Pillow, so no video encoder is needed.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

import mujoco
import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from mhit_core.viewer.host import ViewerHost


class VideoUnavailable(RuntimeError):
    """No offscreen GL backend (or nothing recorded): the video is skipped, the reason is the message."""


def render_frames(
    model: mujoco.MjModel, qpos: np.ndarray, width: int = 480, height: int = 320, every: int = 2
) -> list[np.ndarray]:
    try:
        renderer = mujoco.Renderer(model, height, width)
    except Exception as exc:  # no display, no EGL/OSMesa: each backend raises its own error type
        raise VideoUnavailable(f"no offscreen GL backend ({type(exc).__name__}: {exc})") from exc
    data = mujoco.MjData(model)
    cam = mujoco.MjvCamera()
    cam.distance, cam.elevation, cam.azimuth = 1.8, -15.0, 135.0
    frames = []
    try:
        for q in qpos[::every]:
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            cam.lookat[:] = data.qpos[:3]
            renderer.update_scene(data, camera=cam)
            frames.append(renderer.render().copy())
    finally:
        renderer.close()
    return frames


def save_video(app: ViewerHost, path: Path | None = None, every: int = 2) -> Path:
    """Render the first full-body lane's recording to a GIF next to the rollout files."""
    from PIL import Image

    with app.lock:
        lanes = [lane for lane in app.fullbody_lanes() if len(lane.track)]
        if not lanes:
            raise VideoUnavailable("no full-body rollout recorded")
        qpos = np.array([s.qpos for s in lanes[0].track.snapshots])
        dt = lanes[0].source.control_dt
    frames = render_frames(app._model, qpos, every=every)
    if path is None:
        root = app.config.record_dir or Path("recordings")
        path = Path(root) / time.strftime("rollout-%Y%m%d-%H%M%S.gif")
    path.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 * dt * every), loop=0)
    return path
