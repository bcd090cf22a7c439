"""Trajectory variance: how spread out a set of executed action trajectories is.

TV = mean_i DTW(a_i, b)^2, where b is the DTW barycenter (DBA) of the trajectories a_i and
DTW the dynamic-time-warping distance (square root of the summed squared Euclidean costs
along the best alignment). Trajectories may differ in length. A policy that commits to one
of two routes per episode has a large TV on a bimodal task; one that averages the routes,
or always takes the same one, a small TV.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Sequence

import numpy as np


def normalize_actions(actions: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Min-max scale ``(T, act_dim)`` actions from ``[low, high]`` to ``[-1, 1]`` per dimension.

    Using the action space's bounds (not the data's range) keeps TV comparable across
    methods and runs. Dimensions whose range is not finite and positive are left as is.
    """
    actions = np.asarray(actions, dtype=np.float64)
    low, high = np.broadcast_to(low, actions.shape[-1:]), np.broadcast_to(high, actions.shape[-1:])
    span = high - low
    ok = np.isfinite(span) & (span > 0)
    out = actions.copy()
    out[..., ok] = 2.0 * (actions[..., ok] - low[ok]) / span[ok] - 1.0
    return out


def trajectory_variance(trajectories: Sequence[np.ndarray], max_iter: int = 50) -> float:
    """Mean squared DTW distance of each ``(T_i, d)`` trajectory to their DBA barycenter.

    Uses ``tslearn.barycenters.dtw_barycenter_averaging`` (``max_iter`` iterations, its
    deterministic Euclidean-mean initialisation) and ``tslearn.metrics.dtw``. Needs at least
    two trajectories of at least one step, all with the same ``d`` and finite; 1-D inputs
    are one dimension. Units: squared (normalised) action units.
    """
    series = [np.asarray(t, dtype=np.float64) for t in trajectories]
    series = [s[:, None] if s.ndim == 1 else s for s in series]
    if len(series) < 2:
        raise ValueError(f"trajectory variance needs at least 2 trajectories, got {len(series)}")
    if any(s.ndim != 2 or len(s) == 0 for s in series) or len({s.shape[1] for s in series}) != 1:
        shapes = sorted({s.shape for s in series})
        raise ValueError(
            f"expected non-empty (T_i, d) trajectories with one d, got shapes {shapes}"
        )
    bad = [i for i, s in enumerate(series) if not np.isfinite(s).all()]
    if bad:
        raise ValueError(f"trajectories {bad} hold NaN or infinite actions")
    # Validated first: a bad input fails at once, before tslearn (and numba) load.
    dtw_barycenter_averaging, dtw, to_time_series_dataset = _tslearn()
    barycenter = dtw_barycenter_averaging(to_time_series_dataset(series), max_iter=max_iter)
    return float(np.mean([dtw(s, barycenter) ** 2 for s in series]))


@functools.cache
def _tslearn() -> tuple:
    """tslearn's DBA, DTW and dataset helper, with their numba kernels cached on disk.

    tslearn compiles its kernels without numba's cache, so every process that measures a
    trajectory variance (each ``cot-gym eval``) paid seconds of compilation; with the
    cache on, the first process on a machine compiles and later ones load the result
    (numba keys it on the source files, so a tslearn upgrade recompiles).
    """
    from numba.core.dispatcher import Dispatcher
    from tslearn.barycenters import dtw_barycenter_averaging
    from tslearn.metrics import dtw
    from tslearn.utils import to_time_series_dataset

    # The kernels sit in private modules (tslearn.metrics._dtw, _masks, ...): take every
    # one tslearn has loaded rather than a list that its next release would break.
    kernels = {
        id(value): value
        for name, module in list(sys.modules.items())
        if name.startswith("tslearn.")
        for value in vars(module).values()
        if isinstance(value, Dispatcher)
    }
    closure_cache = _closure_cache_class()
    for kernel in kernels.values():
        if kernel.py_func.__closure__ is None:
            kernel.enable_caching()
        elif closure_cache is not None:
            kernel._cache = closure_cache(kernel.py_func)
    return dtw_barycenter_averaging, dtw, to_time_series_dataset


def _closure_cache_class() -> type | None:
    """numba's on-disk function cache, keyed on a closure's captured kernels by name and
    bytecode; None where numba's cache no longer has the method this overrides.

    Most of tslearn's DTW kernels are closures over other kernels. numba keys a closure's
    cache entry on the pickle of what it captures, and a pickled kernel holds an id drawn
    per process: every process missed the cache, compiled again and wrote one more entry
    beside the others, so the cache folder grew with every evaluation.
    """
    import hashlib

    from numba.core.caching import FunctionCache

    if not callable(getattr(FunctionCache, "_index_key", None)):
        return None

    class ClosureCache(FunctionCache):
        def _index_key(self, sig: object, codegen: object) -> tuple:
            captured = [_fingerprint(cell.cell_contents) for cell in self._py_func.__closure__]
            return (
                sig,
                codegen.magic_tuple(),
                (
                    hashlib.sha256(self._py_func.__code__.co_code).hexdigest(),
                    hashlib.sha256(b"\0".join(captured)).hexdigest(),
                ),
            )

    return ClosureCache


def _fingerprint(value: object) -> bytes:
    """What a closure captures, as bytes that are the same in every process: a kernel by
    its module, name and bytecode (with what it captures in turn), a module by its name."""
    import types

    from numba.core.dispatcher import Dispatcher
    from numba.core.serialize import dumps

    if isinstance(value, Dispatcher):
        func = value.py_func
        inner = [_fingerprint(cell.cell_contents) for cell in func.__closure__ or ()]
        code = func.__code__
        parts = [func.__module__, func.__qualname__, code.co_code.hex(), repr(code.co_consts)]
        return "|".join(parts).encode() + b"(" + b",".join(inner) + b")"
    if isinstance(value, types.ModuleType):
        return f"module {value.__name__}".encode()
    return dumps(value)
