"""PPO's mini-batches gathered with one index (`training.minibatches`) are rsl-rl-lib's, number for number."""

from __future__ import annotations

import copy

import pytest
import torch
from rsl_rl.algorithms import PPO
from rsl_rl.models import MLPModel
from rsl_rl.storage import RolloutStorage
from tensordict import TensorDict

from mhit_core.training.minibatches import PackedPPO, packable, packed_mini_batches

T, N, A = 12, 10, 3  # 120 rows: 4 mini-batches of 30


def _obs(n: int) -> TensorDict:
    return TensorDict(
        {"policy": torch.randn(n, 5), "critic": torch.randn(n, 7), "grid": torch.randn(n, 2, 3)},
        batch_size=[n],
    )


def _models(obs: TensorDict) -> tuple[MLPModel, MLPModel]:
    groups = {"actor": ["policy"], "critic": ["critic"]}  # "grid" (2-D rows) is stored and gathered, not read
    dist = {"class_name": "GaussianDistribution", "init_std": 1.0, "std_type": "scalar"}
    actor = MLPModel(
        obs, groups, "actor", A, hidden_dims=[16, 16], obs_normalization=True, distribution_cfg=dist
    )
    return actor, MLPModel(obs, groups, "critic", 1, hidden_dims=[16, 16], obs_normalization=True)


def _rollout(alg: PPO, seed: int) -> None:
    """A rollout of random observations and rewards through the algorithm's own act / process_env_step."""
    g = torch.Generator().manual_seed(seed)
    for _ in range(T):
        obs = TensorDict(
            {k: torch.randn(N, *v.shape[1:], generator=g) for k, v in _obs(N).items()}, batch_size=[N]
        )
        alg.act(obs)
        rewards = torch.randn(N, generator=g)
        dones = (torch.rand(N, generator=g) < 0.1).float()
        alg.process_env_step(obs, rewards, dones, {})
    alg.compute_returns(obs)


def _build(cls: type[PPO]) -> PPO:
    torch.manual_seed(0)
    obs = _obs(N)
    actor, critic = _models(obs)
    storage = RolloutStorage("rl", N, T, obs, [A])
    return cls(actor, critic, storage, num_learning_epochs=3, num_mini_batches=4, learning_rate=3e-3)


def test_packed_batches_are_rsl_rl_batches() -> None:
    alg = _build(PPO)
    _rollout(alg, seed=1)
    storage = alg.storage
    assert packable(storage)
    torch.manual_seed(7)
    ours = list(packed_mini_batches(storage, 4, 3))
    after_ours = torch.get_rng_state()
    torch.manual_seed(7)
    theirs = list(storage.mini_batch_generator(4, 3))
    assert torch.equal(after_ours, torch.get_rng_state())  # the same draws from the global stream
    assert len(ours) == len(theirs) == 12
    for a, b in zip(ours, theirs, strict=True):
        assert set(a.observations.keys()) == set(b.observations.keys())
        for k in b.observations.keys():  # noqa: SIM118 - TensorDict keys
            assert a.observations[k].shape == b.observations[k].shape
            assert torch.equal(a.observations[k], b.observations[k])
        for name in ("actions", "values", "advantages", "returns", "old_actions_log_prob"):
            assert torch.equal(getattr(a, name), getattr(b, name)), name
        assert len(a.old_distribution_params) == len(b.old_distribution_params) == 2
        for p, q in zip(a.old_distribution_params, b.old_distribution_params, strict=True):
            assert torch.equal(p, q)


def test_packed_ppo_update_is_bit_identical() -> None:
    """Two updates from the same state: PackedPPO's parameters, optimizer state and losses equal PPO's."""
    results = []
    for cls in (PPO, PackedPPO):
        alg = _build(cls)
        losses = []
        for it in range(2):
            _rollout(alg, seed=10 + it)
            torch.manual_seed(100 + it)
            losses.append(alg.update())
        assert "mini_batch_generator" not in alg.storage.__dict__  # the class's generator is back after it
        results.append((alg, losses))
    (ppo, l_ppo), (packed, l_packed) = results
    assert l_ppo == l_packed
    for p, q in zip(ppo.actor.state_dict().values(), packed.actor.state_dict().values(), strict=True):
        assert torch.equal(p, q)
    for p, q in zip(ppo.critic.state_dict().values(), packed.critic.state_dict().values(), strict=True):
        assert torch.equal(p, q)
    assert ppo.learning_rate == packed.learning_rate  # the adaptive schedule saw the same KL


def test_non_float_storage_keeps_rsl_rl_generator() -> None:
    alg = _build(PackedPPO)
    _rollout(alg, seed=3)
    storage = copy.copy(alg.storage)
    storage.observations = storage.observations.clone()
    storage.observations["flags"] = torch.zeros(T, N, 1, dtype=torch.int64)
    assert not packable(storage)


@pytest.mark.parametrize("epochs", [1, 2])
def test_packed_batches_cover_every_row_once_per_epoch(epochs: int) -> None:
    alg = _build(PPO)
    _rollout(alg, seed=5)
    rows = alg.storage.returns.flatten(0, 1).squeeze(1)
    seen = torch.cat([b.returns.squeeze(1) for b in packed_mini_batches(alg.storage, 4, epochs)])
    assert seen.numel() == epochs * rows.numel()
    assert torch.equal(seen.sort().values, rows.repeat(epochs).sort().values)
