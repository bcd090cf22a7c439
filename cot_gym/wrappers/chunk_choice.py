"""Choosing one chunk among candidates drawn for the same request (``best_of_n``, ``bid``).

Bidirectional Decoding (BID; Liu, Hamid et al. 2024) samples several chunks per request and
keeps one by two criteria:

- **backward coherence**: close to what the robot is executing, the weighted squared
  distance to the request's target rows (`cot_gym.wrappers.async_chunk`'s ``_target``:
  executed and executing rows frozen, the old chunk's overlap softly);
- **forward contrast**: close to the other samples of the trained ("strong") policy, which
  concentrate on its main mode, and far from the samples of a weak policy (an early
  checkpoint of the same training), which a good plan should not resemble.

``best_of_n`` is backward coherence alone; ``bid`` is both: the half of the candidates most
coherent with the target, then among them the one whose mean distance to its ``k`` nearest
fellow candidates, less its mean distance to its ``k`` nearest weak samples (kept by the same
backward rule), is least, ``k`` being half the kept candidates. Without a weak policy the
negative term is left out. Chunks are ``(horizon, act_dim)`` arrays in action units.
"""

from __future__ import annotations

import numpy as np

__all__ = ["backward_costs", "bidirectional_choice", "closest_to_target"]


def backward_costs(candidates: np.ndarray, target: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted squared distance ``(N,)`` of candidates ``(N, H, A)`` to ``target`` ``(H, A)``,
    row ``j`` weighted by ``weights[j]``."""
    return (weights[None, :, None] * (candidates - target[None]) ** 2).sum(axis=(1, 2))


def closest_to_target(
    candidates: np.ndarray, target: np.ndarray | None, weights: np.ndarray | None
) -> int:
    """``best_of_n``: the index of the most coherent candidate (the first without a target)."""
    if target is None:
        return 0
    return int(np.argmin(backward_costs(candidates, target, weights)))


def _mean_nearest(distances: np.ndarray, k: int, skip_self: bool) -> np.ndarray:
    """Per row of a distance matrix, the mean of its ``k`` smallest entries (after its zero
    self-distance where ``skip_self``)."""
    ordered = np.sort(distances, axis=1)
    start = 1 if skip_self else 0
    return ordered[:, start : start + k].mean(axis=1)


def bidirectional_choice(
    candidates: np.ndarray,
    target: np.ndarray | None,
    weights: np.ndarray | None,
    negatives: np.ndarray | None = None,
) -> int:
    """``bid``: the index in ``candidates`` ``(N, H, A)`` of the chunk BID keeps (module
    docstring); ``negatives`` ``(M, H, A)`` are the weak policy's samples for the same request,
    or None. An episode's first request (no target) skips the backward step."""
    if negatives is not None and negatives.shape[1:] != candidates.shape[1:]:
        raise ValueError(
            f"the weak policy's chunks must have the policy's shape (horizon, act_dim): got "
            f"{negatives.shape[1:]}, the policy's {candidates.shape[1:]}"
        )
    n = len(candidates)
    kept = np.arange(n)
    if target is not None and n > 1:
        kept = np.argsort(backward_costs(candidates, target, weights), kind="stable")[
            : (n + 1) // 2
        ]
        if negatives is not None and len(negatives) > 1:
            order = np.argsort(backward_costs(negatives, target, weights), kind="stable")
            negatives = negatives[order[: (len(negatives) + 1) // 2]]
    if len(kept) == 1:
        return int(kept[0])
    flat = candidates[kept].reshape(len(kept), -1)
    k = max(1, len(kept) // 2)
    positive = np.linalg.norm(flat[:, None] - flat[None], axis=-1)
    forward = _mean_nearest(positive, k, skip_self=True)
    if negatives is not None and len(negatives):
        weak = negatives.reshape(len(negatives), -1)
        negative = np.linalg.norm(flat[:, None] - weak[None], axis=-1)
        forward = forward - _mean_nearest(negative, min(k, len(weak)), skip_self=False)
    return int(kept[int(np.argmin(forward))])
