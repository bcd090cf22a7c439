"""``coupling_batch_size``: the coupling pairs over several gradient batches' rows at once."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from agent_test_utils import make_agent, random_episodes

from agents import CotAgent
from agents.common.batches import BatchStream, batch_loader
from agents.data import Demonstrations
from agents.flow.coupling import IndependentCoupling, OTCoupling


def windows_and_agent(**kwargs):
    agent = make_agent(CotAgent, coupling="ot", batch_size=8, **kwargs)
    return agent._setup(Demonstrations.from_dataset(random_episodes())), agent


def squared_lengths(noise: np.ndarray, actions: np.ndarray) -> float:
    return float(((noise - actions) ** 2).sum())


def test_one_build_is_coupled_as_a_whole_and_uses_every_noise_row_once():
    windows, agent = windows_and_agent(coupling_batch_size=32)
    builder = agent._batch_builder(windows)
    assert builder.batches_per_build == 4
    build = builder(np.random.default_rng(0))
    x0, x1 = build["noise"], build["actions"]
    assert x0.shape == x1.shape and len(x1) == 32
    # The same draws, left unpaired: the coupled noise is a permutation of them.
    drawn = replace(builder, coupling=IndependentCoupling())(np.random.default_rng(0))["noise"]
    assert sorted(map(bytes, x0)) == sorted(map(bytes, drawn))
    # Exact OT over all 32 rows is at most as long as OT within each 8-row batch.
    blockwise = sum(
        squared_lengths(OTCoupling().couple(drawn[i : i + 8], x1[i : i + 8]), x1[i : i + 8])
        for i in range(0, 32, 8)
    )
    assert squared_lengths(x0, x1) <= blockwise + 1e-6


def test_stream_splits_each_build_into_consecutive_batches_whatever_the_workers():
    windows, agent = windows_and_agent(coupling_batch_size=24)
    builder = agent._batch_builder(windows)
    whole = builder(np.random.default_rng([5, 1]))  # the build that holds batches 3, 4, 5
    in_process = list(batch_loader(builder, seed=5, start=0, stop=7, num_workers=0))
    assert [len(b["actions"]) for b in in_process] == [8] * 7
    for part, batch in enumerate(in_process[3:6]):
        rows = slice(8 * part, 8 * part + 8)
        np.testing.assert_array_equal(batch["noise"].numpy(), whole["noise"][rows])
    # Two workers each see every build (they keep only their batches) and agree with one.
    for other in (
        list(batch_loader(builder, seed=5, start=0, stop=7, num_workers=2)),
        # A run resumed mid-build (step 4) continues with the uninterrupted run's batches.
        list(batch_loader(builder, seed=5, start=4, stop=7, num_workers=0)),
    ):
        for a, b in zip(in_process[-len(other) :], other, strict=True):
            for key in ("actions", "noise", "t"):
                torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)


def test_larger_coupling_batches_give_shorter_pairs_at_the_same_gradient_batch():
    lengths = {}
    for size in (None, 64):
        windows, agent = windows_and_agent(coupling_batch_size=size)
        batches = list(batch_loader(agent._batch_builder(windows), 3, 0, 32, 0))
        assert all(len(b["actions"]) == 8 for b in batches)
        lengths[size] = np.mean(
            [squared_lengths(b["noise"].numpy(), b["actions"].numpy()) for b in batches]
        )
    assert lengths[64] < 0.95 * lengths[None]


def test_learn_with_a_coupling_batch_trains_and_the_setting_survives_save(tmp_path):
    agent = make_agent(CotAgent, batch_size=8, coupling_batch_size=32)
    agent.learn(random_episodes(), n_steps=6, progress_bar=False)
    loaded = CotAgent.load(agent.save(tmp_path / "agent"), device="cpu")
    assert loaded.config.coupling_batch_size == 32
    assert loaded.num_timesteps == 6


@pytest.mark.parametrize(
    ("size", "message"),
    [(12, r"coupling_batch_size must be a multiple of batch_size 8, got 12"),
     (4, r"coupling_batch_size must be an integer >= 8, got 4"),
     (16.0, r"coupling_batch_size must be an integer >= 8, got 16.0")],
)  # fmt: skip
def test_a_coupling_batch_that_is_not_a_multiple_of_the_batch_is_refused(size, message):
    with pytest.raises(ValueError, match=message):
        CotAgent("MlpPolicy", batch_size=8, coupling_batch_size=size)


def test_a_builder_declaring_no_batches_is_refused():
    class Empty:
        batches_per_build = 0

        def __call__(self, rng):
            return {}

    with pytest.raises(ValueError, match="batches_per_build must be >= 1, got 0"):
        BatchStream(Empty(), seed=0, start=0, stop=1)


def test_each_rank_builds_its_rows_of_every_batch_in_the_build():
    windows, agent = windows_and_agent(coupling_batch_size=32)
    whole = agent._batch_builder(windows)(np.random.default_rng(2))
    shards = [agent._batch_builder(windows, shard=(r, 2))(np.random.default_rng(2)) for r in (0, 1)]
    assert [len(s["actions"]) for s in shards] == [16, 16]
    for part in range(4):  # gradient batch `part` = rank 0's 4 rows, then rank 1's
        rows = [s["actions"][4 * part : 4 * part + 4] for s in shards]
        np.testing.assert_array_equal(
            np.concatenate(rows), whole["actions"][8 * part : 8 * part + 8]
        )
