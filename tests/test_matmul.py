"""`training.matmul`: oneDNN's fp32 products are used only where they stay fp32."""

from __future__ import annotations

import pytest
import torch

from mhit_core.training.config import ConfigError, TrainConfig, apply_overrides
from mhit_core.training.matmul import FP32_TOLERANCE, probe_error, use_onednn


@pytest.fixture
def restore_matmul():
    before = torch.backends.mkldnn.matmul.fp32_precision
    yield
    torch.backends.mkldnn.matmul.fp32_precision = before


def test_the_probe_tells_bf16_rounded_products_from_fp32_ones():
    """The decision's measurement: products of bf16-rounded inputs (what the switch allows on a CPU with AMX)
    are ~1e3 times further from float64 than fp32 products, on either side of the tolerance."""
    rounded = probe_error(lambda a, b: [(a.bfloat16() @ b.bfloat16()).float()])
    fp32 = probe_error(lambda a, b: [(a.double() @ b.double()).float()])  # exact, then rounded once to fp32
    assert rounded > 100 * FP32_TOLERANCE, rounded
    assert fp32 < FP32_TOLERANCE / 10, fp32


def test_the_switch_keeps_every_product_at_fp32_accuracy(restore_matmul):
    """On or off, whatever this CPU does under the switch, the networks' products stay fp32-accurate, the
    switch's state is what `use_onednn` reports, and off restores PyTorch's default."""
    on = use_onednn(True)
    assert (torch.backends.mkldnn.matmul.fp32_precision == "bf16") is on
    assert probe_error() < FP32_TOLERANCE
    torch.manual_seed(0)
    layer, x = torch.nn.Linear(60, 128), torch.randn(5000, 60, requires_grad=True)
    out = torch.nn.functional.elu(layer(x))
    out.square().sum().backward()
    with torch.no_grad():
        exact = torch.nn.functional.elu(x.detach().double() @ layer.weight.double().t() + layer.bias.double())
    assert float((out.detach().double() - exact).abs().max() / exact.abs().max()) < FP32_TOLERANCE
    print(f"oneDNN fp32 products on this CPU: {on}; probe error {probe_error():.1e}")
    assert use_onednn(False) is False
    assert torch.backends.mkldnn.matmul.fp32_precision == "none"


def test_the_config_switch_is_a_boolean():
    assert TrainConfig().onednn_matmul is True
    assert apply_overrides(TrainConfig(), ["onednn_matmul=false"]).onednn_matmul is False
    with pytest.raises(ConfigError) as err:
        apply_overrides(TrainConfig(), ["onednn_matmul=sometimes"]).validate()
    assert "onednn_matmul" in str(err.value) and "\n" not in str(err.value)


def test_a_run_recorded_before_the_switch_keeps_mkl():
    """`legacy.upgrade_loaded`: a config that ran (`resolved` written) without `resolved.onednn_matmul`
    multiplied with MKL, so its evaluations and its resume do too; a newer record keeps its own setting."""
    old = TrainConfig.from_dict({"motion": "trot", "resolved": {"threads": 2}})
    assert old.onednn_matmul is False
    new = TrainConfig.from_dict({"motion": "trot", "resolved": {"threads": 2, "onednn_matmul": True}})
    assert new.onednn_matmul is True
    assert TrainConfig.from_dict({"motion": "trot"}).onednn_matmul is True  # a job not yet run: the default
