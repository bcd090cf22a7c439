"""What the coupling costs: training-step time per coupling, and the assignment solvers.

1. Median wall time per `learn` step of the MlpPolicy (batch 256) with each coupling,
   building batches in the training process (``num_workers=0``) or in one DataLoader
   worker (``num_workers=1``, where the assignment overlaps the optimiser step). Two
   shapes: the 2-D toy (horizon 1) and a push-T-like chunk (horizon 16 x 2-D actions,
   2 frames of a 10-D observation). Ratios are to ``independent`` in the same run.
2. Median time of one exact assignment, scipy's ``linear_sum_assignment`` vs POT's
   ``ot.emd``, for batch sizes 64 / 256 / 1024 and flattened chunk sizes 2 / 32.

Writes docs/results/coupling_overhead.md and .json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from _common import describe_machine, step_times
from scipy.spatial.distance import cdist

from agents import CotAgent
from agents.flow.coupling import solve_assignment

SHAPES = {
    "toy (H=1, A=2, obs 1-D)": dict(
        horizon=1, n_obs_steps=1, n_action_steps=1, obs_dim=1, act_dim=2
    ),
    "chunk (H=16, A=2, 2 x 10-D obs)": dict(
        horizon=16, n_obs_steps=2, n_action_steps=8, obs_dim=10, act_dim=2
    ),
}


def synthetic_episodes(obs_dim: int, act_dim: int, n_episodes: int = 50, length: int = 200):
    rng = np.random.default_rng(0)
    return [
        {
            "observations": rng.standard_normal((length + 1, obs_dim)).astype(np.float32),
            "actions": np.cumsum(rng.standard_normal((length, act_dim)), 0).astype(np.float32),
        }
        for _ in range(n_episodes)
    ]


def coupling_step_times(steps: int, warmup: int) -> list[dict]:
    rows = []
    for shape_name, shape in SHAPES.items():
        data = synthetic_episodes(shape["obs_dim"], shape["act_dim"])
        for workers in (0, 1):
            for coupling in ("independent", "ot", "cot"):
                agent = CotAgent(
                    "MlpPolicy",
                    coupling=coupling,
                    horizon=shape["horizon"],
                    n_obs_steps=shape["n_obs_steps"],
                    n_action_steps=shape["n_action_steps"],
                    batch_size=256,
                    seed=0,
                    verbose=0,
                    device="cpu",
                    num_workers=workers,
                )
                times = step_times(agent, data, warmup, steps - warmup)
                rows.append(
                    {
                        "shape": shape_name,
                        "num_workers": workers,
                        "coupling": coupling,
                        "step_ms": 1e3 * float(np.median(times)),
                    }
                )
                print(rows[-1], flush=True)
    for row in rows:
        base = next(
            r
            for r in rows
            if r["shape"] == row["shape"]
            and r["num_workers"] == row["num_workers"]
            and r["coupling"] == "independent"
        )
        row["ratio_to_independent"] = row["step_ms"] / base["step_ms"]
    return rows


def assignment_times(repeats: int) -> list[dict]:
    rows = []
    rng = np.random.default_rng(0)
    for batch in (64, 256, 1024):
        for dim in (2, 32):
            costs = [
                cdist(
                    rng.standard_normal((batch, dim)),
                    rng.standard_normal((batch, dim)),
                    "sqeuclidean",
                )
                for _ in range(repeats)
            ]
            row = {"batch": batch, "dim": dim}
            for backend in ("scipy", "pot"):
                times = []
                for cost in costs:
                    t0 = time.perf_counter()
                    solve_assignment(cost, backend)
                    times.append(time.perf_counter() - t0)
                row[f"{backend}_ms"] = 1e3 * float(np.median(times))
            rows.append(row)
            print(row, flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--warmup", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--out", type=Path, default=Path("docs/results"))
    parser.add_argument("--note", default="", help="e.g. whether the machine was shared")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    steps = coupling_step_times(args.steps, args.warmup)
    solvers = assignment_times(args.repeats)
    wall = time.perf_counter() - start
    lines = [
        "# Coupling overhead",
        "",
        f"Machine: {describe_machine()}. Date: {time.strftime('%Y-%m-%d')}. "
        f"Wall time: {wall:.0f} s." + (f" {args.note}" if args.note else ""),
        f"Training step: median over steps {args.warmup}..{args.steps} of one `learn` call, "
        "MlpPolicy (width 256, 3 blocks), batch 256, synthetic data (50 episodes x 200 steps). "
        "Produced by `python benchmarks/coupling_overhead.py`.",
        "",
        "| data shape | batches built in | coupling | step (ms) | x independent |",
        "|---|---|---|---|---|",
    ]
    for r in steps:
        where = "trainer" if r["num_workers"] == 0 else "1 DataLoader worker"
        lines.append(
            f"| {r['shape']} | {where} | {r['coupling']} | {r['step_ms']:.2f} | "
            f"{r['ratio_to_independent']:.2f} |"
        )
    lines += [
        "",
        f"Exact assignment of one batch (median of {args.repeats}), squared-Euclidean cost:",
        "",
        "| batch | flattened dim | scipy linear_sum_assignment (ms) | POT ot.emd (ms) |",
        "|---|---|---|---|",
    ]
    for r in solvers:
        lines.append(f"| {r['batch']} | {r['dim']} | {r['scipy_ms']:.2f} | {r['pot_ms']:.2f} |")
    markdown = "\n".join(lines) + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "coupling_overhead.md").write_text(markdown)
    (args.out / "coupling_overhead.json").write_text(
        json.dumps({"steps": steps, "assignment": solvers, "wall_seconds": wall}, indent=1)
    )
    print(markdown)


if __name__ == "__main__":
    main()
