"""Training configuration, run directory and checkpoints (issue 3 item 5, issue 4 item 9)."""

import json
import subprocess
import sys

import pytest

from mhit_core.training.config import ConfigError, TrainConfig, apply_overrides, override_keys


def test_config_json_round_trip():
    cfg = apply_overrides(
        TrainConfig(),
        ["motion=trot", "ppo.learning_rate=3e-4", "policy.actor_hidden_dims=[64,32]", "env.grf_scale=40"],
    )
    back = TrainConfig.from_json(cfg.to_json())
    assert back == cfg
    assert back.ppo.learning_rate == 3e-4 and back.policy.actor_hidden_dims == [64, 32]
    assert back.env == {"grf_scale": 40}


def test_paper_defaults():
    cfg = TrainConfig()
    assert cfg.num_envs == 100 and cfg.rollout_s == 4.0 and cfg.ppo.num_learning_epochs == 8


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ("ppo.lrate=1", "ppo.lrate"),
        ("nope=1", "nope"),
        ("policy.actor_hidden_dims.x=1", "policy.actor_hidden_dims"),
        ("iterations=0", "iterations"),
        ("num_envs=-1", "num_envs"),
        ("ppo.gamma=1.5", "ppo.gamma"),
        ("ppo.num_learning_epochs=2.5", "ppo.num_learning_epochs"),
        ("motion=moonwalk", "motion"),
        ("method=magic", "method"),
        ("policy.activation=swish2", "policy.activation"),
        ("ppo=3", "ppo"),
        ("noequals", "noequals"),
    ],
)
def test_bad_overrides_name_the_field(override, field):
    with pytest.raises(ConfigError) as err:
        apply_overrides(TrainConfig(), [override])
    msg = str(err.value)
    assert field in msg and "\n" not in msg


def test_unknown_key_in_json_rejected():
    data = TrainConfig().to_dict()
    data["ppo"]["learnin_rate"] = 1.0
    with pytest.raises(ConfigError, match="ppo.learnin_rate"):
        TrainConfig.from_dict(data)


def test_override_keys_cover_sections():
    keys = override_keys()
    assert "ppo.learning_rate" in keys and "schedule.segments" in keys and "env.*" in keys


def test_config_importable_without_torch():
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "from mhit_core.training.config import TrainConfig, apply_overrides\n"
        "print(apply_overrides(TrainConfig(), ['seed=3']).seed)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "3"


def test_metrics_truncated_to_checkpoint(tmp_path):
    from mhit_core.training.checkpoints import RunDir

    rd = RunDir(tmp_path)
    rd.create()
    for i in range(7):
        rd.append_metrics(i, {"return": float(i)})
    with rd.metrics.open("a") as f:
        f.write('{"iteration": 7, "ti')  # a torn line of a killed run
    assert rd.truncate_metrics(5) == 5
    rows = [json.loads(line) for line in rd.metrics.read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [0, 1, 2, 3, 4]


ZOO = sorted(p.parent.name for p in __import__("pathlib").Path(__file__).parents[1].glob("zoo/*/policy.pt"))


@pytest.mark.parametrize("entry", ZOO or [pytest.param(None, marks=pytest.mark.skip(reason="zoo is empty"))])
def test_zoo_entry_reproduces_its_recorded_success_rate(entry):
    """`mhit eval` on a zoo policy gives the success rate recorded beside it (deterministic evaluation)."""
    from pathlib import Path

    from mhit_core.evaluation.evaluate import evaluate_checkpoint

    root = Path(__file__).parents[1] / "zoo" / entry
    recorded = json.loads((root / "eval.json").read_text())
    res = evaluate_checkpoint(
        str(root / "policy.pt"), episodes=recorded["episodes"], seed=recorded["seed"], threads=1
    )
    assert res["success_rate"] == pytest.approx(recorded["success_rate"], abs=0.011)
    assert recorded["success_rate"] >= 0.9
