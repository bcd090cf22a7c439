"""Thread defaults that hold up when other processes share the cores.

torch's OpenMP threads spin-wait between parallel regions. When a process runs more threads
than there are idle cores, a spinning thread holds a core that the thread it waits for
needs, and a batch-1 forward can slow down by two orders of magnitude
(``docs/results/speed.md``, contention table). Hence:

- `predict` runs with an agent's ``predict_threads`` (default ``"auto"``,
  `predict_threads_for`): torch gets one thread, since a batch-1 chunk of these networks is
  a chain of small kernels that one core runs about as fast as two, one thread has nobody
  to wait for, and torch's threads collapse when other processes share the cores. ONNX
  Runtime, whose session threads are set not to spin-wait (`agents.common.onnx_runtime`),
  gets every core for networks of :data:`LARGE_NETWORK_PARAMS` parameters or more: their
  batch-1 forward streams weights beyond the caches, and each core adds bandwidth.
- `warn_if_oversubscribed` warns once per process when torch's threads plus the load of
  other processes exceed the cores; `learn` calls it before training.
- ``agents`` sets ``OMP_WAIT_POLICY=PASSIVE`` when it is imported before torch and the
  variable is unset (waiting threads sleep instead of spinning; see `agents/__init__.py`).
"""

from __future__ import annotations

import os
import time
import warnings
import weakref
from collections.abc import Iterator
from contextlib import contextmanager

import torch

#: Threads `predict` uses by default: "auto" picks them per network (`predict_threads_for`).
PREDICT_THREADS: int | str | None = "auto"
#: From this many parameters on, "auto" gives ONNX Runtime every core (module docstring).
LARGE_NETWORK_PARAMS = 20_000_000

# The process's CPU time and wall clock at import, to tell its own load from others'.
_START_WALL, _START_CPU = time.monotonic(), time.process_time()
_warned = False
_PARAMETER_COUNTS: weakref.WeakKeyDictionary[torch.nn.Module, int] = weakref.WeakKeyDictionary()


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity, else the machine's count)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def other_load() -> float:
    """The 1-minute load average less this process's own average CPU use since import."""
    if not hasattr(os, "getloadavg"):
        return 0.0
    elapsed = time.monotonic() - _START_WALL
    own = (time.process_time() - _START_CPU) / elapsed if elapsed > 0 else 0.0
    return max(0.0, os.getloadavg()[0] - own)


def warn_if_oversubscribed(threads: int | None = None) -> bool:
    """Warn (once per process) when ``threads`` plus other processes' load exceed the cores.

    Args:
        threads: The torch threads about to be used (default: ``torch.get_num_threads()``).

    Returns:
        Whether the process is oversubscribed now (whether or not it warned this time).
    """
    global _warned
    threads = torch.get_num_threads() if threads is None else threads
    cores = available_cores()
    load = other_load()
    # One thread never waits on another; half a core of slack absorbs short spikes.
    oversubscribed = threads > 1 and load + threads > cores + 0.5
    if oversubscribed and not _warned:
        _warned = True
        warnings.warn(
            f"torch uses {threads} threads on {cores} cores while other processes keep "
            f"{load:.1f} cores busy: OpenMP threads spin-waiting on shared cores can make "
            "every step many times slower. Use torch.set_num_threads(1) (or "
            "OMP_NUM_THREADS=1), or fewer threads than the free cores.",
            RuntimeWarning,
            stacklevel=3,
        )
    return oversubscribed


def parameter_count(model: torch.nn.Module) -> int:
    """``model``'s number of parameters, counted once per module (predict asks every call)."""
    count = _PARAMETER_COUNTS.get(model)
    if count is None:
        count = _PARAMETER_COUNTS[model] = sum(p.numel() for p in model.parameters())
    return count


def predict_threads_for(
    setting: int | str | None, model: torch.nn.Module, onnxruntime: bool = False
) -> int | None:
    """The threads ``setting`` (an agent's ``predict_threads``) gives ``model``'s predict.

    Args:
        setting: A positive thread count, None (the runtime's own setting) or ``"auto"``:
            one thread, except `available_cores` for ONNX Runtime on a network of
            :data:`LARGE_NETWORK_PARAMS` parameters or more.
        model: The network `predict` runs.
        onnxruntime: For an ONNX Runtime session's intra-op threads; False: for torch's
            threads around every predict.

    Raises:
        ValueError: ``setting`` is none of those.
    """
    if setting == "auto":
        if onnxruntime:
            return available_cores() if parameter_count(model) >= LARGE_NETWORK_PARAMS else 1
        return 1
    if setting is None or (
        isinstance(setting, int) and not isinstance(setting, bool) and setting > 0
    ):
        return setting
    raise ValueError(f"predict_threads must be 'auto', None or a positive int, got {setting!r}")


@contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with at most ``n`` torch threads (None: unchanged), then restore."""
    previous = torch.get_num_threads()
    if n is None or n >= previous:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


__all__ = [
    "LARGE_NETWORK_PARAMS",
    "PREDICT_THREADS",
    "available_cores",
    "other_load",
    "parameter_count",
    "predict_threads_for",
    "torch_threads",
    "warn_if_oversubscribed",
]
