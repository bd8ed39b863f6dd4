"""`mhit model`: the JSON contract, the table, bad lambda -> exit 2 with one line, and no torch import."""

import json
import subprocess
import sys

import numpy as np
import pytest


def _mhit(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "jobs.cli", *args], capture_output=True, text=True, timeout=120
    )


@pytest.mark.parametrize("bad", ["0", "-0.5", "1.01", "abc", "nan", "inf"])
def test_bad_lambda_exits_2_with_one_line(bad):
    out = _mhit("model", "--lam", bad)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "--lam" in lines[0] and "Traceback" not in out.stderr
    assert out.stdout == ""


def test_json_contract_and_eq2_values():
    out = _mhit("model", "--lam", "0.3", "--json")
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert set(doc) >= {"lam", "total_mass", "mjcf", "bodies", "composite", "nominal_composite"}
    assert doc["lam"] == 0.3 and doc["mjcf"].endswith("go1.xml")
    assert abs(doc["total_mass"] - 12.743448) < 1e-9
    assert abs(sum(b["mass"] for b in doc["bodies"].values()) - 12.743448) < 1e-9
    assert len(doc["bodies"]) == 13
    assert doc["bodies"]["FR_calf"]["mass"] == pytest.approx(0.3 * 0.195862)
    for b in doc["bodies"].values():
        inertia = np.array(b["inertia"])
        assert inertia.shape == (3, 3) and np.allclose(inertia, inertia.T) and len(b["com"]) == 3
    comp = doc["composite"]
    assert comp["mass"] == pytest.approx(12.743448) and np.array(comp["inertia"]).shape == (3, 3)
    full = json.loads(_mhit("model", "--json").stdout)
    assert full["bodies"]["trunk"]["mass"] == pytest.approx(5.204)


def test_table_and_no_torch():
    out = _mhit("model", "--lam", "0.5")
    assert out.returncode == 0 and "composite" in out.stdout and "FR_calf" in out.stdout
    code = (
        "import sys, io, contextlib; from jobs.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()): rc = main(['model', '--lam', '0.3', '--json'])\n"
        "assert rc == 0; print('torch' in sys.modules)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.stdout.strip() == "False", res.stderr
