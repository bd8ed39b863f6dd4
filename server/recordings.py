"""Recordings the 3D viewer saved into a run's folder, registered as the run's artifacts (issue 6, item 7).

The viewer (the service's child process or a local `mhit view`) writes "Save rollout" (`.npz` + `.json`) and
"Save video" (`.gif`) under `<run_dir>/recordings/`. The API learns of them by looking there when a run is
read, not through a message from the viewer: a recording made while the API was down, by a viewer that has
since been killed, or by `mhit view` on the same folder is still found, and nothing can be lost in a pipe.
Only plain files directly under `recordings/` whose resolved path stays inside the run's folder count (a
symlink pointing elsewhere is skipped); a row whose file is gone is dropped.
"""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.models import Artifact, Run
from server.queue import register_artifact

RECORDINGS = "recordings"
RECORDING_KINDS = {".npz": "rollout", ".json": "rollout", ".gif": "video", ".mp4": "video"}
MAX_RECORDINGS = 500  # per run; the newest are kept in the listing


def recording_kind(name: str) -> str | None:
    return RECORDING_KINDS.get(Path(name).suffix.lower())


def found_recordings(run_dir: Path) -> dict[str, tuple[Path, int]]:
    """`recordings/<file>` -> (path, size) for every recording file on disk inside the run's folder."""
    root = run_dir.resolve()
    folder = root / RECORDINGS
    if folder.is_symlink() or not folder.is_dir():
        return {}
    out: dict[str, tuple[Path, int]] = {}
    try:
        entries = sorted(folder.iterdir(), key=lambda p: p.name)
    except OSError:
        return {}
    for p in entries:
        if p.is_symlink() or recording_kind(p.name) is None or "\\" in p.name:
            continue
        try:
            real = p.resolve()
            if real.parent != folder or not real.is_file():
                continue
            out[f"{RECORDINGS}/{p.name}"] = (real, real.stat().st_size)
        except OSError:
            continue
    if len(out) > MAX_RECORDINGS:
        out = dict(list(out.items())[-MAX_RECORDINGS:])
    return out


def _registered(s: Session, run_id: int) -> dict[str, int]:
    q = select(Artifact.name, Artifact.size).where(
        Artifact.run_id == run_id, Artifact.name.like(f"{RECORDINGS}/%")
    )
    return {name: size for name, size in s.execute(q)}


def sync_recordings(db, run_id: int, run_dir: Path) -> bool:
    """Bring the run's `recordings/*` artifact rows in line with the folder; True if anything changed.

    Reads first and writes only on a difference, so listing a run stays a read in the common case."""
    on_disk = found_recordings(run_dir)
    with db.read() as s:
        known = _registered(s, run_id)
    if known == {name: size for name, (_, size) in on_disk.items()}:
        return False
    with db.write() as s:
        run = s.get(Run, run_id)
        if run is None:
            return False
        for name, (path, _) in on_disk.items():
            try:
                art = register_artifact(s, run, name, path)
            except OSError:  # vanished between the scan and now
                continue
            art.kind = recording_kind(name) or art.kind
        for name in set(_registered(s, run_id)) - set(on_disk):
            art = s.scalar(select(Artifact).where(Artifact.run_id == run_id, Artifact.name == name))
            if art is not None:
                s.delete(art)
    return True
