"""Asynchronous chunk execution: one env's timeline of requested, arriving and executed chunks.

A robot does not wait while its policy computes: a chunk requested from the observation
window ending at step ``r`` arrives ``d`` control steps later (the inference delay), and
meanwhile the env keeps executing what the controller already holds. `ChunkScheduler` is
that timeline for one env, shared by the simulated runtime (evaluation) and the threaded one
(a robot) in `cot_gym.wrappers.runtimes`, which differ only in how a requested chunk is
computed and when it is delivered.

The rules, with ``H = horizon``, ``To = n_obs_steps`` and chunk rows aligned as in
`agents.chunking` (row ``To - 1 + k`` of a chunk requested at step ``r`` is the action for
step ``r + k``):

- A chunk arriving at step ``a`` supplies the actions for steps ``a .. a + e - 1`` with
  ``e = n_action_steps`` (fewer if the chunk ends sooner); its rows for steps before ``a``
  are in the past and discarded. A chunk whose rows all lie in the past is dropped.
- The next chunk is requested when ``threshold`` actions or fewer remain (default: the
  expected delay, so that it arrives as the last one runs out). Under a measured delay the
  expected one is a cautious estimate over recent chunks (``delay_quantile`` of the last
  ``delay_window`` delays; the maximum by default, as LeRobot's RTC estimates it): one slow
  call among fast ones leaves the robot holding still for one chunk, not for many.
- When no action remains, the last executed action is held (``fallback="hold"``, what a
  robot's low-level controller does); with ``fallback=None`` running out is an error.
- The first chunk of an episode is awaited: the robot starts once it has a plan.
- With delay 0 and threshold 0, ``join="switch"`` executes exactly what the synchronous
  ``ActionChunk`` / ``predict`` loop executes.

Joining the new chunk with the one executing (``join``):

- ``"switch"``: the new chunk's rows replace the old ones from its arrival on.
- ``"ensemble"``: the executed action is the weighted mean, over every arrived chunk that
  still covers the step, of its row for the step, weights ``exp(-k i)`` with i = 0 for the
  oldest (ACT's temporal ensembling, as ``ActionChunk(temporal_ensemble=k)``).
- ``"rtc"``: Real-Time Chunking. The rows of the new chunk for the steps already executed
  and for the ``d`` steps executing while it is computed are frozen to those actions, the
  rest of the old chunk's overlap gets a soft, exponentially decaying weight (`soft_mask`),
  and the policy inpaints the chunk by guidance while sampling (``predict_inpainted``).
- ``"best_of_n"``: ``n_candidates`` chunks are drawn in one batch and the one closest to the
  same weighted target is kept (Bidirectional Decoding's backward coherence).
- ``"bid"``: Bidirectional Decoding: ``n_candidates`` chunks, the half closest to that target,
  then the one nearest the other candidates and farthest from a weak policy's samples (the
  runtime's ``weak_policy``, e.g. an early checkpoint; `cot_gym.wrappers.chunk_choice`).
- ``"prefix"``: for a policy trained with ``prefix_rows`` (`agents.prefix`), the frozen rows
  (executed, and executing while the chunk is computed) are given to the policy as a known
  prefix it continues (``predict_prefixed``), with the network calls of a plain chunk; as
  many as it was trained with.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["JOINS", "AsyncExecution", "ChunkRequest", "ChunkScheduler", "soft_mask"]

#: The ways a new chunk is joined with the one executing.
JOINS = ("switch", "ensemble", "rtc", "best_of_n", "bid", "prefix")


@dataclass(frozen=True)
class AsyncExecution:
    """How chunks are requested and joined while the env keeps stepping.

    Attributes:
        join: ``"switch"``, ``"ensemble"``, ``"rtc"``, ``"best_of_n"``, ``"bid"`` or
            ``"prefix"`` (module docstring).
        n_action_steps: Actions a chunk supplies from its arrival (default: the policy's).
        threshold: Request the next chunk when this many actions remain (default: the
            expected delay: the fixed one, or the estimate over measured ones).
        fallback: ``"hold"`` the last action when none remains, or None to raise instead.
        delay_window: Measured delays the estimate looks back over.
        delay_quantile: Which quantile of them is the estimate (1.0: their maximum; 0.5:
            their median), rounded up to whole steps.
        n_candidates: Chunks drawn per request by ``best_of_n`` and ``bid`` (and by ``bid``'s
            weak policy).
        ensemble_k: The ``ensemble`` weight coefficient k.
        max_guidance: The cap on ``rtc``'s guidance weight (RTC's beta).
    """

    join: str = "switch"
    n_action_steps: int | None = None
    threshold: int | None = None
    fallback: str | None = "hold"
    n_candidates: int = 8
    ensemble_k: float = 0.01
    max_guidance: float = 5.0
    delay_window: int = 10
    delay_quantile: float = 1.0

    def __post_init__(self) -> None:
        if self.join not in JOINS:
            raise ValueError(f"join must be one of {JOINS}, got {self.join!r}")
        for name in ("n_action_steps", "threshold"):
            value = getattr(self, name)
            low = 1 if name == "n_action_steps" else 0
            if value is not None and (not _is_int(value) or value < low):
                raise ValueError(f"{name} must be None or an int >= {low}, got {value!r}")
        if self.fallback not in ("hold", None):
            raise ValueError(f"fallback must be 'hold' or None, got {self.fallback!r}")
        if not _is_int(self.n_candidates) or self.n_candidates < 1:
            raise ValueError(f"n_candidates must be an int >= 1, got {self.n_candidates!r}")
        for name in ("ensemble_k", "max_guidance"):
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not math.isfinite(value)
            ):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        if self.max_guidance < 0:
            raise ValueError(f"max_guidance must be >= 0, got {self.max_guidance}")
        if not _is_int(self.delay_window) or self.delay_window < 1:
            raise ValueError(f"delay_window must be an int >= 1, got {self.delay_window!r}")
        quantile = self.delay_quantile
        if (
            isinstance(quantile, bool)
            or not isinstance(quantile, (int, float))
            or not (0.0 <= quantile <= 1.0)
        ):
            raise ValueError(f"delay_quantile must be a number in [0, 1], got {quantile!r}")


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def soft_mask(horizon: int, n_frozen: int, n_overlap: int) -> np.ndarray:
    """RTC's row weights ``(horizon,)``: 1 on the first ``n_frozen`` rows, then
    ``c (e^c - 1) / (e - 1)`` with ``c = (n_overlap - i) / (n_overlap - n_frozen + 1)``
    decaying to the end of the overlap (row ``n_overlap - 1``), 0 after it."""
    i = np.arange(horizon, dtype=np.float64)
    c = (n_overlap - i) / max(n_overlap - n_frozen + 1, 1)
    weights = np.where(i < n_overlap, c * np.expm1(c) / np.expm1(1.0), 0.0)
    weights[: max(n_frozen, 0)] = 1.0
    return np.clip(weights, 0.0, 1.0)


@dataclass
class ChunkRequest:
    """A chunk to compute: from ``window`` (ending at ``step``), with the rows to agree with.

    ``target`` ``(horizon, A)`` and ``weights`` ``(horizon,)`` are set for ``rtc``,
    ``best_of_n``, ``bid`` and ``prefix`` once a chunk is executing (None for an episode's first
    request); ``weights`` is 1 on the frozen rows.
    """

    step: int
    window: Any
    expected_delay: int
    target: np.ndarray | None = None
    weights: np.ndarray | None = None


class ChunkScheduler:
    """One env's asynchronous chunk timeline (module docstring): ``observe``, then
    ``request`` (and ``deliver`` its chunk, now or later), then ``act``, once per env step.

    Args:
        horizon: Rows of a chunk.
        n_obs_steps: Observations in a window (``To``).
        n_action_steps: The policy's executed actions per chunk (used unless ``execution``
            sets its own).
        execution: The request and joining settings.
    """

    def __init__(
        self, horizon: int, n_obs_steps: int, n_action_steps: int, execution: AsyncExecution
    ) -> None:
        self.horizon, self.n_obs_steps = int(horizon), int(n_obs_steps)
        self.execution = execution
        self.n_action_steps = int(execution.n_action_steps or n_action_steps)
        # Kept across episodes: the machine's latency does not change with the episode.
        self._recent_delays: deque[int] = deque(maxlen=execution.delay_window)
        self.held_steps = 0  # steps that held the last action, over every episode
        self.safe_steps = 0  # steps that executed a fallback action instead
        self.dropped_chunks = 0  # chunks that arrived after their last row
        self.reset()

    @property
    def delay_estimate(self) -> int:
        """The delay a new chunk is expected to have under a measured delay: the
        ``delay_quantile`` of the last ``delay_window`` delivered delays (0 before any)."""
        if not self._recent_delays:
            return 0
        quantile = np.quantile(list(self._recent_delays), self.execution.delay_quantile)
        return math.ceil(float(quantile) - 1e-9)

    @property
    def last_reachable_delay(self) -> int:
        """The largest delay after which a chunk still has a row for its arrival step."""
        return self.horizon - self.n_obs_steps

    def reset(self) -> None:
        """Forget the episode (call before its first observation)."""
        self.t = 0
        self._observed = -1  # the last step observed
        self._window: deque = deque(maxlen=self.n_obs_steps)
        self._chunks: deque[tuple[int, np.ndarray]] = deque()  # (request step, chunk), arrived
        self._plan_end = 0  # steps before it have an action
        self._pending: tuple[int, np.ndarray, int] | None = None  # (request step, chunk, due)
        self._requested: ChunkRequest | None = None
        self._executed: dict[int, np.ndarray] = {}

    # ------------------------------------------------------------------ the step cycle
    def observe(self, obs: Any) -> None:
        """Record the observation of the current step; join a chunk due now. Observing a
        step again (its ``act`` raised, say) replaces its observation."""
        if not self._window:
            self._window.extend(_copy(obs) for _ in range(self.n_obs_steps))
        elif self._observed == self.t:
            self._window[-1] = _copy(obs)
        else:
            self._window.append(_copy(obs))
        self._observed = self.t
        if self._pending is not None and self._pending[2] <= self.t:
            self._arrive()

    @property
    def started(self) -> bool:
        """Whether the episode's first chunk has arrived (``act`` needs one)."""
        return bool(self._chunks)

    @property
    def waiting(self) -> ChunkRequest | None:
        """The request whose chunk has not been delivered yet, if any."""
        return self._requested

    def request(self, expected_delay: int | None = None) -> ChunkRequest | None:
        """A new request if one is due now (none while another is outstanding).

        Args:
            expected_delay: The delay the chunk is expected to have (default: the latest
                measured one); it sets the default threshold and ``rtc``'s frozen rows.
        """
        if self._requested is not None or self._pending is not None:
            return None
        delay = self.delay_estimate if expected_delay is None else int(expected_delay)
        threshold = self.execution.threshold
        threshold = delay if threshold is None else threshold
        if self._chunks and self._plan_end - self.t > threshold:
            return None
        request = ChunkRequest(self.t, self._stacked_window(), delay)
        if self._chunks and self.execution.join in ("rtc", "best_of_n", "bid", "prefix"):
            request.target, request.weights = self._target(delay)
        self._requested = request
        return request

    def deliver(self, chunk: np.ndarray, delay: int, observed_delay: int | None = None) -> None:
        """The chunk of the outstanding request, arriving ``delay`` steps after it was made.

        A chunk delivered at or after its due step joins at once; the first chunk of an
        episode joins at once whatever its delay (the robot waits for its first plan).
        ``observed_delay`` (default ``delay``) is what the delay estimate learns: the first
        chunk's wall-clock delay, say, although it joins at once.

        Raises:
            ValueError: If ``delay`` is not an int >= 0, or the chunk would arrive after its
                last row with ``fallback=None``.
        """
        if self._requested is None:
            raise RuntimeError("deliver() without an outstanding request()")
        if not _is_int(delay) or delay < 0:
            raise ValueError(f"delay must be an int >= 0 (control steps), got {delay!r}")
        if delay > self.last_reachable_delay and self.execution.fallback is None:
            raise ValueError(
                f"delay {delay} exceeds horizon - n_obs_steps = {self.last_reachable_delay}: "
                "the chunk would arrive after its last row; allow fallback='hold' or act faster"
            )
        step = self._requested.step
        self._requested = None
        self._recent_delays.append(int(delay if observed_delay is None else observed_delay))
        due = step if not self._chunks else step + int(delay)
        self._pending = (step, np.asarray(chunk), due)
        if due <= self.t:
            self._arrive()

    def cancel(self) -> None:
        """Forget the outstanding request (its call failed or was given up): the next
        ``request`` makes a new one."""
        self._requested = None

    def act(self, fallback_action: np.ndarray | None = None) -> np.ndarray:
        """The action for the current step; advances to the next.

        Args:
            fallback_action: Executed instead of holding when no planned action remains (a
                safe action while the policy does not answer); also before the first chunk.

        Raises:
            RuntimeError: Before the first chunk of the episode arrived, or when the actions
                run out with ``fallback=None``, unless ``fallback_action`` is given.
        """
        if self._chunks and self.t < self._plan_end:
            action = self._planned(self.t)
        elif fallback_action is not None:
            action = np.asarray(fallback_action)
            self.safe_steps += 1
        elif not self._chunks:
            raise RuntimeError("no chunk has arrived yet: deliver the first request's chunk")
        elif self.execution.fallback == "hold":
            action = self._executed[self.t - 1]
            self.held_steps += 1
        else:
            raise RuntimeError(
                f"step {self.t}: the chunk ran out before the next one arrived (fallback=None)"
            )
        self._executed[self.t] = action
        self._executed.pop(self.t - self.horizon, None)  # older rows are never targets
        self.t += 1
        return action

    # ------------------------------------------------------------------ internals
    def _row(self, origin: int, chunk: np.ndarray, step: int) -> np.ndarray | None:
        index = self.n_obs_steps - 1 + step - origin
        return chunk[index] if 0 <= index < self.horizon else None

    def _last_step(self, origin: int) -> int:
        return origin + self.horizon - self.n_obs_steps

    def _arrive(self) -> None:
        origin, chunk, _ = self._pending
        self._pending = None
        rows_left = self._last_step(origin) - self.t + 1
        if rows_left <= 0:
            self.dropped_chunks += 1
            return  # all in the past; the held action goes on and a new request follows
        self._chunks.append((origin, chunk))
        while self._chunks and self._last_step(self._chunks[0][0]) < self.t:
            self._chunks.popleft()
        self._plan_end = self.t + min(self.n_action_steps, rows_left)

    def _planned(self, step: int) -> np.ndarray:
        if self.execution.join != "ensemble":
            origin, chunk = self._chunks[-1]
            return self._row(origin, chunk, step)
        rows = [r for o, c in self._chunks if (r := self._row(o, c, step)) is not None]
        logits = -self.execution.ensemble_k * np.arange(len(rows))
        weights = np.exp(logits - logits.max())
        return weights @ np.stack(rows) / weights.sum()

    def _target(self, delay: int) -> tuple[np.ndarray, np.ndarray]:
        """The rows a new chunk should agree with and their weights (``rtc``, ``best_of_n``,
        ``bid``):
        executed and soon-executed actions frozen, the rest of the current chunk softly."""
        first = self.t - (self.n_obs_steps - 1)  # the step of row 0
        origin, chunk = self._chunks[-1]
        target = np.zeros((self.horizon, chunk.shape[-1]))
        known = np.zeros(self.horizon, dtype=bool)
        held = self._executed.get(self.t - 1)
        for j in range(self.horizon):
            step = first + j
            if step < self.t:
                row = self._executed.get(step)
            elif step < self._plan_end or step < self.t + delay:
                row = self._planned(step) if step < self._plan_end else held
                held = row
            else:
                row = self._row(origin, chunk, step)
            if row is not None:
                target[j], known[j] = row, True
        n_frozen = self.n_obs_steps - 1 + delay
        n_overlap = min(self.horizon, self._last_step(origin) - first + 1)
        weights = soft_mask(self.horizon, n_frozen, max(n_overlap, n_frozen)) * known
        return target, weights

    def _stacked_window(self) -> Any:
        return stack_observations(list(self._window))


def stack_observations(observations: list[Any]) -> Any:
    """Observations (arrays, or dicts of them) stacked along a new first axis, per key."""
    if isinstance(observations[0], dict):
        return {key: np.stack([o[key] for o in observations]) for key in observations[0]}
    return np.stack(observations)


def _copy(obs: Any) -> Any:
    # Vector envs hand out views of buffers they reuse: a window must own its rows.
    if isinstance(obs, dict):
        return {key: _copy(value) for key, value in obs.items()}
    return np.array(obs, copy=True)
