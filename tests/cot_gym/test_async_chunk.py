"""The asynchronous chunk timeline: which action runs at which step, for each joining."""

import numpy as np
import pytest

from cot_gym.wrappers import AsyncExecution, ChunkScheduler, SimulatedRuntime, ThreadedRuntime
from cot_gym.wrappers.async_chunk import soft_mask
from cot_gym.wrappers.runtimes import check_delay, compute_chunks, steps_for

H, TO, E = 8, 2, 3


def stamped_chunk(request_step: int) -> np.ndarray:
    """Row j of the chunk requested at step r is the action for step r + j - (TO - 1):
    stamp it as ``100 * r + step`` so a test can read which chunk ran at which step."""
    steps = request_step + np.arange(H) - (TO - 1)
    return (100.0 * request_step + steps)[:, None]


def run_timeline(delay: int, n_steps: int, **execution) -> list[float]:
    scheduler = ChunkScheduler(H, TO, E, AsyncExecution(**execution))
    actions = []
    for t in range(n_steps):
        scheduler.observe(np.array([t], dtype=np.float32))
        request = scheduler.request(delay)
        if request is not None:
            scheduler.deliver(stamped_chunk(request.step), delay)
        actions.append(float(scheduler.act()[0]))
    return actions


def test_delay_zero_switch_is_the_synchronous_loop():
    # Requests at 0, 3, 6: each chunk's rows from its own step on, E at a time.
    assert run_timeline(0, 9) == [0, 1, 2, 303, 304, 305, 606, 607, 608]


def test_a_delayed_chunk_joins_delay_steps_after_its_request():
    # d = 2, threshold = d: the request at step 1 (2 actions left) arrives at step 3; its
    # rows for steps 1-2 are in the past, step 3's is the first one executed.
    assert run_timeline(2, 8) == [0, 1, 2, 103, 104, 105, 406, 407]


def test_the_last_action_is_held_when_the_chunk_runs_out():
    # threshold 0: the request waits for the plan to run out, then 2 steps are held.
    assert run_timeline(2, 9, threshold=0) == [0, 1, 2, 2, 2, 305, 306, 307, 307]
    with pytest.raises(RuntimeError, match="fallback=None"):
        run_timeline(2, 9, threshold=0, fallback=None)


def test_a_chunk_arriving_after_its_last_row_is_dropped():
    # delay 7 > H - TO = 6: every row of the chunk is in the past on arrival.
    actions = run_timeline(7, 12)
    assert actions[:3] == [0, 1, 2] and set(actions[3:]) == {2.0}


def test_ensemble_averages_every_arrived_chunk_covering_the_step():
    actions = run_timeline(0, 6, join="ensemble", ensemble_k=0.0)
    # Steps 3-5: chunk 0 (values 3, 4, 5; it covers up to step 6) and chunk 3 (303..305).
    assert actions[:3] == [0, 1, 2]
    assert actions[3:] == pytest.approx([(3 + 303) / 2, (4 + 304) / 2, (5 + 305) / 2])


def test_rtc_target_freezes_executed_and_in_flight_actions():
    scheduler = ChunkScheduler(H, TO, E, AsyncExecution(join="rtc", threshold=1))
    delay = 2
    scheduler.observe(np.zeros(1))
    first = scheduler.request(delay)
    assert first.target is None  # the first chunk is sampled freely
    scheduler.deliver(stamped_chunk(first.step), delay)
    for _ in range(2):
        scheduler.act()
        scheduler.observe(np.zeros(1))
    request = scheduler.request(delay)  # step 2: one action left <= threshold
    assert request is not None and request.step == 2
    # Row j is step 1 + j: step 1 executed, steps 2-3 run meanwhile (step 3 held), then
    # chunk 0's rows up to its last step 6, weights decaying to 0 after.
    np.testing.assert_allclose(request.target[:, 0], [1, 2, 2, 4, 5, 6, 0, 0])
    np.testing.assert_allclose(request.weights, soft_mask(H, TO - 1 + delay, 6))
    assert request.weights[:3].tolist() == [1, 1, 1] and request.weights[6:].tolist() == [0, 0]
    assert 0 < request.weights[5] < request.weights[4] < request.weights[3] < 1


def test_soft_mask_decays_from_one_to_zero():
    w = soft_mask(10, 3, 8)
    assert w[:3].tolist() == [1, 1, 1] and w[8:].tolist() == [0, 0]
    assert np.all(np.diff(w[3:8]) < 0) and w[7] > 0


class StampedSource:
    """A chunk policy whose chunks depend on a counter: calls are told apart."""

    horizon, n_obs_steps, n_action_steps = H, TO, E

    def __init__(self):
        self.calls = 0

    def predict_chunks(self, windows, deterministic=False):
        windows = np.asarray(windows)
        out = []
        for w in windows:
            self.calls += 1
            out.append(w[-1, 0] + 0.01 * self.calls + np.arange(H)[:, None])
        return np.stack(out)

    def predict_inpainted(self, windows, target, weights, deterministic=False, max_guidance=5):
        return np.where(np.asarray(weights)[..., None] > 0, target, self.predict_chunks(windows))


def test_best_of_n_keeps_the_candidate_closest_to_the_target():
    source = StampedSource()
    scheduler = ChunkScheduler(H, TO, E, AsyncExecution(join="best_of_n", n_candidates=4))
    scheduler.observe(np.zeros(1))
    request = scheduler.request(0)
    request.target = np.arange(H)[:, None] + 0.021
    request.weights = np.ones(H)
    chosen = compute_chunks(source, [request], scheduler.execution, False)
    assert source.calls == 4  # one batch of four candidates: offsets 0.01, 0.02, 0.03, 0.04
    np.testing.assert_allclose(chosen[0], np.arange(H)[:, None] + 0.02)


@pytest.mark.parametrize("join", ["switch", "rtc", "best_of_n", "ensemble"])
@pytest.mark.parametrize("delay", [0, 2])
def test_threaded_and_simulated_runtimes_execute_the_same_actions(join, delay):
    execution = AsyncExecution(join=join, n_candidates=3)
    simulated, threaded = StampedSource(), StampedSource()
    sim = SimulatedRuntime(simulated, delay, execution)
    state, sim_actions, thread_actions = None, [], []
    with ThreadedRuntime(threaded, delay, execution) as runtime:
        for t in range(20):
            obs = np.array([[float(t)]])
            action, state = sim.predict(obs, state, episode_start=np.array([t == 0]))
            sim_actions.append(action[0])
            thread_actions.append(runtime.act(obs[0]))
    np.testing.assert_array_equal(np.stack(sim_actions), np.stack(thread_actions))
    assert simulated.calls == threaded.calls > 3


@pytest.mark.parametrize("bad", [-1, float("nan"), "fast", True, 1.5, None])
def test_bad_delays_are_errors_naming_delay(bad):
    with pytest.raises(ValueError, match="delay"):
        check_delay(bad)


def test_a_delay_that_leaves_no_usable_row_is_refused():
    assert check_delay(6, H, TO) == 6  # the arrival step's row is the chunk's last
    for runtime in (SimulatedRuntime, ThreadedRuntime):
        with pytest.raises(ValueError, match="delay=7 exceeds horizon - n_obs_steps = 6"):
            runtime(StampedSource(), 7)
    assert check_delay(7, H, TO, allow_unusable=True) == 7
    with pytest.raises(ValueError, match="control_hz"):
        SimulatedRuntime(StampedSource(), "measured")
    with pytest.raises(ValueError, match="control_hz"):
        ThreadedRuntime(StampedSource(), "measured")


@pytest.mark.parametrize(
    "kwargs", [{"join": "merge"}, {"threshold": -1}, {"n_candidates": 0}, {"fallback": "zero"}]
)
def test_bad_execution_settings_are_errors(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        AsyncExecution(**kwargs)


def test_a_policy_without_chunks_is_refused():
    with pytest.raises(TypeError, match="predict_chunks"):
        SimulatedRuntime(object(), 1)


def test_latency_to_steps_counts_started_control_periods():
    assert steps_for(0.0, 10) == 0
    assert steps_for(0.03, 10) == 1
    assert steps_for(0.3, 10) == 3  # not 4 from 0.3 * 10 = 3.0000000000000004
    assert steps_for(0.31, 10) == 4


def test_a_chunk_that_would_arrive_dead_is_not_computed():
    source = StampedSource()
    runtime, state = SimulatedRuntime(source, H - TO + 1, allow_unusable_delay=True), None
    for t in range(12):
        action, state = runtime.predict(np.array([[float(t)]]), state, np.array([t == 0]))
    assert source.calls == 1  # the first chunk only; the held action runs on
    assert action[0, 0] == pytest.approx(0.01 + (TO - 1) + (E - 1))  # row of the last step run
