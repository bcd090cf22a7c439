"""Where multimodality decides: route shares and success on PointMaze Medium at NFE 1 and 2.

From cell (1, 1) to (6, 3) the Medium maze has two shortest routes of equal length, west of
the central wall island (through cells (5, 1) and (6, 1)) and east of it (through (4, 4)
and (5, 4)); the expert takes each with its share of the shortest paths. CFM, OT-CFM and
COT train the same network on the same demos with the same budget; each is rolled out on
the same held-out seeds at Euler NFE 1 and midpoint NFE 2 with fresh noise per chunk, and
every episode is labelled by the route its ball took (``west``, ``east`` or ``neither``).
Reported per method and sampler: success rate, the share of each route (against the
demos'), and the trajectory variance of the executed actions.

Writes ``docs/results/maze_routes.md``, a JSON twin and a PNG of the ball paths at NFE 1.

    python benchmarks/maze_routes.py                 # 100 demos, 8,000 steps per method
    python benchmarks/maze_routes.py --quick         # minutes, for CI
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _common import describe_machine

from agents import CotAgent
from cot_gym.tasks import get_task
from cot_gym.train import ensure_dataset
from cot_gym.trajectory_variance import normalize_actions, trajectory_variance

TASK = "pointmaze-medium"
METHODS = {"CFM": "independent", "OT-CFM": "ot", "COT": "cot"}
SAMPLERS = [("euler", 1), ("midpoint", 2)]
WEST, EAST = {(5, 1), (6, 1)}, {(4, 4), (5, 4)}
EVAL_SEED = 100_000


def route_of(cells: set[tuple[int, int]]) -> str:
    """The route an episode took, from the maze cells its ball visited."""
    west, east = bool(cells & WEST), bool(cells & EAST)
    return "west" if west and not east else "east" if east and not west else "neither"


def rollout(agent: CotAgent, seeds: range) -> list[dict[str, Any]]:
    """One episode per seed; the agent keeps its own obs history and action queue."""
    env = get_task(TASK).make_env("state")
    maze = env.unwrapped.maze
    episodes = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        state, start, done = None, True, False
        xy, actions, success = [obs[:2].copy()], [], False
        while not done:
            action, state = agent.predict(obs, state, episode_start=np.array([start]))
            start = False
            obs, _, terminated, truncated, info = env.step(action)
            xy.append(obs[:2].copy())
            actions.append(action)
            success = success or bool(info.get("success", False))
            done = terminated or truncated
        cells = {tuple(int(v) for v in maze.cell_xy_to_rowcol(p)) for p in xy}
        episodes.append(
            {"seed": seed, "success": success, "route": route_of(cells),
             "xy": np.array(xy), "actions": np.array(actions)}
        )  # fmt: skip
    env.close()
    return episodes


def demo_routes(dataset: Path) -> dict[str, float]:
    import minari

    env = get_task(TASK).make_env("state")
    maze = env.unwrapped.maze
    routes = []
    for ep in minari.MinariDataset(dataset / "data").iterate_episodes():
        cells = {tuple(int(v) for v in maze.cell_xy_to_rowcol(p)) for p in ep.observations[:, :2]}
        routes.append(route_of(cells))
    env.close()
    return {r: routes.count(r) / len(routes) for r in ("west", "east", "neither")}


def summarise(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    routes = [e["route"] for e in episodes]
    trajectories = [normalize_actions(e["actions"], -1.0, 1.0) for e in episodes]
    return {
        "success": float(np.mean([e["success"] for e in episodes])),
        "shares": {r: routes.count(r) / len(routes) for r in ("west", "east", "neither")},
        "trajectory_variance": trajectory_variance(trajectories, 50),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100, help="expert demos")
    parser.add_argument("--steps", type=int, default=8000)
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="tiny budget (CI)")
    parser.add_argument("--out", default="runs/maze_routes")
    parser.add_argument("--results", default="docs/results")
    args = parser.parse_args(argv)
    if args.quick:
        args.episodes, args.steps, args.eval_episodes = 10, 200, 4
    torch.set_num_threads(1)
    start = time.perf_counter()
    dataset = ensure_dataset(
        TASK, "state", dataset_id=f"cot_gym/{TASK}-state-n{args.episodes}-v0",
        episodes=args.episodes, root=Path(args.out) / "datasets", progress=False,
    )  # fmt: skip
    results: dict[str, Any] = {"demos": demo_routes(dataset), "methods": {}}
    paths: dict[str, list[np.ndarray]] = {}
    seeds = range(EVAL_SEED, EVAL_SEED + args.eval_episodes)
    for method, coupling in METHODS.items():
        agent = CotAgent("MlpPolicy", coupling=coupling, learning_rate=1e-3, device="cpu",
                         seed=args.seed, verbose=0)  # fmt: skip
        agent.learn(dataset, args.steps, progress_bar=False)
        for solver, nfe in SAMPLERS:
            agent.solver, agent.nfe = solver, nfe
            episodes = rollout(agent, seeds)
            results["methods"][f"{method} {solver}-{nfe}"] = summarise(episodes)
            if nfe == 1:
                paths[method] = [e["xy"] for e in episodes]
            print(method, solver, nfe, results["methods"][f"{method} {solver}-{nfe}"], flush=True)
    results["config"] = {**vars(args), "machine": describe_machine(),
                         "wall_s": time.perf_counter() - start,
                         "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}  # fmt: skip
    out = Path(args.results)
    out.mkdir(parents=True, exist_ok=True)
    stem = "maze_routes_quick" if args.quick else "maze_routes"
    (out / f"{stem}.json").write_text(json.dumps(results, indent=2) + "\n")
    write_markdown(results, out / f"{stem}.md")
    plot_paths(paths, out / f"{stem}.png")


def write_markdown(results: dict[str, Any], path: Path) -> None:
    c, demos = results["config"], results["demos"]
    lines = [
        "# PointMaze Medium: success and route shares at NFE 1 and 2",
        "",
        f"Written by `benchmarks/maze_routes.py` on {c['date']}; machine: {c['machine']}; "
        f"{c['wall_s'] / 60:.1f} min wall in all.",
        f"Budget: {c['episodes']} expert demos, `MlpPolicy` (width 256, 3 blocks), "
        f"{c['steps']} steps of batch 256, lr 1e-3, training seed {c['seed']}, identical for "
        f"every method; {c['eval_episodes']} held-out seeds from {EVAL_SEED}, fresh noise "
        "per chunk.",
        "",
        f"Demos' routes: west {demos['west']:.2f}, east {demos['east']:.2f}.",
        "",
        "| method | sampler | success | west | east | neither | trajectory variance |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, r in results["methods"].items():
        method, sampler = label.rsplit(" ", 1)
        s = r["shares"]
        lines.append(
            f"| {method} | {sampler} | {r['success']:.2f} | {s['west']:.2f} | {s['east']:.2f} "
            f"| {s['neither']:.2f} | {r['trajectory_variance']:.1f} |"
        )
    path.write_text("\n".join(lines) + "\n")


def plot_paths(paths: dict[str, list[np.ndarray]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(paths), figsize=(4 * len(paths), 4), sharex=True, sharey=True)
    for ax, (method, xys) in zip(np.atleast_1d(axes), paths.items(), strict=True):
        for xy in xys:
            ax.plot(xy[:, 0], xy[:, 1], lw=0.8, alpha=0.6)
        ax.set_title(f"{method}, Euler NFE 1")
        ax.set_aspect("equal")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


if __name__ == "__main__":
    main()
