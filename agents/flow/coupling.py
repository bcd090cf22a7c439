"""Minibatch couplings: which noise sample each target action is trained against.

Every coupling gives the noise batch *reordered*, so that row ``j`` of the result is the
noise paired with target ``j``; observations and targets never move, and a coupling is
always a permutation (no duplicated or dropped pairs, unlike sampling from the OT plan).

- ``IndependentCoupling`` (I-CFM): the identity; noise and target are independent.
- ``OTCoupling`` (OT-CFM): the exact assignment minimising ``sum_i ||x0_i - x1_pi(i)||^2``.
- ``ConditionalOTCoupling`` (COT-CFM): the noise side gets a random permutation of the
  batch's conditions, ``c0 = c1[randperm(B)]``, and the assignment minimises
  ``||x0_i - x1_j||^2 + gamma^2 ||c0_i - c1_j||^2``. ``gamma = 0`` is OT-CFM; as
  ``gamma -> inf`` noise is only paired with targets of the same condition.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar, Literal

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

AssignmentBackend = Literal["scipy", "pot"]
#: Ratio of the condition term to the spatial term beyond which float64 can no longer resolve
#: spatial costs next to condition costs; past it the exact gamma -> inf limit is solved.
_MAX_TERM_RATIO = 1e12


def solve_assignment(cost: np.ndarray, backend: AssignmentBackend = "scipy") -> np.ndarray:
    """Exact OT between two uniform batches of size B with cost ``(B, B)``.

    Returns ``col`` with noise ``i`` assigned to target ``col[i]`` (a permutation).
    """
    if backend == "scipy":
        return linear_sum_assignment(cost)[1]
    if backend == "pot":
        import ot

        n = cost.shape[0]
        weights = np.full(n, 1.0 / n)
        plan = ot.emd(weights, weights, np.ascontiguousarray(cost, dtype=np.float64))
        col = plan.argmax(axis=1)
        # A degenerate cost (exact ties) can yield a fractional plan; fall back to a vertex.
        if np.unique(col).size == n:
            return col
        return linear_sum_assignment(cost)[1]
    raise ValueError(f"unknown assignment backend {backend!r}; expected 'scipy' or 'pot'")


def _noise_index(col: np.ndarray) -> np.ndarray:
    """Invert an assignment (noise ``i`` -> target ``col[i]``) into target -> noise."""
    index = np.empty_like(col)
    index[col] = np.arange(len(col))
    return index


def _flat(x: np.ndarray) -> np.ndarray:
    return x.reshape(x.shape[0], -1).astype(np.float64, copy=False)


class Coupling(ABC):
    """Pairs a batch of noise ``x0`` with a batch of targets ``x1`` (same shape ``(B, ...)``).

    Args of `pair` / `couple`:
        x0: noise, ``(B, ...)``.
        x1: targets (normalised action chunks), same shape as ``x0``.
        cond: ``(B, C)`` condition of each target (only COT reads it).
        rng: randomness for the condition permutation (only COT uses it).
    """

    name: ClassVar[str]

    @abstractmethod
    def pair(
        self,
        x0: np.ndarray,
        x1: np.ndarray,
        cond: np.ndarray | None = None,
        rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """``noise_index`` (a permutation of ``range(B)``): target ``j`` trains on
        ``x0[noise_index[j]]``."""

    def couple(
        self,
        x0: np.ndarray,
        x1: np.ndarray,
        cond: np.ndarray | None = None,
        rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """``x0`` reordered so that row ``j`` is the noise paired with ``x1[j]``."""
        return x0[self.pair(x0, x1, cond, rng)]

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class IndependentCoupling(Coupling):
    name = "independent"

    def pair(self, x0, x1, cond=None, rng=None):
        _check_pair(x0, x1)
        return np.arange(len(x1))


class OTCoupling(Coupling):
    name = "ot"

    def __init__(self, backend: AssignmentBackend = "scipy") -> None:
        self.backend = backend

    def pair(self, x0, x1, cond=None, rng=None):
        _check_pair(x0, x1)
        cost = cdist(_flat(x0), _flat(x1), "sqeuclidean")
        return _noise_index(solve_assignment(cost, self.backend))


class ConditionalOTCoupling(Coupling):
    """COT: OT on ``||x0_i - x1_j||^2 + gamma^2 ||c0_i - c1_j||^2`` with ``c0`` permuted ``c1``.

    Args:
        gamma: the condition weight: a number >= 0, ``float("inf")`` (exact conditional OT:
            only equal conditions pair), or ``"adaptive"``, the official code's per-batch
            ``10 * mean_ij ||x0_i - x1_j|| / mean_ij ||c0_i - c1_j||`` (0 when all
            conditions in the batch are equal, which is then plain OT).
        backend: assignment solver, ``"scipy"`` or ``"pot"``.
    """

    name = "cot"

    def __init__(
        self, gamma: float | Literal["adaptive"] = "adaptive", backend: AssignmentBackend = "scipy"
    ) -> None:
        if gamma != "adaptive" and not (isinstance(gamma, (int, float)) and gamma >= 0):
            raise ValueError(f"gamma must be 'adaptive' or a number >= 0, got {gamma!r}")
        self.gamma = gamma
        self.backend = backend

    def __repr__(self) -> str:
        return f"ConditionalOTCoupling(gamma={self.gamma!r})"

    def pair(self, x0, x1, cond=None, rng=None):
        return self.pair_with_conditions(x0, x1, cond, rng)[0]

    def pair_with_conditions(
        self,
        x0: np.ndarray,
        x1: np.ndarray,
        cond: np.ndarray | None,
        rng: np.random.Generator | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(noise_index, cond0)``: the pairing and the condition drawn for each noise row."""
        _check_pair(x0, x1)
        if cond is None:
            raise ValueError("the COT coupling needs the targets' conditions, got cond=None")
        cond = _flat(np.asarray(cond))
        if cond.shape[0] != x1.shape[0]:
            raise ValueError(f"cond has {cond.shape[0]} rows for a batch of {x1.shape[0]}")
        rng = rng if rng is not None else np.random.default_rng()
        cond0 = cond[rng.permutation(len(cond))]
        spatial = cdist(_flat(x0), _flat(x1), "sqeuclidean")
        condition = cdist(cond0, cond, "sqeuclidean")
        gamma = self.resolve_gamma(spatial, condition)
        spatial_scale = max(spatial.mean(), np.finfo(np.float64).tiny)
        ratio = gamma**2 * condition.mean() / spatial_scale
        if np.isinf(gamma) or ratio > _MAX_TERM_RATIO:
            col = _blockwise_assignment(spatial, cond0, cond, self.backend)
        else:
            # Both terms scaled by one constant: the optimum is unchanged, the values stay O(1).
            cost = (spatial + gamma**2 * condition) / (spatial_scale * (1.0 + ratio))
            col = solve_assignment(cost, self.backend)
        return _noise_index(col), cond0

    def resolve_gamma(self, spatial: np.ndarray, condition: np.ndarray) -> float:
        """The gamma used for a batch, given its squared spatial and condition distances."""
        if self.gamma != "adaptive":
            return float(self.gamma)
        return adaptive_gamma(spatial, condition)


def adaptive_gamma(spatial_sq: np.ndarray, condition_sq: np.ndarray) -> float:
    """``10 * mean ||x0_i - x1_j|| / mean ||c0_i - c1_j||`` from squared distance matrices."""
    denominator = np.sqrt(condition_sq).mean()
    if denominator <= 0.0:
        return 0.0
    return float(10.0 * np.sqrt(spatial_sq).mean() / denominator)


def _blockwise_assignment(
    spatial: np.ndarray, cond0: np.ndarray, cond1: np.ndarray, backend: AssignmentBackend
) -> np.ndarray:
    """The gamma -> inf limit: pair equal conditions only, spatial OT within each group.

    ``cond0`` is a permutation of ``cond1``, so every group has as many noise rows as targets.
    """
    groups, inverse = np.unique(np.concatenate([cond0, cond1]), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    g0, g1 = inverse[: len(cond0)], inverse[len(cond0) :]
    col = np.empty(len(cond0), dtype=np.int64)
    for g in range(len(groups)):
        rows, cols = np.flatnonzero(g0 == g), np.flatnonzero(g1 == g)
        col[rows] = cols[solve_assignment(spatial[np.ix_(rows, cols)], backend)]
    return col


def _check_pair(x0: np.ndarray, x1: np.ndarray) -> None:
    if x0.shape != x1.shape:
        raise ValueError(f"noise {x0.shape} and targets {x1.shape} must have the same shape")


COUPLINGS: dict[str, type[Coupling]] = {
    cls.name: cls for cls in (IndependentCoupling, OTCoupling, ConditionalOTCoupling)
}


def make_coupling(
    name: str, gamma: float | Literal["adaptive"] = "adaptive", backend: AssignmentBackend = "scipy"
) -> Coupling:
    """Build a coupling by name: ``"independent"``, ``"ot"`` or ``"cot"``."""
    if name == "independent":
        return IndependentCoupling()
    if name == "ot":
        return OTCoupling(backend)
    if name == "cot":
        return ConditionalOTCoupling(gamma, backend)
    raise ValueError(f"unknown coupling {name!r}; expected one of {sorted(COUPLINGS)}")
