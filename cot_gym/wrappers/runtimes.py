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

import contextlib
import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from cot_gym.wrappers.async_chunk import (
    AsyncExecution,
    ChunkRequest,
    ChunkScheduler,
    stack_observations,
)
from cot_gym.wrappers.chunk_choice import bidirectional_choice, closest_to_target
from cot_gym.wrappers.policy_call import BackgroundCall, PolicyCallError, PolicyTimeoutError

__all__ = [
    "ChunkSource",
    "PolicyCallError",
    "PolicyTimeoutError",
    "RuntimeStats",
    "SimulatedRuntime",
    "ThreadedRuntime",
    "check_delay",
    "steps_for",
]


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


def check_delay(
    delay: Any,
    horizon: int | None = None,
    n_obs_steps: int | None = None,
    allow_unusable: bool = False,
) -> int | str:
    """``delay`` validated: an int >= 0 (control steps) or ``"measured"``.

    Args:
        delay: The value to check.
        horizon, n_obs_steps: The policy's chunk rows and observed steps; with them, a
            fixed delay after which a chunk has no row left (``> horizon - n_obs_steps``)
            is refused.
        allow_unusable: Accept such a delay anyway (the robot then holds its first chunk's
            last action for ever: what a benchmark of the cliff evaluates).

    Raises:
        ValueError: Naming ``delay``: a negative, NaN, non-integer or bool value, a string
            other than ``"measured"``, or a delay that leaves no usable row.
    """
    if isinstance(delay, str):
        if delay != "measured":
            raise ValueError(f"delay must be an int >= 0 or 'measured', got the string {delay!r}")
        return delay
    if isinstance(delay, (float, np.floating)) and float(delay).is_integer():
        delay = int(delay)
    if isinstance(delay, bool) or not isinstance(delay, (int, np.integer)) or delay < 0:
        raise ValueError(f"delay must be an int >= 0 (control steps) or 'measured', got {delay!r}")
    if not allow_unusable and horizon is not None and delay > horizon - n_obs_steps:
        raise ValueError(
            f"delay={delay} exceeds horizon - n_obs_steps = {horizon - n_obs_steps}: every row "
            "of a chunk would be in the past when it arrives, so no chunk after the first could "
            "ever run; use a policy with a longer horizon or a faster sampler"
        )
    return int(delay)


def steps_for(latency_s: float, control_hz: float) -> int:
    """Control steps a latency spans: ``ceil(latency_s * control_hz)`` (0 only for 0 s)."""
    return math.ceil(latency_s * control_hz - 1e-9)


def _check_source(policy: Any, join: str, weak_policy: Any = None) -> None:
    needs = ["predict_chunks", "horizon", "n_obs_steps", "n_action_steps"]
    needs += {"rtc": ["predict_inpainted"], "prefix": ["predict_prefixed", "prefix_rows"]}.get(
        join, []
    )
    missing = [name for name in needs if not hasattr(policy, name)]
    if missing:
        raise TypeError(
            f"asynchronous execution needs a policy that returns whole chunks from obs windows "
            f"(agents.CotAgent / DiffusionAgent); {type(policy).__name__} lacks {missing}"
        )
    if join == "prefix" and not policy.prefix_rows:
        raise ValueError(
            "join='prefix' needs a policy trained with prefix_rows > 0 (this one has 0); "
            "train with prefix_rows = n_obs_steps - 1 + the largest delay, or use join='rtc'"
        )
    if weak_policy is None:
        return
    if join != "bid":
        raise ValueError(f"weak_policy is BID's negatives: it needs join='bid', got {join!r}")
    if not hasattr(weak_policy, "predict_chunks"):
        raise TypeError(f"weak_policy must have predict_chunks; {type(weak_policy).__name__} "
                        "has not")  # fmt: skip
    ours = (policy.horizon, policy.n_obs_steps)
    theirs = (getattr(weak_policy, "horizon", None), getattr(weak_policy, "n_obs_steps", None))
    if theirs != ours:
        raise ValueError(
            f"weak_policy must draw chunks of the same shape from the same windows: "
            f"(horizon, n_obs_steps) {theirs}, the policy's {ours}"
        )


def compute_chunks(
    policy: ChunkSource,
    requests: list[ChunkRequest],
    execution: AsyncExecution,
    deterministic: bool,
    weak_policy: ChunkSource | None = None,
) -> np.ndarray:
    """The chunks ``(len(requests), horizon, A)`` of ``requests``, in one batched call.

    ``rtc`` requests with a target are inpainted, the others sampled plainly; ``prefix``
    requests continue their frozen rows (plain sampling, which is ``n_known = 0`` for a
    prefix-trained network, when none has any); ``best_of_n`` and ``bid`` draw
    ``n_candidates`` per request in the same batch (``bid``'s ``weak_policy`` as many) and keep
    one (`cot_gym.wrappers.chunk_choice`).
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
    if execution.join == "prefix" and any(guided):
        return policy.predict_prefixed(
            windows, *_known_prefixes(requests, policy), deterministic=deterministic
        )
    if execution.join not in ("best_of_n", "bid"):
        return policy.predict_chunks(windows, deterministic)
    n = execution.n_candidates
    repeated = stack_observations([r.window for r in requests for _ in range(n)])

    def per_request(source: ChunkSource) -> np.ndarray:
        chunks = source.predict_chunks(repeated, deterministic)
        return chunks.reshape(len(requests), n, *chunks.shape[1:])

    candidates = per_request(policy)
    weak = [None] * len(requests) if weak_policy is None else per_request(weak_policy)
    chosen = []
    for request, options, negatives in zip(requests, candidates, weak, strict=True):
        if execution.join == "best_of_n":
            index = closest_to_target(options, request.target, request.weights)
        else:
            index = bidirectional_choice(options, request.target, request.weights, negatives)
        chosen.append(options[index])
    return np.stack(chosen)


def _known_prefixes(
    requests: list[ChunkRequest], policy: ChunkSource
) -> tuple[np.ndarray, np.ndarray]:
    """The frozen leading rows of each request (weight 1), as many as ``prefix_rows``:
    prefixes ``(B, horizon, A)`` and their lengths ``(B,)`` (0 for an episode's first
    request, which has none; at least one request has a target)."""
    shape = next(r.target.shape for r in requests if r.target is not None)
    prefixes = np.zeros((len(requests), *shape), np.float32)
    n_known = np.zeros(len(requests), np.int64)
    for i, request in enumerate(requests):
        if request.target is not None:
            prefixes[i] = request.target
            frozen = int(np.cumprod(request.weights >= 1.0).sum())
            n_known[i] = min(frozen, policy.prefix_rows)
    return prefixes, n_known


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
        allow_unusable_delay: Accept a fixed delay after which no chunk row is left
            (`check_delay`), to evaluate that cliff.
        weak_policy: With ``join="bid"``: the `ChunkSource` whose samples are Bidirectional
            Decoding's negatives (an early checkpoint of the same training); None leaves
            that term out.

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
        allow_unusable_delay: bool = False,
        weak_policy: ChunkSource | None = None,
    ) -> None:
        self.execution = execution or AsyncExecution()
        _check_source(policy, self.execution.join, weak_policy)
        self.weak_policy = weak_policy
        self.delay = check_delay(delay, policy.horizon, policy.n_obs_steps, allow_unusable_delay)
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
                                    deterministic, self.weak_policy)  # fmt: skip
            latency = time.perf_counter() - begin
            delay = self.delay if expected is not None else steps_for(latency, self.control_hz)
            self.latencies_ms.append(1e3 * latency)
            self.delays.append(delay)
            for (i, _), chunk in zip(requests, chunks, strict=True):
                state[i].deliver(chunk, delay)
            self._dead_chunk = np.zeros_like(chunks[0])
        return np.stack([s.act() for s in state]), state


@dataclass
class RuntimeStats:
    """What a `ThreadedRuntime` has done, over every episode since it was made.

    Attributes:
        requests: Chunk calls started.
        chunks: Chunks delivered.
        errors: Calls that raised (each surfaced once, as `PolicyCallError`).
        timeouts: Calls given up after ``timeout_s`` (late or hung).
        abandoned: Calls still running when ``reset`` started a new episode.
        late_chunks: Under a fixed delay, chunks not ready at the tick they were due
            (``act`` waited for them, at most until ``timeout_s`` after the request).
        held_steps: Ticks that held the last action because no planned one remained.
        safe_steps: Ticks that executed ``safe_action``.
        dropped_chunks: Chunks that arrived after their last row.
    """

    requests: int = 0
    chunks: int = 0
    errors: int = 0
    timeouts: int = 0
    abandoned: int = 0
    late_chunks: int = 0
    held_steps: int = 0
    safe_steps: int = 0
    dropped_chunks: int = 0


class ThreadedRuntime:
    """Asynchronous execution on a robot: ``act(obs)`` every control tick, the policy in a
    background thread (one request at a time), every wait bounded.

    Faults, and what each does:

    - A call that **raises** surfaces once, as `PolicyCallError` from the ``act`` that
      collects it; the request is dropped, the executing plan goes on, and the next ``act``
      requests anew.
    - A call that is **late or hangs** is given up ``timeout_s`` after it started: under a
      fixed delay ``act`` waits for a chunk due now until then; under ``"measured"`` it never
      waits but for an episode's first chunk. Meanwhile, and until a chunk arrives again, the
      robot holds its last action, or executes ``safe_action`` if one is given. After
      ``max_misses`` calls in a row are given up, ``act`` raises `PolicyTimeoutError` (once;
      the count starts again). An episode's first chunk that does not come with no
      ``safe_action`` raises at once: there is nothing to execute.
    - ``reset`` starts a new episode at once, giving up a call in flight; ``close`` waits for
      one at most ``timeout_s`` and re-raises its error. A given-up call's thread is left to
      finish on its own and its chunk is discarded, so the policy must allow a second call
      while an abandoned one still runs (`agents.CotAgent` and `agents.DiffusionAgent` do).

    Args:
        policy: A `ChunkSource`.
        delay: ``"measured"`` (a chunk joins at the first tick after it is ready) or a fixed
            number of ticks (it joins exactly then). A fixed delay after which no row of a
            chunk is left is refused.
        execution: The request and joining settings.
        deterministic: Passed to the policy.
        control_hz: The control rate (ticks per second; needed for ``"measured"``): each
            chunk's delay is the larger of the ticks that passed in ``act`` calls and its
            latency in wall-clock ticks, ``ceil(latency * control_hz)``, so a caller that
            steps faster or slower than the rate still gets the delay estimate of the clock.
        timeout_s: The longest a chunk call may take before it is given up, in seconds.
        max_misses: Given-up calls in a row before `PolicyTimeoutError`.
        safe_action: An action ``(act_dim,)`` executed while the policy does not deliver
            (after a given-up or failed call, or before a first chunk), instead of holding.
        weak_policy: With ``join="bid"``: Bidirectional Decoding's weak `ChunkSource`, called
            in the same background call as the policy (its time counts in the delay).

    Example:
        >>> clock = ControlClock(10.0)  # doctest: +SKIP
        >>> with ThreadedRuntime(agent, "measured", control_hz=clock.rate_hz) as runtime:
        ...     obs, _ = env.reset(seed=0); runtime.reset(); clock.start()
        ...     for _ in range(300):
        ...         obs, reward, terminated, truncated, info = env.step(runtime.act(obs))
        ...         clock.wait()
        >>> runtime.stats, clock.overruns  # doctest: +SKIP
    """

    def __init__(
        self,
        policy: ChunkSource,
        delay: int | str = "measured",
        execution: AsyncExecution | None = None,
        deterministic: bool = False,
        *,
        control_hz: float | None = None,
        timeout_s: float = 1.0,
        max_misses: int = 3,
        safe_action: np.ndarray | None = None,
        weak_policy: ChunkSource | None = None,
    ) -> None:
        self.execution = execution or AsyncExecution()
        _check_source(policy, self.execution.join, weak_policy)
        self.weak_policy = weak_policy
        self.delay = check_delay(delay, policy.horizon, policy.n_obs_steps)
        self.control_hz = _check_rate(control_hz, self.delay)
        if isinstance(timeout_s, bool) or not (
            isinstance(timeout_s, (int, float)) and math.isfinite(timeout_s) and timeout_s > 0
        ):
            raise ValueError(f"timeout_s must be a finite number of seconds > 0, got {timeout_s!r}")
        if not isinstance(max_misses, int) or isinstance(max_misses, bool) or max_misses < 1:
            raise ValueError(f"max_misses must be an int >= 1, got {max_misses!r}")
        if safe_action is not None:
            safe_action = np.asarray(safe_action, dtype=np.float32)
            if safe_action.ndim != 1 or not np.isfinite(safe_action).all():
                raise ValueError(
                    f"safe_action must be one finite action (act_dim,), got shape "
                    f"{safe_action.shape}"
                )
        self.policy, self.deterministic = policy, deterministic
        self.timeout_s, self.max_misses = float(timeout_s), max_misses
        self.safe_action = safe_action
        self.scheduler = ChunkScheduler(
            policy.horizon, policy.n_obs_steps, policy.n_action_steps, self.execution
        )
        self._fixed = None if self.delay == "measured" else self.delay
        self._call: BackgroundCall | None = None
        self._counts = RuntimeStats()
        self._misses = 0
        self._failing = False  # since a failed or given-up call, until a chunk arrives
        self._closed = False
        self.latencies_ms: list[float] = []
        self.delays: list[int] = []

    @property
    def stats(self) -> RuntimeStats:
        """The counts so far (a copy)."""
        s = self.scheduler
        return dataclasses.replace(
            self._counts,
            held_steps=s.held_steps,
            safe_steps=s.safe_steps,
            dropped_chunks=s.dropped_chunks,
        )

    def reset(self) -> None:
        """Start a new episode at once; a call still in flight is given up."""
        self._check_open()
        if self._call is not None:
            self._counts.abandoned += 1
            self._call = None
        self._misses, self._failing = 0, False
        self.scheduler.reset()

    def act(self, obs: Any) -> np.ndarray:
        """The action for this tick, given its observation.

        Raises:
            PolicyCallError: Once for each chunk call that raised.
            PolicyTimeoutError: After ``max_misses`` given-up calls in a row, or when an
                episode's first chunk does not come within ``timeout_s`` and there is no
                ``safe_action``.
        """
        self._check_open()
        scheduler = self.scheduler
        scheduler.observe(obs)
        if self._call is not None:
            due = not scheduler.started or (
                self._fixed is not None and scheduler.t >= scheduler.waiting.step + self._fixed
            )
            if due and not self._call.done():
                self._counts.late_chunks += scheduler.started
                self._call.wait(self.timeout_s - self._call.age())
            if self._call.done():
                self._collect()
            elif due or self._call.age() >= self.timeout_s:
                self._give_up()
        request = scheduler.request(self._fixed)
        if request is not None:
            self._call = BackgroundCall(self._compute, request)
            self._counts.requests += 1
            if self._fixed == 0 or not scheduler.started:
                if self._call.wait(self.timeout_s):
                    self._collect()
                else:
                    self._give_up()
        return scheduler.act(self.safe_action if self._failing else None)

    def _compute(self, request: ChunkRequest) -> np.ndarray:
        return compute_chunks(
            self.policy, [request], self.execution, self.deterministic, self.weak_policy
        )[0]

    def _collect(self) -> None:
        call, request, scheduler = self._call, self.scheduler.waiting, self.scheduler
        self._call = None
        try:
            chunk = call.result()
        except Exception as error:
            scheduler.cancel()
            self._counts.errors += 1
            self._failing = True
            raise PolicyCallError(
                f"the policy's chunk call for step {request.step} raised "
                f"{type(error).__name__}: {error}; the request was dropped and the next act() "
                "requests a new chunk"
            ) from error
        self.latencies_ms.append(1e3 * call.latency_s)
        elapsed = scheduler.t - request.step
        observed = self._fixed if self._fixed is not None else max(
            elapsed, steps_for(call.latency_s, self.control_hz)
        )  # fmt: skip
        self.delays.append(observed)
        self._counts.chunks += 1
        self._misses, self._failing = 0, False
        scheduler.deliver(chunk, elapsed if self._fixed is None else self._fixed, observed)

    def _give_up(self) -> None:
        call, scheduler = self._call, self.scheduler
        step = scheduler.waiting.step
        self._call = None
        scheduler.cancel()
        self._counts.timeouts += 1
        self._misses += 1
        self._failing = True
        where = (
            f"the chunk call for step {step} has run {call.age():.3f} s "
            f"(timeout_s={self.timeout_s})"
        )
        if not scheduler.started and self.safe_action is None:
            raise PolicyTimeoutError(
                f"{where}: the episode's first chunk did not come and there is nothing to "
                "execute; give safe_action to run one meanwhile, or a longer timeout_s"
            )
        if self._misses >= self.max_misses:
            misses, self._misses = self._misses, 0
            raise PolicyTimeoutError(
                f"{where}: {misses} chunk calls in a row were given up (max_misses="
                f"{self.max_misses}); the robot has been "
                f"{'executing safe_action' if self.safe_action is not None else 'holding'}"
            )

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("this ThreadedRuntime is closed")

    def close(self) -> None:
        """Stop: wait for a call in flight at most ``timeout_s``, then give it up.

        Raises:
            PolicyCallError: If that call raised.
        """
        if self._closed:
            return
        self._closed = True
        call, self._call = self._call, None
        if call is None or not call.wait(self.timeout_s - call.age()):
            return
        try:
            call.result()
        except Exception as error:
            self._counts.errors += 1
            raise PolicyCallError(
                f"the policy's chunk call in flight at close() raised {type(error).__name__}: "
                f"{error}"
            ) from error

    def __enter__(self) -> ThreadedRuntime:
        return self

    def __exit__(self, exc_type: type | None, *exc: object) -> None:
        if exc_type is None:
            self.close()
            return
        with contextlib.suppress(PolicyCallError):  # the error already propagating wins
            self.close()


def _check_rate(control_hz: float | None, delay: int | str) -> float | None:
    if control_hz is None:
        if delay == "measured":
            raise ValueError(
                "delay='measured' counts latencies in control ticks: give control_hz (the "
                "rate act() is called at, e.g. the task's TaskSpec.control_hz)"
            )
        return None
    if isinstance(control_hz, bool) or not (
        isinstance(control_hz, (int, float)) and math.isfinite(control_hz) and control_hz > 0
    ):
        raise ValueError(f"control_hz must be a finite rate > 0 (Hz), got {control_hz!r}")
    return float(control_hz)
