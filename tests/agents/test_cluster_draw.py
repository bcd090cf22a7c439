"""``rows_per_cluster``: batches drawn as groups of rows of one COT cluster, the samples'
distribution unchanged."""

from __future__ import annotations

import numpy as np
import pytest
from agent_test_utils import make_agent, random_episodes

from agents import CotAgent
from agents.common.batches import batch_loader
from agents.data import Demonstrations
from agents.flow.cluster_draw import ClusterDraw

#: Clusters of 2, 5 and 13 samples: a draw that ignored their sizes would be far off 1 / N.
LABELS = np.repeat([7, 3, 9], [2, 5, 13])


def test_every_row_is_each_sample_with_probability_one_over_n():
    draw = ClusterDraw(LABELS, rows_per_cluster=4)
    rng = np.random.default_rng(0)
    rows = np.concatenate([draw(rng, 16) for _ in range(4000)])
    frequency = np.bincount(rows, minlength=len(LABELS)) / len(rows)
    np.testing.assert_allclose(frequency, 1 / len(LABELS), rtol=0.1)


def test_a_batch_is_groups_of_m_rows_of_one_cluster():
    draw = ClusterDraw(LABELS, rows_per_cluster=4)
    rng = np.random.default_rng(1)
    for _ in range(50):
        groups = LABELS[draw(rng, 16)].reshape(4, 4)
        assert (groups == groups[:, :1]).all()
        # A cluster drawn for several groups gives them distinct rows while it has enough.
        rows = draw(rng, 16).reshape(4, 4)
        for label in (7, 3, 9):
            picked = rows[LABELS[rows[:, 0]] == label].reshape(-1)
            if len(picked) <= (LABELS == label).sum():
                assert len(np.unique(picked)) == len(picked)
    with pytest.raises(ValueError, match="multiple of rows_per_cluster 4, got 10"):
        draw(rng, 10)


def coupled_batches(**settings):
    agent = make_agent(CotAgent, batch_size=16, n_clusters=8, **settings)
    windows = agent._setup(Demonstrations.from_dataset(random_episodes(n_episodes=8)))
    builder = agent._batch_builder(windows, agent._prepare_training(windows))
    return builder, list(batch_loader(builder, seed=0, start=0, stop=40, num_workers=0))


def test_grouped_batches_hold_m_rows_per_cluster_and_give_shorter_cot_pairs():
    builder, grouped = coupled_batches(rows_per_cluster=8)
    conditions = builder.conditions
    lengths = {}
    for m, batches in ((8, grouped), (None, coupled_batches()[1])):
        lengths[m] = np.mean([((b["noise"] - b["actions"]) ** 2).sum().item() for b in batches])
    assert lengths[8] < 0.95 * lengths[None]
    # Each batch's rows come in 2 groups of 8 windows of one cluster.
    flat = builder.windows.batch(np.arange(len(builder.windows)))["actions"].reshape(
        len(builder.windows), -1
    )
    for batch in grouped[:5]:
        actions = batch["actions"].numpy().reshape(16, -1)
        index = [int(np.flatnonzero((flat == a).all(1))[0]) for a in actions]
        groups = conditions[index].reshape(2, 8, -1)
        assert (groups == groups[:, :1]).all()


def test_the_setting_is_checked_and_survives_save(tmp_path):
    with pytest.raises(ValueError, match="rows_per_cluster must divide batch_size 16, got 5"):
        make_agent(CotAgent, batch_size=16, rows_per_cluster=5)
    with pytest.raises(ValueError, match="needs coupling='cot' and n_clusters set"):
        make_agent(CotAgent, coupling="ot", batch_size=16, rows_per_cluster=4)
    agent = make_agent(CotAgent, batch_size=16, rows_per_cluster=4)
    agent.learn(random_episodes(), n_steps=3, progress_bar=False)
    loaded = CotAgent.load(agent.save(tmp_path / "agent"), device="cpu")
    assert loaded.config.rows_per_cluster == 4
