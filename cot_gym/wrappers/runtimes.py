"""Two runtimes for asynchronous chunk execution, with the semantics of `ChunkScheduler`.

- `SimulatedRuntime` (evaluation): an SB3-style policy over raw env observations, for any
  number of sub-envs. A requested chunk is computed at once and joins ``delay`` steps
  later; with a fixed delay the executed actions depend only on the seeds, not on the
  machine; a chunk that such a delay would deliver after its last row is not computed (it
  could not change what runs). With ``delay="measured"`` each call's wall time becomes the
  delay, in control steps at ``control_hz``: ``d = ceil(latency * control_hz)`` (a chunk
  ready after the tick at which its observation was taken is first used at the next tick).
- `ThreadedRuntime` (a robot): ``act(obs)`` once per control tick; the policy runs in a
  background thread while the caller keeps stepping. With a fixed delay the chunk joins
  exactly ``delay`` ticks after its request (``act`` waits for it if it is late), so both
  runtimes execute the same actions; with ``"measured"`` it joins at the first tick after
  it is ready.

The policy must return whole chunks from observation windows: ``predict_chunks(windows,
deterministic)`` (and ``predict_inpainted`` for ``join="rtc"``), with ``horizon``,
``n_obs_steps`` and ``n_action_steps`` attributes, as `agents.CotAgent` and
`agents.DiffusionAgent` have.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Protocol

import numpy as np

from cot_gym.wrappers.async_chunk import (
    AsyncExecution,
    ChunkRequest,
    ChunkScheduler,
    stack_observations,
)

__all__ = ["ChunkSource", "SimulatedRuntime", "ThreadedRuntime", "check_delay", "steps_for"]


class ChunkSource(Protocol):
    """What the runtimes need of a policy (`agents.CotAgent`, `agents.DiffusionAgent`)."""

    horizon: int
    n_obs_steps: int
    n_action_steps: int

    def predict_chunks(self, windows: Any, deterministic: bool = False) -> np.ndarray: ...

    def predict_inpainted(
        self,
        windows: Any,
        target: np.ndarray,
        weights: np.ndarray,
        deterministic: bool = False,
        max_guidance: float = 5.0,
    ) -> np.ndarray: ...


def check_delay(delay: Any, horizon: int | None = None, n_obs_steps: int | None = None,
                fallback: str | None = "hold") -> int | str:  # fmt: skip
    """``delay`` validated: an int >= 0 (control steps) or ``"measured"``.

    Raises:
        ValueError: Naming ``delay``: a negative, NaN, non-integer or bool value, a string
            other than ``"measured"``, or (``fallback=None``, with ``horizon``) a delay
            after which a chunk has no row left (``> horizon - n_obs_steps``).
    """
    if isinstance(delay, str):
        if delay != "measured":
            raise ValueError(f"delay must be an int >= 0 or 'measured', got the string {delay!r}")
        return delay
    if isinstance(delay, (float, np.floating)) and float(delay).is_integer():
        delay = int(delay)
    if isinstance(delay, bool) or not isinstance(delay, (int, np.integer)) or delay < 0:
        raise ValueError(f"delay must be an int >= 0 (control steps) or 'measured', got {delay!r}")
    if fallback is None and horizon is not None and delay > horizon - n_obs_steps:
        raise ValueError(
            f"delay={delay} exceeds horizon - n_obs_steps = {horizon - n_obs_steps}: every row "
            "of a chunk would be in the past when it arrives, and fallback=None holds nothing"
        )
    return int(delay)


def steps_for(latency_s: float, control_hz: float) -> int:
    """Control steps a latency spans: ``ceil(latency_s * control_hz)`` (0 only for 0 s)."""
    return math.ceil(latency_s * control_hz - 1e-9)


def _check_source(policy: Any, join: str) -> None:
    needs = ["predict_chunks", "horizon", "n_obs_steps", "n_action_steps"]
    if join == "rtc":
        needs.append("predict_inpainted")
    missing = [name for name in needs if not hasattr(policy, name)]
    if missing:
        raise TypeError(
            f"asynchronous execution needs a policy that returns whole chunks from obs windows "
            f"(agents.CotAgent / DiffusionAgent); {type(policy).__name__} lacks {missing}"
        )


def compute_chunks(
    policy: ChunkSource,
    requests: list[ChunkRequest],
    execution: AsyncExecution,
    deterministic: bool,
) -> np.ndarray:
    """The chunks ``(len(requests), horizon, A)`` of ``requests``, in one batched call.

    ``rtc`` requests with a target are inpainted, the others sampled plainly; ``best_of_n``
    draws ``n_candidates`` per request in the same batch and keeps the one with the least
    weighted squared distance to the request's target (the first when it has none).
    """
    windows = stack_observations([r.window for r in requests])
    guided = [r.target is not None for r in requests]
    if execution.join == "rtc" and all(guided):
        targets = np.stack([r.target for r in requests])
        weights = np.stack([r.weights for r in requests])
        return policy.predict_inpainted(
            windows, targets, weights, deterministic, max_guidance=execution.max_guidance
        )
    if execution.join == "rtc" and any(guided):
        out = [compute_chunks(policy, [r], execution, deterministic)[0] for r in requests]
        return np.stack(out)
    if execution.join != "best_of_n":
        return policy.predict_chunks(windows, deterministic)
    n = execution.n_candidates
    repeated = stack_observations([r.window for r in requests for _ in range(n)])
    candidates = policy.predict_chunks(repeated, deterministic)
    candidates = candidates.reshape(len(requests), n, *candidates.shape[1:])
    chosen = []
    for request, options in zip(requests, candidates, strict=True):
        if request.target is None:
            chosen.append(options[0])
            continue
        cost = (request.weights[None, :, None] * (options - request.target) ** 2).sum((1, 2))
        chosen.append(options[int(np.argmin(cost))])
    return np.stack(chosen)


def _env_obs(obs: Any, i: int) -> Any:
    if isinstance(obs, dict):
        return {k: _env_obs(v, i) for k, v in obs.items()}
    return np.asarray(obs)[i]


class SimulatedRuntime:
    """Asynchronous execution simulated step by step, as an SB3-style policy (``predict``).

    Args:
        policy: A `ChunkSource`.
        delay: Control steps each chunk arrives after its request, or ``"measured"``.
        execution: The request and joining settings.
        control_hz: The control rate converting measured latencies to steps (needed for
            ``"measured"``).

    Attributes:
        latencies_ms: Wall time of every chunk call, in milliseconds.
        delays: The delay in steps each call's chunks had (the fixed one, or measured).
    """

    def __init__(
        self,
        policy: ChunkSource,
        delay: int | str,
        execution: AsyncExecution | None = None,
        control_hz: float | None = None,
    ) -> None:
        self.execution = execution or AsyncExecution()
        _check_source(policy, self.execution.join)
        self.delay = check_delay(delay, policy.horizon, policy.n_obs_steps,
                                 self.execution.fallback)  # fmt: skip
        if self.delay == "measured" and not (control_hz and control_hz > 0):
            raise ValueError(
                f"delay='measured' converts latencies at the task's control rate: control_hz "
                f"must be > 0, got {control_hz!r}"
            )
        self.policy, self.control_hz = policy, control_hz
        self.latencies_ms: list[float] = []
        self.delays: list[int] = []
        self._dead_chunk: np.ndarray | None = None

    def _scheduler(self) -> ChunkScheduler:
        p = self.policy
        return ChunkScheduler(p.horizon, p.n_obs_steps, p.n_action_steps, self.execution)

    def predict(
        self,
        observation: Any,
        state: list[ChunkScheduler] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, list[ChunkScheduler]]:
        """One action per sub-env for its current step; ``state`` is the per-env timelines."""
        first = next(iter(observation.values())) if isinstance(observation, dict) else observation
        n = len(first)
        if state is None:
            state = [self._scheduler() for _ in range(n)]
        starts = np.ones(n, bool) if episode_start is None else np.asarray(episode_start, bool)
        expected = None if self.delay == "measured" else self.delay
        requests: list[tuple[int, ChunkRequest]] = []
        for i, scheduler in enumerate(state):
            if starts.reshape(-1)[i if starts.size > 1 else 0]:
                scheduler.reset()
            scheduler.observe(_env_obs(observation, i))
            request = scheduler.request(expected)
            if request is None:
                continue
            if (
                scheduler.started
                and expected is not None
                and expected > scheduler.last_reachable_delay
            ):
                # Every row would be in the past on arrival: it cannot change what runs, so
                # it is not computed (a 100-step DDIM chunk costs seconds).
                scheduler.deliver(self._dead_chunk, expected)
                continue
            requests.append((i, request))
        if requests:
            begin = time.perf_counter()
            chunks = compute_chunks(self.policy, [r for _, r in requests], self.execution,
                                    deterministic)  # fmt: skip
            latency = time.perf_counter() - begin
            delay = self.delay if expected is not None else steps_for(latency, self.control_hz)
            self.latencies_ms.append(1e3 * latency)
            self.delays.append(delay)
            for (i, _), chunk in zip(requests, chunks, strict=True):
                state[i].deliver(chunk, delay)
            self._dead_chunk = np.zeros_like(chunks[0])
        return np.stack([s.act() for s in state]), state


class ThreadedRuntime:
    """Asynchronous execution on a robot: ``act(obs)`` every control tick, the policy in a
    background thread (one request at a time).

    Args:
        policy: A `ChunkSource`.
        delay: ``"measured"`` (a chunk joins at the first tick after it is ready) or a fixed
            number of ticks (it joins exactly then; ``act`` waits if it is late).
        execution: The request and joining settings.
        deterministic: Passed to the policy.

    Example:
        >>> runtime = ThreadedRuntime(agent, delay="measured")  # doctest: +SKIP
        >>> obs, _ = env.reset(seed=0); runtime.reset()
        >>> while True:
        ...     obs, reward, terminated, truncated, info = env.step(runtime.act(obs))
    """

    def __init__(
        self,
        policy: ChunkSource,
        delay: int | str = "measured",
        execution: AsyncExecution | None = None,
        deterministic: bool = False,
    ) -> None:
        self.execution = execution or AsyncExecution()
        _check_source(policy, self.execution.join)
        self.delay = check_delay(delay, policy.horizon, policy.n_obs_steps,
                                 self.execution.fallback)  # fmt: skip
        self.policy, self.deterministic = policy, deterministic
        self.scheduler = ChunkScheduler(
            policy.horizon, policy.n_obs_steps, policy.n_action_steps, self.execution
        )
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cot-gym-policy")
        self._future: Future | None = None
        self.latencies_ms: list[float] = []
        self.delays: list[int] = []

    def reset(self) -> None:
        """Start a new episode (waits for a chunk still being computed)."""
        if self._future is not None:
            self._future.result()
            self._future = None
        self.scheduler.reset()

    def _compute(self, request: ChunkRequest) -> np.ndarray:
        begin = time.perf_counter()
        chunk = compute_chunks(self.policy, [request], self.execution, self.deterministic)[0]
        self.latencies_ms.append(1e3 * (time.perf_counter() - begin))
        return chunk

    def _collect(self, wait: bool) -> None:
        request = self.scheduler.waiting
        if self._future is None or request is None or not (wait or self._future.done()):
            return
        chunk = self._future.result()
        self._future = None
        delay = self.scheduler.t - request.step
        self.delays.append(delay)
        self.scheduler.deliver(chunk, delay)

    def act(self, obs: Any) -> np.ndarray:
        """The action for this tick, given its observation."""
        scheduler = self.scheduler
        scheduler.observe(obs)
        fixed = None if self.delay == "measured" else self.delay
        waiting = scheduler.waiting
        if waiting is not None:
            if not scheduler.started or (fixed is not None and scheduler.t >= waiting.step + fixed):
                self._collect(wait=True)
            elif fixed is None:
                self._collect(wait=False)  # joins only if ready
        request = scheduler.request(fixed)
        if request is not None:
            self._future = self._pool.submit(self._compute, request)
            if fixed == 0 or not scheduler.started:
                self._collect(wait=True)
        return scheduler.act()

    def close(self) -> None:
        """Stop the background thread."""
        self._pool.shutdown(wait=True)

    def __enter__(self) -> ThreadedRuntime:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
