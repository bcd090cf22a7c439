"""What `ThreadedRuntime` does when the policy raises, hangs or is slow, and what the clock
and the cautious delay estimate do: every wait is bounded and the runtime stays usable."""

import threading
import time

import numpy as np
import pytest

from cot_gym.wrappers import (
    AsyncExecution,
    ChunkScheduler,
    ControlClock,
    PolicyCallError,
    PolicyTimeoutError,
    ThreadedRuntime,
)

H, TO, E = 8, 2, 3
TIMEOUT = 0.1
#: A bound no healthy wait comes near, for the waits that must end (not a speed target).
BOUNDED = 5.0


class FaultySource:
    """A chunk policy whose n-th call (from 1) raises, hangs or sleeps, as told.

    A hanging call waits on ``release`` (set at teardown), so no thread outlives a test.
    """

    horizon, n_obs_steps, n_action_steps = H, TO, E

    def __init__(self, fail=(), hang=(), hang_from=None, sleep_s=0.0):
        self.fail, self.hang, self.hang_from = set(fail), set(hang), hang_from
        self.sleep_s = sleep_s
        self.calls = 0
        self.release = threading.Event()

    def predict_chunks(self, windows, deterministic=False):
        self.calls += 1
        n = self.calls
        if n in self.fail:
            raise OSError(f"camera glitch in call {n}")
        if n in self.hang or (self.hang_from is not None and n >= self.hang_from):
            self.release.wait(BOUNDED)
        time.sleep(self.sleep_s)
        windows = np.asarray(windows)
        return np.stack([w[-1, 0] + 0.01 * n + np.arange(H)[:, None] for w in windows])

    def predict_inpainted(self, windows, target, weights, deterministic=False, max_guidance=5):
        return self.predict_chunks(windows)


@pytest.fixture
def source_factory():
    made = []

    def make(**kwargs):
        made.append(FaultySource(**kwargs))
        return made[-1]

    yield make
    for source in made:
        source.release.set()


def run(runtime, n_steps, start=0, tick_s=0.0):
    """``n_steps`` ticks of ``tick_s`` each; the actions, each raised error in its place."""
    out = []
    for t in range(start, start + n_steps):
        try:
            out.append(float(runtime.act(np.array([float(t)]))[0]))
        except (PolicyCallError, PolicyTimeoutError) as error:
            out.append(error)
        time.sleep(tick_s)
    return out


def errors(actions):
    return [a for a in actions if isinstance(a, Exception)]


@pytest.mark.parametrize("delay", [0, 2, "measured"])
def test_an_error_surfaces_once_and_the_episode_goes_on(source_factory, delay):
    source = source_factory(fail={2})
    runtime = ThreadedRuntime(source, delay, control_hz=200, timeout_s=BOUNDED)
    actions = run(runtime, 30, tick_s=0.005)
    raised = errors(actions)
    assert len(raised) == 1 and isinstance(raised[0], PolicyCallError)
    assert isinstance(raised[0].__cause__, OSError) and "camera glitch" in str(raised[0])
    assert runtime.stats.errors == 1 and source.calls > 3  # later calls kept coming
    runtime.reset()
    assert errors(run(runtime, 10, tick_s=0.005)) == []
    runtime.close()


def test_a_failed_first_chunk_raises_once_then_the_next_act_starts_the_episode(
    source_factory,
):
    runtime = ThreadedRuntime(source_factory(fail={1}), 2, timeout_s=BOUNDED)
    with pytest.raises(PolicyCallError, match="step 0"):
        runtime.act(np.array([0.0]))
    # The same tick again: its observation replaces the first one, and the chunk comes (row
    # To - 1 = 1 of the second call's chunk: 0 + 0.02 + 1).
    assert runtime.act(np.array([0.0]))[0] == pytest.approx(1.02)
    runtime.close()


def test_a_hung_call_is_given_up_and_the_robot_holds_until_a_chunk_comes(source_factory):
    source = source_factory(hang={2})
    runtime = ThreadedRuntime(source, 2, timeout_s=TIMEOUT)
    begin = time.perf_counter()
    actions = run(runtime, 20)
    assert time.perf_counter() - begin < BOUNDED  # never waited for the hung call
    assert errors(actions) == []
    stats = runtime.stats
    assert stats.timeouts == 1 and stats.held_steps >= 1 and stats.chunks >= 3
    assert actions[-1] != actions[2]  # chunks after the hang run again
    runtime.close()


@pytest.mark.parametrize("delay", [2, "measured"])
def test_a_policy_that_stops_answering_raises_after_max_misses(source_factory, delay):
    runtime = ThreadedRuntime(source_factory(hang_from=2), delay, control_hz=100,
                              timeout_s=TIMEOUT, max_misses=2)  # fmt: skip
    actions = []
    deadline = time.perf_counter() + BOUNDED
    while not errors(actions) and time.perf_counter() < deadline:
        actions += run(runtime, 1, start=len(actions))
        time.sleep(0.01)
    (raised,) = errors(actions)
    assert isinstance(raised, PolicyTimeoutError) and "2 chunk calls in a row" in str(raised)
    assert runtime.stats.timeouts == 2
    assert len(set(actions[E:-1])) == 1  # held the last planned action meanwhile
    runtime.close()


def test_the_safe_action_runs_while_the_policy_does_not_answer(source_factory):
    safe = np.array([-1.0], np.float32)
    runtime = ThreadedRuntime(source_factory(hang_from=2), 2, timeout_s=TIMEOUT,
                              max_misses=100, safe_action=safe)  # fmt: skip
    actions = run(runtime, 12)
    assert errors(actions) == [] and actions[:E] == pytest.approx([1.01, 2.01, 3.01])
    assert actions[-1] == -1.0 and runtime.stats.safe_steps > 0
    runtime.close()


def test_a_first_chunk_that_never_comes_raises_or_runs_the_safe_action(source_factory):
    runtime = ThreadedRuntime(source_factory(hang_from=1), "measured", control_hz=10,
                              timeout_s=TIMEOUT)  # fmt: skip
    with pytest.raises(PolicyTimeoutError, match="first chunk"):
        runtime.act(np.array([0.0]))
    runtime.close()
    safe = ThreadedRuntime(source_factory(hang_from=1), "measured", control_hz=10,
                           timeout_s=TIMEOUT, safe_action=np.zeros(1))  # fmt: skip
    assert safe.act(np.array([0.0])).tolist() == [0.0]
    safe.close()


def test_reset_recovers_at_once_from_a_call_in_flight(source_factory):
    source = source_factory(hang={2})
    runtime = ThreadedRuntime(source, "measured", control_hz=1000, timeout_s=BOUNDED)
    run(runtime, E)  # the second call (hanging) is in flight now
    begin = time.perf_counter()
    runtime.reset()
    assert runtime.act(np.array([0.0]))[0] == pytest.approx(1.03)  # a new call, not the hung one
    assert time.perf_counter() - begin < BOUNDED / 2
    assert runtime.stats.abandoned == 1
    runtime.close()


def test_close_never_hangs_and_reraises_an_error_in_flight(source_factory):
    hung = ThreadedRuntime(source_factory(hang={2}), 2, timeout_s=TIMEOUT)
    run(hung, E)
    begin = time.perf_counter()
    hung.close()
    assert time.perf_counter() - begin < BOUNDED / 2
    with pytest.raises(RuntimeError, match="closed"):
        hung.act(np.array([0.0]))

    class FailsLater(FaultySource):
        def predict_chunks(self, windows, deterministic=False):
            if self.calls == 1:
                self.calls += 1
                time.sleep(0.02)
                raise OSError("lost the camera")
            return super().predict_chunks(windows, deterministic)

    failing = ThreadedRuntime(FailsLater(), 2, timeout_s=BOUNDED)
    run(failing, E)  # the second call is in flight and will raise
    with pytest.raises(PolicyCallError, match="lost the camera"):
        failing.close()


def test_a_slow_policy_under_a_fixed_delay_executes_what_a_fast_one_does(source_factory):
    fast = ThreadedRuntime(source_factory(), 1, timeout_s=BOUNDED)
    slow = ThreadedRuntime(source_factory(sleep_s=0.02), 1, timeout_s=BOUNDED)
    assert run(slow, 15) == run(fast, 15)  # act waited at each due tick, within timeout_s
    assert slow.stats.late_chunks > 0 and fast.stats.timeouts == slow.stats.timeouts == 0
    fast.close()
    slow.close()


def test_the_first_chunk_counts_its_latency_in_wall_clock_ticks(source_factory):
    # 30 ms at 100 Hz is 3 ticks: the next request must leave 3 actions, as SimulatedRuntime
    # does, instead of waiting for the plan to run out (a delay of 0 for the awaited chunk).
    source = source_factory(sleep_s=0.03)
    runtime = ThreadedRuntime(source, "measured", AsyncExecution(n_action_steps=6),
                              control_hz=100, timeout_s=BOUNDED)  # fmt: skip
    runtime.act(np.array([0.0]))
    assert runtime.delays[0] >= 3 and runtime.scheduler.delay_estimate >= 3
    run(runtime, 3, start=1)  # the request is due with 6 - 3 = 3 actions left: at step 3
    assert runtime.scheduler.waiting is not None and runtime.scheduler.waiting.step <= 3
    runtime.close()


def test_the_delay_estimate_is_cautious_over_a_window():
    def estimate_after(delays, **execution):
        scheduler = ChunkScheduler(H, TO, E, AsyncExecution(**execution))
        for delay in delays:  # one episode each: its first chunk joins at once
            scheduler.reset()
            scheduler.observe(np.zeros(1))
            scheduler.request()
            scheduler.deliver(np.zeros((H, 1)), delay)
        return scheduler.delay_estimate

    # Latencies of 5 / 5 / 45 ms at 100 Hz: the slow one is remembered, not forgotten.
    assert estimate_after([1, 1, 5, 1, 1]) == 5
    assert estimate_after([1, 1, 5, 1, 1], delay_quantile=0.5) == 1
    assert estimate_after([5, 1, 1, 1], delay_window=3) == 1  # the 5 left the window
    with pytest.raises(ValueError, match="delay_quantile"):
        AsyncExecution(delay_quantile=1.5)
    with pytest.raises(ValueError, match="delay_window"):
        AsyncExecution(delay_window=0)


@pytest.mark.parametrize(
    "kwargs, match",
    [({"timeout_s": 0}, "timeout_s"), ({"max_misses": 0}, "max_misses"),
     ({"safe_action": np.zeros((2, 2))}, "safe_action"), ({"control_hz": -1}, "control_hz")],
)  # fmt: skip
def test_bad_runtime_settings_are_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ThreadedRuntime(FaultySource(), 1, **kwargs)


class FakeTime:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now

    def sleep(self, seconds):
        self.now += seconds


def test_the_clock_keeps_absolute_deadlines_and_counts_overruns():
    fake = FakeTime()
    clock = ControlClock(10.0, time_fn=fake, sleep_fn=fake.sleep)
    clock.start()
    for work in (0.03, 0.05, 0.099):
        fake.now += work
        clock.wait()
    assert fake.now == pytest.approx(0.3)  # three periods, however long each tick's work was
    fake.now += 0.25  # a tick that ran 2.5 periods
    assert clock.wait() == pytest.approx(-0.15)
    assert (clock.overruns, clock.skipped_ticks) == (1, 1)
    fake.now += 0.01
    clock.wait()  # the schedule restarted from the overrun, not bursting to catch up
    assert fake.now == pytest.approx(0.65) and clock.ticks == 5
    assert clock.report()["worst_overrun_ms"] == pytest.approx(150.0)
    with pytest.raises(ValueError, match="rate_hz"):
        ControlClock(0)
