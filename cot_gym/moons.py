"""Where the coupling decides, in a minute: conditioned two moons at one and two steps.

The quickstart's first stage. The condition is the moon label (0 upper, 1 lower), the
"action" a 2-D point of that moon (``sklearn.datasets.make_moons``, noise 0.05). The same
`CotAgent` network is trained with the independent (CFM), OT and COT couplings on the same
rows, then sampled at Euler NFE 1 and midpoint NFE 2 for each condition and scored by
W2^2 (exact, ``ot.emd2`` on squared Euclidean costs) against fresh samples of that moon,
averaged over the two conditions: lower is better. At one step CFM lands between the
moons (the average of its crossing paths) and OT-CFM partly on the wrong moon (its pairs
ignore the condition); COT's pairs respect both. This is the protocol of the moons rows of
``benchmarks/toy.py`` (``docs/results/toy.md``) at that script's quick budget.

>>> from cot_gym.moons import run_moons
>>> scores = run_moons(steps=800)   # {"CFM": {"euler-1": ..., "midpoint-2": ...}, ...}
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from agents import CotAgent

__all__ = ["METHODS", "SAMPLERS", "run_moons", "sample_moons", "w2_squared"]

#: Method label -> `CotAgent` coupling, in table order.
METHODS = {"CFM": "independent", "OT-CFM": "ot", "COT": "cot"}
#: ``(solver, nfe)`` pairs each method is scored at.
SAMPLERS = [("euler", 1), ("midpoint", 2)]


def sample_moons(
    n: int, rng: np.random.Generator, label: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``(labels (n, 1) float32, points (n, 2) float32)``; ``label`` keeps one moon only."""
    from sklearn.datasets import make_moons

    if label is None:
        points, labels = make_moons(n, noise=0.05, random_state=int(rng.integers(2**31)))
    else:
        points, labels = make_moons(2 * n + 2, noise=0.05, random_state=int(rng.integers(2**31)))
        points, labels = points[labels == label][:n], labels[labels == label][:n]
    return labels[:, None].astype(np.float32), points.astype(np.float32)


def w2_squared(a: np.ndarray, b: np.ndarray) -> float:
    """Exact squared 2-Wasserstein distance between two equally weighted point sets."""
    import ot

    weights_a, weights_b = np.full(len(a), 1 / len(a)), np.full(len(b), 1 / len(b))
    return float(ot.emd2(weights_a, weights_b, ot.dist(a, b), numItermax=10_000_000))


def moons_w2(agent: CotAgent, n_eval: int, seed: int) -> dict[str, float]:
    """W2^2 of ``agent``'s samples per :data:`SAMPLERS` label, averaged over both moons."""
    rng = np.random.default_rng(10_000 + seed)
    references = {label: sample_moons(n_eval, rng, label) for label in (0, 1)}
    scores = {}
    for solver, nfe in SAMPLERS:
        agent.solver, agent.nfe = solver, nfe
        per_moon = []
        for labels, reference in references.values():
            generated, _ = agent.predict(labels)
            per_moon.append(w2_squared(generated, reference))
        scores[f"{solver}-{nfe}"] = float(np.mean(per_moon))
    return scores


def run_moons(
    steps: int = 800, n_train: int = 20_000, n_eval: int = 500, seed: int = 0
) -> dict[str, dict[str, float]]:
    """Train each of :data:`METHODS` for ``steps`` and score it; ``{method: {sampler: W2^2}}``.

    Every method gets the same rows, network (`MlpPolicy`, width 256, 3 blocks), seed and
    budget (batch 256, lr 1e-3; COT with K = 64 clusters and the adaptive gamma).
    """
    from agents import CotAgent

    labels, points = sample_moons(n_train, np.random.default_rng(seed))
    episode = {"observations": labels, "actions": points}
    scores = {}
    for method, coupling in METHODS.items():
        agent = CotAgent("MlpPolicy", coupling=coupling, horizon=1, n_obs_steps=1,
                         n_action_steps=1, batch_size=256, learning_rate=1e-3, seed=seed,
                         device="cpu", verbose=0)  # fmt: skip
        agent.learn([episode], steps, progress_bar=False)
        scores[method] = moons_w2(agent, n_eval, seed)
    return scores


def moons_table(scores: dict[str, dict[str, float]]) -> str:
    """A plain-text table of :func:`run_moons`' scores, one row per method."""
    labels = [f"{solver}-{nfe}" for solver, nfe in SAMPLERS]
    header = "method    " + "".join(f"{'W2^2 ' + label:>18}" for label in labels)
    rows = [header, "-" * len(header)]
    for method, by_sampler in scores.items():
        rows.append(f"{method:<10}" + "".join(f"{by_sampler[label]:>18.3f}" for label in labels))
    return "\n".join(rows)
