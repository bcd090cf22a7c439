"""Delay-aware evaluation with real agents: d = 0 is the synchronous run, delays are
deterministic and recorded, and the threaded runtime executes what the simulated one does."""

import functools

import numpy as np
import pytest
from realtime_test_utils import TASK, random_pusht_episodes

from agents import CotAgent, DiffusionAgent
from cot_gym.evaluate import evaluate
from cot_gym.tasks import get_task
from cot_gym.wrappers import AsyncExecution, SimulatedRuntime, ThreadedRuntime

SEEDS = [3, 1, 4]


@functools.cache
def saved_agent(kind: str, folder: str) -> str:
    cls = {"cot": CotAgent, "dp": DiffusionAgent}[kind]
    extra = {"n_clusters": 4} if cls is CotAgent else {"nfe": 4}
    agent = cls(
        "MlpPolicy", horizon=8, n_obs_steps=2, n_action_steps=2, batch_size=16, device="cpu",
        policy_kwargs={"hidden_dim": 32, "n_blocks": 1, "time_embed_dim": 8}, seed=0,
        verbose=0, **extra,
    )  # fmt: skip
    agent.learn(random_pusht_episodes(), n_steps=10, progress_bar=False)
    return str(agent.save(f"{folder}/{kind}.zip"))


def fresh(kind: str, tmp_path_factory) -> CotAgent | DiffusionAgent:
    """A loaded copy: each starts from the same noise generator state."""
    path = saved_agent(kind, str(tmp_path_factory.getbasetemp()))
    return (CotAgent if kind == "cot" else DiffusionAgent).load(path, device="cpu")


def run(agent, **kwargs):
    # tv_max_iter=0: the trajectory variance's first call compiles DTW code (minutes).
    return evaluate(
        agent, TASK, seeds=SEEDS, n_envs=2, vectorization="sync", tv_max_iter=0, **kwargs
    )


@pytest.mark.parametrize("kind", ["cot", "dp"])
def test_delay_zero_reproduces_the_synchronous_evaluation(kind, tmp_path_factory):
    synchronous = run(fresh(kind, tmp_path_factory))
    delayed = run(fresh(kind, tmp_path_factory), delay=0)
    assert delayed.episodes == synchronous.episodes  # rewards and coverages, bit for bit
    assert synchronous.realtime is None and delayed.realtime["delays"] == [0] * len(
        delayed.realtime["latencies_ms"]
    )


def test_a_fixed_delay_is_deterministic_and_changes_what_runs(tmp_path_factory):
    first = run(fresh("cot", tmp_path_factory), delay=3)
    again = run(fresh("cot", tmp_path_factory), delay=3)
    synchronous = run(fresh("cot", tmp_path_factory), delay=0)
    assert first.episodes == again.episodes
    assert first.episodes != synchronous.episodes
    assert set(first.realtime["delays"]) == {3} and first.summary()["delay"] == 3


def test_measured_delay_records_each_latency_in_control_steps(tmp_path_factory):
    result = run(fresh("cot", tmp_path_factory), delay="measured")
    record = result.realtime
    assert record["control_hz"] == 10.0 and record["delay"] == "measured"
    assert len(record["latencies_ms"]) == len(record["delays"]) > len(SEEDS)
    expected = [int(np.ceil(ms / 100 - 1e-9)) for ms in record["latencies_ms"]]
    # Latencies are stored rounded to the microsecond: allow a step at a boundary.
    assert np.abs(np.array(record["delays"]) - expected).max() <= 1


def test_bad_delays_fail_before_any_episode(tmp_path_factory):
    agent = fresh("cot", tmp_path_factory)
    for bad in (-2, float("nan"), "later"):
        with pytest.raises(ValueError, match="delay"):
            run(agent, delay=bad)
    with pytest.raises(ValueError, match="delay=7 exceeds horizon - n_obs_steps = 6"):
        run(agent, delay=7)
    with pytest.raises(ValueError, match="give a delay"):
        run(agent, execution=AsyncExecution(join="rtc"))


@pytest.mark.parametrize("join", ["switch", "rtc", "best_of_n", "bid"])
@pytest.mark.parametrize("kind", ["cot", "dp"])
def test_threaded_runtime_executes_the_simulated_actions(kind, join, tmp_path_factory):
    execution, delay = AsyncExecution(join=join, n_candidates=3), 2
    actions = {}
    for name in ("simulated", "threaded"):
        agent, env = fresh(kind, tmp_path_factory), TASK.make_env()
        obs, _ = env.reset(seed=5)
        executed = []
        runtime = SimulatedRuntime(agent, delay, execution)
        state = None
        with ThreadedRuntime(agent, delay, execution) as threaded:
            for t in range(12):
                if name == "threaded":
                    action = threaded.act(obs)
                else:
                    batch, state = runtime.predict(obs[None], state, np.array([t == 0]))
                    action = batch[0]
                executed.append(action)
                obs, *_ = env.step(action)
        actions[name] = np.stack(executed)
    np.testing.assert_array_equal(actions["simulated"], actions["threaded"])


def test_every_task_states_its_control_rate():
    from cot_gym.tasks import list_tasks

    rates = {name: get_task(name).control_hz for name in list_tasks()}
    assert rates["pusht"] == 10.0 and rates["fetch-push"] == 25.0
    assert all(rate is not None and rate > 0 for rate in rates.values()), rates


class RecordingSource:
    """An agent's chunks, in the order they were computed."""

    def __init__(self, agent):
        self.agent, self.chunks = agent, []
        self.horizon, self.n_obs_steps = agent.horizon, agent.n_obs_steps
        self.n_action_steps = agent.n_action_steps
        self.n_action_steps = agent.n_action_steps

    def predict_chunks(self, windows, deterministic=False):
        chunks = self.agent.predict_chunks(windows, deterministic)
        self.chunks.append(chunks[0])
        return chunks


def recording_requests(scheduler, steps: list[int]):
    """``scheduler.request`` that also notes each request's step (in the caller's thread:
    a threaded runtime computes the chunk later, in its own)."""
    request = scheduler.request

    def noted(*args, **kwargs):
        made = request(*args, **kwargs)
        if made is not None:
            steps.append(made.step)
        return made

    return noted


@pytest.mark.parametrize("runtime_kind", ["simulated", "threaded"])
@pytest.mark.parametrize("delay", [1, 3])
def test_each_executed_action_comes_from_the_last_chunk_arrived_delay_steps_after_its_request(
    runtime_kind, delay, tmp_path_factory
):
    source = RecordingSource(fresh("cot", tmp_path_factory))
    execution = AsyncExecution(n_action_steps=4)
    env = TASK.make_env()
    obs, _ = env.reset(seed=5)
    simulated = SimulatedRuntime(source, delay, execution)
    threaded = ThreadedRuntime(source, delay, execution, timeout_s=30)
    threaded.scheduler.request = recording_requests(threaded.scheduler, steps := [])
    state, executed = None, []
    for t in range(20):
        if runtime_kind == "threaded":
            action = threaded.act(obs)
        else:
            batch, state = simulated.predict(obs[None], state, np.array([t == 0]))
            if t == 0:
                state[0].request = recording_requests(state[0], steps)
                steps.append(0)  # the first request was made before the recording began
            action = batch[0]
        executed.append(action)
        obs, *_ = env.step(action)
    threaded.close()
    assert len(source.chunks) == len(steps) >= 4
    # The oracle: the chunk requested at r joins at r + delay (the episode's first at once);
    # step t runs row To - 1 + t - r of the last chunk joined, or holds once its rows run out.
    to = source.n_obs_steps
    requested = list(zip(steps, source.chunks, strict=True))
    for t, action in enumerate(executed):
        joined = [(r, c) for r, c in requested if (r if r == 0 else r + delay) <= t]
        r, chunk = joined[-1]
        start = r if r == 0 else r + delay
        if t < start + execution.n_action_steps:
            np.testing.assert_array_equal(action, chunk[to - 1 + t - r], err_msg=f"step {t}")
        else:
            np.testing.assert_array_equal(action, executed[t - 1], err_msg=f"step {t}")


class Counting:
    """A `ChunkSource` that counts the windows it is asked for."""

    def __init__(self, agent):
        self.agent, self.windows = agent, 0
        self.horizon, self.n_obs_steps = agent.horizon, agent.n_obs_steps
        self.n_action_steps = agent.n_action_steps

    def predict_chunks(self, windows, deterministic=False):
        self.windows += len(windows)
        return self.agent.predict_chunks(windows, deterministic)


def test_bid_draws_from_the_weak_policy_as_many_chunks_as_from_the_policy(tmp_path_factory):
    policy, weak = Counting(fresh("cot", tmp_path_factory)), Counting(fresh("dp", tmp_path_factory))
    execution = AsyncExecution(join="bid", n_candidates=4)
    result = run(policy, delay=2, execution=execution, weak_policy=weak)
    # 4 candidates of each per request (one call serves every env's due request).
    assert weak.windows == policy.windows > 0 and policy.windows % 4 == 0
    assert policy.windows >= 4 * len(result.realtime["latencies_ms"])
    assert result.realtime["execution"]["join"] == "bid"


def test_a_weak_policy_needs_join_bid_and_the_policys_chunk_shape(tmp_path_factory):
    agent, weak = fresh("cot", tmp_path_factory), fresh("dp", tmp_path_factory)
    with pytest.raises(ValueError, match="weak_policy is BID's negatives: it needs join='bid'"):
        SimulatedRuntime(agent, 2, AsyncExecution(join="best_of_n"), weak_policy=weak)
    weak.horizon = 16
    with pytest.raises(
        ValueError, match=r"\(horizon, n_obs_steps\) \(16, 2\), the policy's \(8, 2\)"
    ):
        ThreadedRuntime(agent, 2, AsyncExecution(join="bid"), weak_policy=weak)
    with pytest.raises(ValueError, match="give a delay"):
        run(agent, weak_policy=weak)
