"""The lambda schedule of paper Sec. IV-A (issue 4 item 1) and `mhit schedule`."""

import json
import math
import subprocess
import sys

import pytest

from mhit_core.training.config import ConfigError, ScheduleConfig, TrainConfig, apply_overrides
from mhit_core.training.schedule import LambdaSchedule, plan

SCHED = LambdaSchedule(ScheduleConfig())
LAMS = [SCHED.lam(i) for i in range(1200)]


def test_starts_at_001_and_reaches_one_at_iteration_900():
    assert LAMS[0] == 0.01
    assert LAMS[899] < 1.0
    assert LAMS[900] == 1.0
    assert all(lam == 1.0 for lam in LAMS[900:])


def test_never_decreases():
    assert all(b >= a for a, b in zip(LAMS, LAMS[1:], strict=False))


def test_uses_the_stated_increments():
    values = sorted(set(LAMS))
    assert len(values) - 1 == 179  # 59 + 40 + 80 (paper-notes item 1)
    for a, b in zip(values, values[1:], strict=False):
        expected = 0.01 if a < 0.6 - 1e-9 else 0.005 if a < 0.8 - 1e-9 else 0.0025
        assert math.isclose(b - a, expected, abs_tol=1e-9), (a, b)
    assert 0.6 in values and 0.8 in values


def test_each_value_held_about_five_iterations():
    holds = [LAMS[:900].count(v) for v in sorted(set(LAMS[:900]))]
    assert min(holds) >= 5 and max(holds) <= 6


def test_resumed_sequence_equals_uninterrupted():
    # A resumed run rebuilds its schedule from the config stored in the run directory / checkpoint.
    cfg = TrainConfig.from_json(TrainConfig().to_json())
    resumed = LambdaSchedule(cfg.schedule)
    stop = 437
    assert LAMS[:stop] + [resumed.lam(i) for i in range(stop, 1200)] == LAMS


def test_configurable():
    cfg = apply_overrides(
        TrainConfig(), ["schedule.continuation_iterations=100", "schedule.segments=[[1.0,0.1]]"]
    )
    s = LambdaSchedule(cfg.schedule)
    assert s.values == (0.01, 0.11, 0.21, 0.31, 0.41, 0.51, 0.61, 0.71, 0.81, 0.91, 1.0)
    assert s.lam(99) < 1.0 and s.lam(100) == 1.0
    with pytest.raises(ConfigError, match="segments"):
        apply_overrides(TrainConfig(), ["schedule.segments=[[0.5,0.1],[0.4,0.1]]"])


def test_plan_per_method():
    rows = plan(ScheduleConfig(), 5, "dt")
    assert [r["lam"] for r in rows] == [1.0] * 5
    assert [r["lam"] for r in plan(ScheduleConfig(), 3, "srb")] == [None] * 3


def _mhit(*args):
    code = "import sys; from jobs.cli import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120)


def test_cli_json_plan():
    out = _mhit("schedule", "--json")
    assert out.returncode == 0, out.stderr
    rows = json.loads(out.stdout)
    assert [r["iteration"] for r in rows] == list(range(901))
    assert rows[0]["lam"] == 0.01 and rows[900]["lam"] == 1.0
    assert [r["lam"] for r in rows] == LAMS[:901]
    dts = [r["dt"] for r in rows]
    if (
        dts[0] is not None
    ):  # the dt(lambda) rule of mhit_core.timestep: finer at small lambda, never smaller later
        assert all(b >= a for a, b in zip(dts, dts[1:], strict=False))
        assert dts[0] < dts[-1]


def test_cli_bad_override_is_one_line_exit_2():
    out = _mhit("schedule", "--set", "schedule.nope=3")
    assert out.returncode == 2
    assert len(out.stderr.strip().splitlines()) == 1 and "schedule.nope" in out.stderr
