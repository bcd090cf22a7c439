"""One policy call in a background thread, waited on with a deadline, and the errors a
runtime raises when the policy fails or does not answer.

A call that hangs cannot be stopped from Python; it can only be given up. Each call runs in a
daemon thread of its own, so a given-up call never blocks a later call, `close`, or the
interpreter's exit (a ``ThreadPoolExecutor`` joins its threads at exit and would).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

__all__ = ["BackgroundCall", "PolicyCallError", "PolicyTimeoutError"]


class PolicyCallError(RuntimeError):
    """The policy raised while computing a chunk (the original error is its ``__cause__``)."""


class PolicyTimeoutError(TimeoutError):
    """The policy did not deliver a chunk in time, as often as the runtime allows."""


class BackgroundCall:
    """``fn(*args)`` started at once in a daemon thread.

    Attributes:
        started: ``time.perf_counter()`` when the call began, in seconds.
        latency_s: Its wall time once it has finished, else None.
    """

    def __init__(self, fn: Callable[..., Any], *args: Any, name: str = "cot-gym-policy") -> None:
        self._fn, self._args = fn, args
        self._done = threading.Event()
        self._value: Any = None
        self._error: BaseException | None = None
        self.latency_s: float | None = None
        self.started = time.perf_counter()
        threading.Thread(target=self._run, name=name, daemon=True).start()

    def _run(self) -> None:
        try:
            self._value = self._fn(*self._args)
        except BaseException as error:  # handed to the thread that waits
            self._error = error
        finally:
            self.latency_s = time.perf_counter() - self.started
            self._done.set()

    def done(self) -> bool:
        """Whether the call has returned or raised."""
        return self._done.is_set()

    def age(self) -> float:
        """Seconds since the call began."""
        return time.perf_counter() - self.started

    def wait(self, timeout_s: float) -> bool:
        """Wait at most ``timeout_s`` seconds (<= 0: not at all); whether it has finished."""
        return self._done.wait(max(timeout_s, 0.0))

    def result(self) -> Any:
        """The call's return value; re-raises its error. Only once it is `done`."""
        if not self.done():
            raise RuntimeError("result() of a call that has not finished")
        if self._error is not None:
            raise self._error
        return self._value
