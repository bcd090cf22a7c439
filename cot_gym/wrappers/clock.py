"""A control clock: keeps a loop at a set rate and reports the ticks it could not keep.

A robot's controller runs at a fixed rate; a simulator run "in real time" must too, or the
delays a `ThreadedRuntime` measures mean nothing. `ControlClock` paces a loop on absolute
deadlines (``start + k / rate_hz``), so sleeping late once does not shift every later tick;
a tick whose work overran its period is counted, and the schedule restarts from now rather
than bursting through the missed ticks to catch up (a robot must not run several control
steps back to back).

Example:
    >>> import gymnasium as gym
    >>> from cot_gym.wrappers.clock import ControlClock
    >>> env = gym.make("CartPole-v1")
    >>> obs, _ = env.reset(seed=0)
    >>> clock = ControlClock(100.0)
    >>> clock.start()
    >>> for _ in range(5):
    ...     obs, *_ = env.step(0)
    ...     slack_s = clock.wait()
    >>> clock.ticks, clock.overruns
    (5, 0)
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

__all__ = ["ControlClock"]


class ControlClock:
    """Paces a control loop at ``rate_hz``: call `start`, then `wait` after each tick's work.

    Args:
        rate_hz: Control ticks per second.
        time_fn: The monotonic clock, in seconds (tests pass a fake one).
        sleep_fn: How to sleep, in seconds.

    Attributes:
        ticks: Ticks completed (calls of `wait`).
        overruns: Ticks whose work took longer than the period.
        skipped_ticks: Deadlines passed over because of overruns.
        worst_overrun_s: The longest time a tick ran past its deadline, in seconds.
    """

    def __init__(
        self,
        rate_hz: float,
        *,
        time_fn: Callable[[], float] = time.perf_counter,
        sleep_fn: Callable[[float], None] = time.sleep,
    ) -> None:
        if isinstance(rate_hz, bool) or not (
            isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0
        ):
            raise ValueError(f"rate_hz must be a finite rate > 0 (Hz), got {rate_hz!r}")
        self.rate_hz = float(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self._time, self._sleep = time_fn, sleep_fn
        self._origin: float | None = None
        self._next = 0.0
        self.ticks = self.overruns = self.skipped_ticks = 0
        self.worst_overrun_s = 0.0

    def start(self) -> None:
        """Tick 0 begins now (call again to restart the schedule, keeping the counts)."""
        self._origin = self._time()
        self._next = self._origin + self.period_s

    def wait(self) -> float:
        """Sleep until the next tick's deadline; the slack it had, in seconds (negative: the
        tick overran by that much, and the schedule restarts from now)."""
        if self._origin is None:
            raise RuntimeError("ControlClock.wait() before start()")
        now = self._time()
        slack = self._next - now
        self.ticks += 1
        if slack >= 0:
            self._sleep(slack)
            self._next += self.period_s
            return slack
        self.overruns += 1
        self.worst_overrun_s = max(self.worst_overrun_s, -slack)
        self.skipped_ticks += int(-slack // self.period_s)
        self._next = now + self.period_s
        return slack

    def elapsed_ticks(self) -> float:
        """Wall-clock time since `start`, in control periods."""
        if self._origin is None:
            raise RuntimeError("ControlClock.elapsed_ticks() before start()")
        return (self._time() - self._origin) * self.rate_hz

    def report(self) -> dict[str, float | int]:
        """The counts as a dict (for logs and result files)."""
        return {
            "rate_hz": self.rate_hz,
            "ticks": self.ticks,
            "overruns": self.overruns,
            "skipped_ticks": self.skipped_ticks,
            "worst_overrun_ms": round(1e3 * self.worst_overrun_s, 3),
        }
