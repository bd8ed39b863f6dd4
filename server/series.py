"""Learning curves from memory: each run's metrics at full resolution, kept in step with the database.

`GET /api/runs/{id}/metrics` used to read the run's whole history on every new batch (the batch invalidates
the answer): O(history) per poll after a write, ~40-90 ms for 2000 iterations x 30 keys on the development
machine, and a live run writes every few seconds. The API process is the only writer of the metrics table
(workers post over HTTP), so the ingest path knows what each batch touched: it bumps the run's version with
the lowest iteration it wrote (`ResponseCache.bump(run_id, from_iteration)`, after the commit). A read then
replaces its in-memory copy from that iteration on with the database's rows (usually one or two
iterations), and downsamples from memory. Upserts only replace or add rows, so the copy equals the table;
anything else that changes a run's metrics must `bump(run_id)` without an iteration (a full reload).

Values are `array('d')` per key aligned with the sorted iterations (8 bytes a point); NaN stands for a
missing row or a stored NULL (a non-finite value), both `null` in the JSON answer.
"""

from __future__ import annotations

import bisect
import threading
from array import array
from collections import OrderedDict
from dataclasses import dataclass, field
from operator import itemgetter

import pydantic_core
from sqlalchemy import select

from server.cache import FULL, ResponseCache
from server.db import Database
from server.models import Metric, Run
from server.summary import downsample_indices

NAN = float("nan")


class RunNotFound(LookupError):
    pass


@dataclass
class RunSeries:
    """One run's metrics as of `version` of its counter."""

    version: int = -1
    iterations: list[int] = field(default_factory=list)
    values: dict[str, array] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def replace_from(self, start: int, rows: list[tuple[int, str, float | None]]) -> None:
        """Drop every iteration >= start and add `rows` (sorted by iteration, all >= start)."""
        if start == FULL:
            self.values.clear()
        cut = bisect.bisect_left(self.iterations, start) if start != FULL else 0
        del self.iterations[cut:]
        for arr in self.values.values():
            del arr[cut:]
        new = list(dict.fromkeys(r[0] for r in rows))  # the rows come sorted by iteration
        pos = {it: cut + i for i, it in enumerate(new)}
        self.iterations.extend(new)
        total = len(self.iterations)
        gap = array("d", [NAN]) * len(new)
        values = self.values
        for arr in values.values():
            arr.extend(gap)
        for it, key, value in rows:
            arr = values.get(key)
            if arr is None:
                arr = values[key] = array("d", [NAN]) * total
            arr[pos[it]] = NAN if value is None else value

    def answer(self, wanted: tuple[str, ...] | None, max_points: int) -> bytes:
        """The MetricsOut JSON: `max_points` evenly spaced iterations (first and last kept)."""
        n = len(self.iterations)
        idx = downsample_indices(n, max_points)
        keys = sorted(self.values)
        chosen = [k for k in (wanted or keys) if k in self.values]
        if not idx:
            picked: list[int] = []
            series: dict[str, list] = {k: [] for k in chosen}
        elif len(idx) == n:
            picked = list(self.iterations)
            series = {k: self.values[k].tolist() for k in chosen}
        else:
            get = itemgetter(*idx)
            picked = list(get(self.iterations)) if len(idx) > 1 else [self.iterations[idx[0]]]
            series = {
                k: (list(get(self.values[k])) if len(idx) > 1 else [self.values[k][idx[0]]]) for k in chosen
            }
        out = {"iterations": picked, "series": series, "keys": keys, "total_iterations": n}
        return pydantic_core.to_json(out, inf_nan_mode="null")


class SeriesStore:
    """The in-memory copies of the runs read lately (LRU of `max_runs`), synced on read."""

    def __init__(self, db: Database, cache: ResponseCache, max_runs: int = 32) -> None:
        self.db = db
        self.cache = cache
        self.max_runs = max_runs
        self._runs: OrderedDict[int, RunSeries] = OrderedDict()
        self._lock = threading.Lock()

    def _entry(self, run_id: int) -> RunSeries:
        with self._lock:
            entry = self._runs.get(run_id)
            if entry is None:
                entry = self._runs[run_id] = RunSeries()
                while len(self._runs) > self.max_runs:
                    self._runs.popitem(last=False)
            self._runs.move_to_end(run_id)
            return entry

    def answer(self, run_id: int, wanted: tuple[str, ...] | None, max_points: int) -> bytes:
        """The downsampled JSON of the run's current metrics; RunNotFound for an unknown run."""
        entry = self._entry(run_id)
        with entry.lock:
            self._sync(run_id, entry)
            return entry.answer(wanted, max_points)

    def _sync(self, run_id: int, entry: RunSeries) -> None:
        current, start = self.cache.changed_since(run_id, entry.version)
        if entry.version < 0:
            start = FULL
        if start is None:
            return
        with self.db.read() as s:
            if entry.version < 0 and s.get(Run, run_id) is None:
                with self._lock:
                    self._runs.pop(run_id, None)
                raise RunNotFound(run_id)
            q = select(Metric.iteration, Metric.key, Metric.value).where(Metric.run_id == run_id)
            if start != FULL:
                q = q.where(Metric.iteration >= start)
            rows = s.connection().execute(q.order_by(Metric.iteration)).all()  # Core: no ORM loading
        entry.replace_from(start, rows)
        entry.version = current
