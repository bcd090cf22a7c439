"""Training on two gloo ranks: the shards of a batch B average to one process's batch B."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from agent_test_utils import expert_episodes, make_agent

from agents import CotAgent, DiffusionAgent
from agents.common.base_agent import BaseAgent
from agents.common.distributed import shard_rows

STEPS, COT_STEPS, BATCH = 4, 40, 16
DEMOS = expert_episodes(10)
SETTINGS = {
    "cfm": (CotAgent, {"coupling": "independent"}),
    "dp": (DiffusionAgent, {}),
    "cot": (CotAgent, {"coupling": "cot", "n_clusters": 4}),
}


def new_agent(method: str, **kwargs) -> BaseAgent:
    agent_cls, settings = SETTINGS[method]
    return make_agent(agent_cls, seed=5, batch_size=BATCH, lr_warmup_steps=1, learning_rate=3e-3,
                      **settings, **kwargs)  # fmt: skip


def flat_weights(agent: BaseAgent) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in agent.policy.parameters()])


class LossLog:
    """The part of SB3's Logger that `learn` uses, keeping the logged losses."""

    def __init__(self) -> None:
        self.losses: list[float] = []

    def record(self, key: str, value: float) -> None:
        if key == "train/loss":
            self.losses.append(value)

    def dump(self, step: int) -> None:
        pass


def train(method: str, steps: int) -> dict:
    """Train ``steps`` one `learn` call at a time (one run), keeping the weights after each."""
    agent, log, calls = new_agent(method, lr_schedule_steps=steps), LossLog(), []
    agent.set_logger(log)
    trace = []
    for k in range(steps):
        agent.learn(DEMOS, 1, callback=lambda *_: calls.append(1) or True,
                    progress_bar=False, reset_num_timesteps=k == 0)  # fmt: skip
        trace.append(flat_weights(agent))
    return {"trace": trace, "losses": log.losses, "callback_calls": len(calls)}


def _rank(rank: int, world: int, store: str, out: str) -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=world)
    try:
        results = {m: train(m, COT_STEPS if m == "cot" else STEPS) for m in SETTINGS}
        torch.save(results, Path(out) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


@pytest.fixture(scope="module")
def ranks(tmp_path_factory) -> list[dict]:
    """Each method trained on 2 gloo ranks (one spawn for all: each costs an import)."""
    out = tmp_path_factory.mktemp("ddp")
    os.environ.pop("WORLD_SIZE", None)
    mp.spawn(_rank, args=(2, str(out / "store"), str(out)), nprocs=2)
    return [torch.load(out / f"rank{r}.pt") for r in range(2)]


@pytest.mark.parametrize("method", ["cfm", "dp"])
def test_two_ranks_of_half_batches_train_the_single_process_weights(method, ranks):
    single = train(method, STEPS)
    for rank in ranks:
        pairs = zip(rank[method]["trace"], single["trace"], strict=True)
        for step, (got, want) in enumerate(pairs):
            torch.testing.assert_close(got, want, rtol=0, atol=1e-6, msg=f"step {step}")


def test_callbacks_and_logs_run_on_rank_zero_only(ranks):
    assert ranks[0]["cfm"]["callback_calls"] == STEPS and ranks[1]["cfm"]["callback_calls"] == 0
    assert len(ranks[0]["cfm"]["losses"]) == STEPS and ranks[1]["cfm"]["losses"] == []


def test_cot_ranks_stay_identical_and_the_loss_falls_as_in_one_process(ranks):
    for mine, theirs in zip(ranks[0]["cot"]["trace"], ranks[1]["cot"]["trace"], strict=True):
        torch.testing.assert_close(mine, theirs, rtol=0, atol=0)
    single = train("cot", COT_STEPS)["losses"]
    shared = ranks[0]["cot"]["losses"]  # the mean over both ranks' shards
    first, last, alone = np.mean(shared[:5]), np.mean(shared[-10:]), np.mean(single[-10:])
    assert last < 0.7 * first, (first, last)
    assert abs(last - alone) < 0.25 * alone, (last, alone)


def test_a_batch_that_does_not_split_over_the_ranks_is_refused():
    assert shard_rows(16, (1, 2)) == slice(8, 16)
    with pytest.raises(ValueError, match="multiple of the world size"):
        shard_rows(15, (0, 2))
