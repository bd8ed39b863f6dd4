"""Recorded rollouts: what each lane showed at every control step, for scrubbing, replay and saving.

A `Snapshot` is everything the scene draws for one robot at one instant, taken from a backend's `BodyState`
(plus MuJoCo's `qpos` for the full body). A `Track` is one lane's list of them; a `Playback` is the cursor over
all lanes (they step together from the same start state, so one index addresses the same instant in every lane).
Saving writes one `.npz` (arrays per lane) and a `.json` summary next to it, which the dashboard can offer.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class Snapshot:
    """One robot at one control step, in world coordinates (numpy, unbatched)."""

    t: float  # s since the episode's start
    phase: float  # motion phase in [0, 1]
    lam: float  # the model's lambda (SRB lanes: 0)
    ret: float  # return accumulated so far
    pos: np.ndarray  # (3,) base origin
    rot: np.ndarray  # (3, 3) base -> world
    com: np.ndarray  # (3,) whole-body centre of mass
    feet: np.ndarray  # (4, 3) foot centres, FR FL RR RL
    contact: np.ndarray  # (4,) bool
    grf: np.ndarray  # (4, 3) applied ground reaction force
    qpos: np.ndarray | None = None  # (19,) MuJoCo generalised positions (full body only)
    done: bool = False
    success: bool | None = None  # the motion's success test at the episode's end, where known


_ARRAY_FIELDS = ("pos", "rot", "com", "feet", "contact", "grf")
_SCALAR_FIELDS = ("t", "phase", "lam", "ret")


@dataclass
class Track:
    """One lane's recorded rollout."""

    name: str
    kind: str  # "srb" or "fullbody"
    snapshots: list[Snapshot] = field(default_factory=list)

    def __post_init__(self) -> None:
        # Per-step CoM and its running peak height, kept as arrays so each redraw is a slice, not a scan.
        self._com = np.zeros((256, 3))
        self._peak = np.zeros(256)
        for i, snap in enumerate(list(self.snapshots)):
            self._store(i, snap)

    def __len__(self) -> int:
        return len(self.snapshots)

    def _store(self, i: int, snap: Snapshot) -> None:
        if i >= len(self._com):
            self._com = np.concatenate([self._com, np.zeros_like(self._com)])
            self._peak = np.concatenate([self._peak, np.zeros_like(self._peak)])
        self._com[i] = snap.com
        self._peak[i] = max(float(snap.com[2]), self._peak[i - 1] if i else -np.inf)

    def append(self, snap: Snapshot) -> None:
        self._store(len(self.snapshots), snap)
        self.snapshots.append(snap)

    def truncate(self, n: int) -> None:
        del self.snapshots[n:]

    def com_path(self, end: int, max_points: int) -> np.ndarray:
        """CoM positions of steps [end - max_points, end], (K, 3)."""
        lo = max(0, end + 1 - max_points)
        return self._com[lo : end + 1].copy()

    def peak_height(self, end: int) -> float:
        """Highest CoM over steps [0, end]."""
        return float(self._peak[end]) if 0 <= end < len(self) else float("nan")

    def arrays(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        for f in _SCALAR_FIELDS:
            out[f] = np.array([getattr(s, f) for s in self.snapshots], dtype=np.float64)
        for f in _ARRAY_FIELDS:
            out[f] = np.array([getattr(s, f) for s in self.snapshots])
        if self.snapshots and self.snapshots[0].qpos is not None:
            out["qpos"] = np.array([s.qpos for s in self.snapshots])
        return out

    def summary(self) -> dict:
        last = self.snapshots[-1] if self.snapshots else None
        return {
            "name": self.name,
            "kind": self.kind,
            "steps": len(self),
            "duration_s": float(last.t) if last else 0.0,
            "return": float(last.ret) if last else 0.0,
            "lambda": float(last.lam) if last else None,
            "success": last.success if last else None,
            "max_com_height": float(max(s.com[2] for s in self.snapshots)) if last else None,
        }


class Playback:
    """The cursor over all lanes' tracks: live recording, scrubbing back, replay, and the step speed."""

    def __init__(self, tracks: list[Track]) -> None:
        self.tracks = tracks
        self.index = -1  # the step shown; -1 = nothing recorded yet
        self.playing = False
        self.speed = 1.0  # simulated seconds per wall-clock second

    @property
    def length(self) -> int:
        return min((len(t) for t in self.tracks), default=0)

    @property
    def at_live_edge(self) -> bool:
        """True when the shown step is the newest recorded one, so the next step must be simulated."""
        return self.index >= self.length - 1

    def clear(self) -> None:
        for t in self.tracks:
            t.truncate(0)
        self.index = -1

    def record(self, snaps: list[Snapshot]) -> None:
        for track, snap in zip(self.tracks, snaps, strict=True):
            track.append(snap)
        self.index = self.length - 1

    def seek(self, index: int) -> int:
        self.index = int(np.clip(index, 0, max(self.length - 1, 0))) if self.length else -1
        return self.index

    def current(self) -> list[Snapshot] | None:
        if self.index < 0 or self.length == 0:
            return None
        return [t.snapshots[self.index] for t in self.tracks]

    def save(self, path: Path, meta: dict | None = None) -> tuple[Path, Path]:
        """Write `<path>.npz` (arrays per lane, keys `<lane>/<field>`) and `<path>.json` (summary + meta)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        stem = path.with_suffix("")
        arrays: dict[str, np.ndarray] = {}
        for i, track in enumerate(self.tracks):
            for key, value in track.arrays().items():
                arrays[f"lane{i}/{key}"] = value
        npz = stem.with_suffix(".npz")
        np.savez_compressed(npz, **arrays)
        info = {
            "saved_at": time.time(),
            "lanes": [t.summary() for t in self.tracks],
            "fields": list(_SCALAR_FIELDS + _ARRAY_FIELDS) + ["qpos"],
            **(meta or {}),
        }
        js = stem.with_suffix(".json")
        js.write_text(json.dumps(info, indent=2, default=_json_default))
        return npz, js


def _json_default(obj: object) -> object:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return str(obj)
