"""Paper Table 5 on our implementation: W2^2 of 2-D moons and 1-D fork samples vs NFE.

Data protocol (the paper's is not public; absolute values depend on the data's spread):

- **moons** — ``sklearn.datasets.make_moons(noise=0.05)``: 2-D actions, the condition is
  the moon label (0 or 1) as a 1-D observation. 20,000 training rows.
- **fork** — condition ``c ~ U(0, 1)`` (1-D observation), 1-D action
  ``x = s * m(c) + 0.1 * eps`` with ``s = +-1`` equiprobable, ``m(c) = 2 * max(0, c - 0.2)``,
  ``eps ~ N(0, 1)``: one branch up to c = 0.2, then two that split linearly. 20,000 rows.

Every method trains the same MlpPolicy (residual MLP, width 256, 3 blocks) through
`CotAgent` on identical data with identical budget (AdamW, lr 1e-3, batch 256, EMA), as one
episode of independent rows (horizon 1, one observation). COT uses K = 64 K-means clusters
and the adaptive gamma. W2^2 per condition: ``ot.emd2`` with squared Euclidean cost between
N generated samples and N fresh samples of the true conditional (N = 2,000), averaged over
conditions {0, 1} (moons) and {0.1, 0.3, 0.5, 0.7, 0.9} (fork).

Run ``python benchmarks/toy.py`` (full: 3 seeds; writes docs/results/toy.md and toy.json) or
``--quick`` (1 seed, smaller budget). Both exit 1 if COT is not below I-CFM and OT-CFM at
NFE 1 and 2 for every seed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from _common import describe_machine
from sklearn.datasets import make_moons

from agents import CotAgent
from cot_gym.moons import w2_squared

METHODS = {"I-CFM": "independent", "OT-CFM": "ot", "COT": "cot"}
SOLVERS = [
    ("euler", 1),
    ("euler", 2),
    ("euler", 4),
    ("midpoint", 2),
    ("midpoint", 4),
    ("dopri5", None),
]
QUICK_SOLVERS = [("euler", 1), ("euler", 2), ("midpoint", 2)]
PAPER = {  # Table 5: (moons, fork) at NFE 1 and 2, for I-CFM / OT-CFM / COT.
    ("moons", 1): (1.490, 0.777, 0.345),
    ("moons", 2): (1.094, 0.709, 0.322),
    ("fork", 1): (1.134, 2.678, 0.349),
    ("fork", 2): (0.575, 0.992, 0.125),
}


@dataclass(frozen=True)
class Task:
    name: str
    conditions: tuple[float, ...]

    def sample(self, n: int, rng: np.random.Generator, cond: float | None = None):
        """``(observations (n, 1), actions (n, D))``; ``cond`` fixes the condition."""
        if self.name == "moons":
            if cond is None:
                x, y = make_moons(n, noise=0.05, random_state=int(rng.integers(2**31)))
                return y[:, None].astype(np.float32), x.astype(np.float32)
            x, y = make_moons(2 * n + 2, noise=0.05, random_state=int(rng.integers(2**31)))
            x = x[y == int(cond)][:n]
            return np.full((n, 1), cond, np.float32), x.astype(np.float32)
        c = rng.random(n) if cond is None else np.full(n, cond)
        sign = rng.choice([-1.0, 1.0], n)
        x = sign * 2.0 * np.maximum(0.0, c - 0.2) + 0.1 * rng.standard_normal(n)
        return c[:, None].astype(np.float32), x[:, None].astype(np.float32)


TASKS = [Task("moons", (0.0, 1.0)), Task("fork", (0.1, 0.3, 0.5, 0.7, 0.9))]


def evaluate(agent: CotAgent, task: Task, solvers, n_eval: int, seed: int) -> dict[str, float]:
    rng = np.random.default_rng(10_000 + seed)
    refs = {c: task.sample(n_eval, rng, c) for c in task.conditions}
    scores = {}
    for solver, nfe in solvers:
        agent.solver, agent.nfe = solver, nfe
        per_condition, spent = [], []
        for _c, (obs, reference) in refs.items():
            generated, _ = agent.predict(obs)
            per_condition.append(w2_squared(generated, reference))
            spent.append(agent.last_nfe)
        label = f"{solver}-{nfe}" if nfe else "dopri5"
        scores[label] = float(np.mean(per_condition))
        scores[f"{label}:nfe"] = float(np.mean(spent))
    return scores


def sampling_floor(task: Task, n_eval: int, seed: int) -> float:
    """W2^2 between two independent n_eval-sample sets of each true conditional (averaged):
    what a perfect sampler would score, given the finite sample size."""
    rng = np.random.default_rng(20_000 + seed)
    return float(
        np.mean(
            [
                w2_squared(task.sample(n_eval, rng, c)[1], task.sample(n_eval, rng, c)[1])
                for c in task.conditions
            ]
        )
    )


def run(args: argparse.Namespace) -> dict:
    solvers = QUICK_SOLVERS if args.quick else SOLVERS
    results: dict = {"tasks": {}, "config": vars(args).copy()}
    start = time.perf_counter()
    for task in TASKS:
        per_method: dict[str, list[dict[str, float]]] = {m: [] for m in METHODS}
        for seed in range(args.seeds):
            obs, actions = task.sample(args.n_train, np.random.default_rng(seed))
            episode = {"observations": obs, "actions": actions}
            for method, coupling in METHODS.items():
                t0 = time.perf_counter()
                agent = CotAgent(
                    "MlpPolicy",
                    coupling=coupling,
                    n_clusters=64,
                    horizon=1,
                    n_obs_steps=1,
                    n_action_steps=1,
                    batch_size=256,
                    learning_rate=1e-3,
                    lr_warmup_steps=100,
                    policy_kwargs={"hidden_dim": 256, "n_blocks": 3},
                    seed=seed,
                    verbose=0,
                    device="cpu",
                    num_workers=args.num_workers,
                )
                agent.learn([episode], n_steps=args.steps, progress_bar=False)
                train_s = time.perf_counter() - t0
                scores = evaluate(agent, task, solvers, args.n_eval, seed)
                scores["train_seconds"] = train_s
                per_method[method].append(scores)
                print(
                    f"{task.name} seed {seed} {method:7s} train {train_s:5.1f}s  "
                    + "  ".join(
                        f"{k}={v:.3f}" for k, v in scores.items() if ":" not in k and k[0] != "t"
                    ),
                    flush=True,
                )
        results["tasks"][task.name] = per_method
    results["floor"] = {
        task.name: [sampling_floor(task, args.n_eval, seed) for seed in range(args.seeds)]
        for task in TASKS
    }
    results["wall_seconds"] = time.perf_counter() - start
    return results


def summary(results: dict) -> dict[str, dict[str, dict[str, tuple[float, float]]]]:
    """task -> method -> solver -> (mean, std) over seeds."""
    out: dict = {}
    for task, methods in results["tasks"].items():
        out[task] = {}
        for method, runs in methods.items():
            keys = [k for k in runs[0] if ":" not in k and k != "train_seconds"]
            out[task][method] = {
                k: (float(np.mean([r[k] for r in runs])), float(np.std([r[k] for r in runs])))
                for k in keys
            }
    return out


def check(results: dict) -> tuple[list[str], list[str]]:
    """``(ordering violations, adaptive-target misses)``; both empty when everything holds.

    Ordering (required): COT below I-CFM and OT-CFM at Euler 1, Euler 2 and midpoint 2, for
    every seed. Target (reported): COT at midpoint 2 within 2x of I-CFM with dopri5.
    """
    ordering, target = [], []
    for task, methods in results["tasks"].items():
        for seed in range(len(methods["COT"])):
            for label in ("euler-1", "euler-2", "midpoint-2"):
                cot = methods["COT"][seed][label]
                for other in ("I-CFM", "OT-CFM"):
                    if not cot < methods[other][seed][label]:
                        ordering.append(
                            f"{task} seed {seed} {label}: COT {cot:.3f} >= "
                            f"{other} {methods[other][seed][label]:.3f}"
                        )
            if "dopri5" in methods["I-CFM"][seed]:
                cot2, ref = methods["COT"][seed]["midpoint-2"], methods["I-CFM"][seed]["dopri5"]
                if not cot2 < 2 * ref:
                    target.append(
                        f"{task} seed {seed}: COT midpoint-2 {cot2:.4f} vs I-CFM dopri5 {ref:.4f}"
                    )
    return ordering, target


def to_markdown(results: dict) -> str:
    table = summary(results)
    cfg = results["config"]
    solvers = list(next(iter(table["moons"].values())))
    lines = [
        "# Toy benchmark: paper Table 5 (W2^2, lower is better)",
        "",
        f"Machine: {describe_machine()}. Date: {time.strftime('%Y-%m-%d')}. "
        f"Wall time: {results['wall_seconds'] / 60:.1f} min. {cfg.get('note') or ''}".rstrip(),
        f"Budget per method and seed: {cfg['steps']} AdamW steps, batch 256, lr 1e-3, "
        f"MlpPolicy (width 256, 3 residual blocks), EMA; {cfg['n_train']} training rows; "
        f"{cfg['seeds']} seed(s), mean ± std; W2^2 on {cfg['n_eval']} vs {cfg['n_eval']} samples "
        "per condition (`ot.emd2`, squared Euclidean), averaged over conditions.",
        "Data: moons = `make_moons(noise=0.05)` with the moon label as condition; fork = "
        "c ~ U(0,1), x = ±2·max(0, c−0.2) + 0.1·N(0,1), evaluated at c ∈ {0.1, 0.3, 0.5, 0.7, "
        "0.9}. COT: K = 64 K-means clusters, adaptive gamma. Produced by `python "
        "benchmarks/toy.py`.",
        "",
    ]
    for task, methods in table.items():
        lines += [
            f"## {task}",
            "",
            "| method | " + " | ".join(solvers) + " |",
            "|---|" + "---|" * len(solvers),
        ]
        for method, scores in methods.items():
            cells = [f"{scores[s][0]:.3f} ± {scores[s][1]:.3f}" for s in solvers]
            lines.append(f"| {method} | " + " | ".join(cells) + " |")
        lines.append("")
        floor = results["floor"][task]
        lines.append(
            f"Sampling floor (two independent sets of true samples): {np.mean(floor):.4f} ± "
            f"{np.std(floor):.4f}."
        )
        nfe = results["tasks"][task]["I-CFM"][0].get("dopri5:nfe")
        if nfe:
            lines.append(f"dopri5 (rtol = atol = 1e-5) spent {nfe:.0f} NFE on average (I-CFM).")
        ratio1 = methods["COT"]["euler-1"][0] / methods["I-CFM"]["euler-1"][0]
        lines += [
            f"COT / I-CFM at NFE 1 (Euler): **{ratio1:.3f}** (paper: "
            f"{PAPER[(task, 1)][2] / PAPER[(task, 1)][0]:.2f}).",
            "",
            "Paper (NFE 1 / NFE 2): "
            + ", ".join(
                f"{m} {PAPER[(task, 1)][k]:.3f} / {PAPER[(task, 2)][k]:.3f}"
                for k, m in enumerate(METHODS)
            )
            + ".",
            "",
        ]
    ordering, target = check(results)
    lines += [
        "Checks:",
        "",
        "- COT below I-CFM and OT-CFM at Euler 1, Euler 2 and midpoint 2, every seed: "
        + ("**holds**." if not ordering else "**fails**: " + "; ".join(ordering)),
    ]
    if any("dopri5" in m["I-CFM"][0] for m in results["tasks"].values()):
        lines.append(
            "- COT midpoint 2 within 2x of I-CFM dopri5 (target): "
            + ("**met**." if not target else "**not met** for " + "; ".join(target))
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="1 seed, small budget (CI)")
    parser.add_argument("--seeds", type=int, default=None)
    parser.add_argument("--steps", type=int, default=None, help="training steps per method")
    parser.add_argument("--n-train", type=int, default=20_000)
    parser.add_argument("--n-eval", type=int, default=None)
    parser.add_argument(
        "--num-workers",
        type=int,
        default=0,
        help="DataLoader workers building batches (0: in the trainer)",
    )
    parser.add_argument(
        "--threads", type=int, default=1, help="torch threads (a small MLP gains nothing from more)"
    )
    parser.add_argument("--out", type=Path, default=Path("docs/results"))
    parser.add_argument("--note", default="", help="a remark for the table, e.g. a shared machine")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    args.seeds = args.seeds or (1 if args.quick else 3)
    args.steps = args.steps or (800 if args.quick else 3000)
    args.n_eval = args.n_eval or (500 if args.quick else 2000)
    results = run(args)
    results["config"]["out"] = str(args.out)
    ordering, target = check(results)
    results["ordering_failures"], results["target_misses"] = ordering, target
    args.out.mkdir(parents=True, exist_ok=True)
    name = "toy_quick" if args.quick else "toy"
    markdown = to_markdown(results)
    (args.out / f"{name}.md").write_text(markdown)
    (args.out / f"{name}.json").write_text(json.dumps(results, indent=1))
    print(markdown)
    return 1 if ordering else 0


if __name__ == "__main__":
    sys.exit(main())
