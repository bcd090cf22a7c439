"""Diversity: trajectory variance and mode shares per method and NFE (the paper's Figure 3).

Two tasks whose demos succeed in one of two equally good ways:

- **PointMaze Medium**, from cell (1, 1) to (6, 3): two shortest routes of equal length, west
  of the central wall island (through cells (5, 1) and (6, 1)) and east of it (through (4, 4)
  and (5, 4)); the expert takes each with its share of the shortest paths. CFM, OT-CFM and
  COT are trained here on the same demos for the same steps with the same network (the
  task's settings, `cot_gym.train.make_agent`: ``MlpPolicy``, width 256, 3 blocks, lr 1e-3,
  batch 256). Every episode is labelled by the route its ball took (``west``, ``east`` or
  ``neither``: it reached neither route's cells, or both).
- **push-T** from starts whose block angle is more than 120 degrees from the goal angle,
  where the expert (`cot_gym.experts.pusht.PushTExpert`) turns the block either way. Every
  episode is labelled by the sign of the block's net rotation, ``info["block_pose"][2]`` at
  the end minus at the reset: ``ccw`` above +10 degrees, ``cw`` below -10, else ``neither``.
  The agents are not trained here: they are the ``<method>-s<seed>/model.zip`` that
  ``benchmarks/pusht_recipe.py run`` wrote under ``--pusht-runs``, with its ``config.json``
  beside each (observation mode, demos). The demos' shares are those of the demos the
  models trained on, read from the dataset's stored observations.

Every model is evaluated, loaded anew for each sampler (so its noise stream does not depend
on the samplers before it), at Euler NFE 1, midpoint NFE 2 and midpoint NFE 4 (Diffusion
Policy: DDIM 2, 4 and 10), on held-out reset seeds from 100000 (push-T: the first of them
with a large-error start), with fresh seeded noise per chunk and the EMA weights. Reported
per method and sampler: success rate, mode shares against the demos', trajectory variance
of the executed actions (scaled to [-1, 1] by the action space; `cot_gym.trajectory_variance`)
and, on push-T, mean max coverage.

Cached under ``--out``, every file written atomically: the maze demos and agents, as
``pointmaze-medium/<method>-n<demos>-steps<steps>-s<seed>/`` (`_runs.train_run`: a
folder of other settings is refused, a killed training continues from its last checkpoint),
and each model's evaluations in an ``evals.json`` kept while the model file and the seeds
are unchanged. A stopped run continues where it stopped.

Writes ``diversity.md``, a JSON twin and ``diversity.png`` (the maze ball paths at Euler NFE
1, one panel per method) to ``--results``. ``--quick`` (tiny budgets, about a minute of CPU,
for CI) writes ``diversity_quick.*`` instead and trains its own tiny push-T agents with
``benchmarks/pusht_recipe.py run`` under ``--out`` (``--pusht-runs`` is then ignored).

    python benchmarks/diversity.py                     # 100 maze demos, 8,000 steps a method
    python benchmarks/diversity.py --pusht-runs runs/pusht_recipe/unet1m-d1000
    python benchmarks/diversity.py --quick --out /tmp/d --results /tmp/d
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from _common import describe_machine, repo_relative, write_atomic, write_json
from _diversity_report import plot_paths, write_markdown
from _modes import (
    DIRECTIONS,
    LARGE_ERROR_DEG,
    MAZE,
    ROUTES,
    block_angles,
    large_error_seeds,
    maze_route,
    rotation_of,
    shares_of,
)
from _runs import (
    METHODS,
    SHARED_SETTINGS,
    demo_dataset,
    label_of,
    train_run,
)
from pusht_recipe import demo_episodes
from pusht_recipe import main as pusht_recipe_main

from cot_gym.tasks import get_task
from cot_gym.train import EVAL_SEED, TrainSettings, load_agent
from cot_gym.trajectory_variance import normalize_actions, trajectory_variance

MAZE_METHODS = ("cfm", "ot", "cot")
FLOW_SAMPLERS = (("euler", 1), ("midpoint", 2), ("midpoint", 4))
DP_SAMPLERS = (("ddim", 2), ("ddim", 4), ("ddim", 10))
PUSHT_RUNS = "runs/pusht_recipe/unet1m-d1000"
#: Quick mode: maze demos / steps / episodes, push-T demos / steps / episodes, tiny network.
QUICK = {
    "episodes": 10,
    "steps": 200,
    "eval_episodes": 4,
    "pusht_demos": 6,
    "pusht_steps": 100,
    "pusht_eval_episodes": 3,
}
QUICK_POLICY_KWARGS = '{"hidden_dim": 32, "n_blocks": 1}'


def samplers_of(method: str) -> tuple[tuple[str, int], ...]:
    """The (solver, NFE) grid a method is evaluated on."""
    return DP_SAMPLERS if method == "dp" else FLOW_SAMPLERS


# ---------------------------------------------------------------------------- rollouts
@dataclass(frozen=True)
class Part:
    """What one task of the benchmark records per step and how it labels an episode."""

    task: str
    #: The labels an episode can get, in table order ("neither" last).
    names: tuple[str, ...]
    #: ``(obs, info) -> (k,)`` point recorded at the reset and after every step.
    track: Callable[[Any, dict[str, Any]], np.ndarray]
    #: ``(env, (T + 1, k) points) -> {"label": name, ...}`` (extra entries are recorded).
    label: Callable[[gym.Env, np.ndarray], dict[str, Any]]
    #: Keep every episode's points at NFE 1 in the evaluation record (the maze's paths).
    keep_paths: bool


MAZE_PART = Part(MAZE, ROUTES, lambda obs, info: np.array(obs[:2]), maze_route, True)
PUSHT_PART = Part(
    "pusht",
    DIRECTIONS,
    lambda obs, info: np.array(info["block_pose"]),  # x, y [px], unwrapped angle [rad]
    lambda env, poses: rotation_of(poses[:, 2]),
    False,
)


def rollout(agent: Any, env: gym.Env, seed: int, part: Part) -> dict[str, Any]:
    """One episode from ``env.reset(seed=seed)``; the agent keeps its obs history and queue.

    Returns success (the task's rule, at any step), the max ``info["coverage"]`` over the
    steps (None where the env reports none), the ``(T, act_dim)`` executed actions and the
    ``(T + 1, k)`` points of ``part.track``.
    """
    spec = get_task(part.task)
    obs, info = env.reset(seed=seed)
    state, start, done = None, True, False
    points, actions, success, coverage = [part.track(obs, info)], [], False, None
    while not done:
        action, state = agent.predict(obs, state, episode_start=np.array([start]))
        start = False
        obs, _, terminated, truncated, info = env.step(action)
        points.append(part.track(obs, info))
        actions.append(action)
        success = success or spec.is_success(info)
        if "coverage" in info:
            coverage = max(coverage or 0.0, float(info["coverage"]))
        done = terminated or truncated
    return {
        "success": success,
        "coverage": coverage,
        "actions": np.array(actions),
        "points": np.array(points),
    }


def evaluate_model(
    model: Path,
    part: Part,
    obs_mode: str,
    solver: str,
    nfe: int,
    seeds: Sequence[int],
    trace: bool,
) -> dict[str, Any]:
    """One sampler's record: the saved agent, loaded anew, for one episode per seed.

    ``trace=False`` samples step by step instead of through the traced sampler graph (the
    same chunks within 1e-5; tracing costs more than a quick run's few chunks).
    """
    agent = load_agent(model, device="cpu")
    agent.fast_predict = trace
    if solver != "ddim":
        agent.solver = solver
    agent.nfe = nfe
    env = get_task(part.task).make_env(obs_mode)
    low, high = env.action_space.low, env.action_space.high
    start = time.perf_counter()
    episodes = []
    for seed in seeds:
        episode = rollout(agent, env, seed, part)
        episodes.append({**episode, **part.label(env, episode["points"])})
    env.close()
    labels = [e["label"] for e in episodes]
    coverage = [e["coverage"] for e in episodes]
    config = asdict(agent.config)
    record = {
        "solver": solver,
        "nfe": nfe,
        "n_episodes": len(episodes),
        "model_step": agent.num_timesteps,
        "agent": {k: config.get(k) for k in SHARED_SETTINGS},
        "success": float(np.mean([e["success"] for e in episodes])),
        "shares": shares_of(labels, part.names),
        "trajectory_variance": trajectory_variance(
            [normalize_actions(e["actions"], low, high) for e in episodes]
        ),
        "mean_max_coverage": None if None in coverage else float(np.mean(coverage)),
        "mean_length": float(np.mean([len(e["actions"]) for e in episodes])),
        "episode_label": labels,
        "episode_success": [e["success"] for e in episodes],
        "wall_s": time.perf_counter() - start,
        "evaluated_at": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
    }
    if "net_rotation_deg" in episodes[0]:
        record["episode_net_rotation_deg"] = [round(e["net_rotation_deg"], 2) for e in episodes]
    if part.keep_paths and nfe == 1:
        record["paths"] = [np.round(e["points"], 4).tolist() for e in episodes]
    return record


def evaluate_cached(
    model: Path,
    record_path: Path,
    part: Part,
    method: str,
    name: str,
    obs_mode: str,
    seeds: Sequence[int],
    trace: bool,
) -> dict[str, dict[str, Any]]:
    """Every sampler's record of ``model`` (`evaluate_model`), by sampler label.

    Records in ``record_path`` are reused while the model file (path, size, mtime) and the
    seeds are those they were made with; a missing one is evaluated and the file rewritten
    (atomically) after each, so a stopped run loses one sampler's evaluation at most.
    """
    stat = model.stat()
    key = {
        "model": str(model.resolve()),
        "size": stat.st_size,
        "mtime_ns": stat.st_mtime_ns,
        "obs_mode": obs_mode,
        "seeds": list(seeds),
    }
    record = json.loads(record_path.read_text()) if record_path.exists() else {}
    if record.get("key") != key:
        record = {"key": key, "evals": {}}
    for solver, nfe in samplers_of(method):
        label = label_of(solver, nfe)
        if label in record["evals"]:
            print(f"cached evaluation {part.task} {name} {label}", flush=True)
            continue
        r = evaluate_model(model, part, obs_mode, solver, nfe, seeds, trace)
        record["evals"][label] = r
        # Compact: the paths make an indented file several MB.
        write_atomic(record_path, json.dumps(record))
        shares = ", ".join(f"{k} {v:.2f}" for k, v in r["shares"].items())
        print(
            f"evaluated {part.task} {name} {label}: success {r['success']:.2f}, {shares}, "
            f"TV {r['trajectory_variance']:.1f}",
            flush=True,
        )
    return record["evals"]


def rows_of(name: str, evals: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Table rows ``"<name> <sampler>"`` of a model's records, without the paths."""
    return {
        f"{name} {label}": {
            "method": name,
            "sampler": label,
            **{k: v for k, v in r.items() if k != "paths"},
        }
        for label, r in evals.items()
    }


# -------------------------------------------------------------------------------- maze
def demo_routes(dataset: Path) -> dict[str, Any]:
    """The number of demos in a maze dataset folder and the share of each route."""
    import minari

    env = get_task(MAZE).make_env("state")
    routes = [
        maze_route(env, ep.observations[:, :2])["label"]
        for ep in minari.MinariDataset(dataset / "data").iterate_episodes()
    ]
    env.close()
    return {"n": len(routes), "shares": shares_of(routes, ROUTES)}


def maze_part(
    episodes: int, steps: int, seed: int, eval_episodes: int, out: Path, trace: bool
) -> tuple[dict[str, Any], dict[str, list[np.ndarray]]]:
    """Train (or reuse) CFM, OT-CFM and COT on the maze demos and evaluate every sampler.

    Returns the part's results and, per method, the ``(T + 1, 2)`` ball paths [m] of its
    Euler NFE 1 episodes.
    """
    dataset = demo_dataset(MAZE, "state", episodes, out / "datasets")
    seeds = list(range(EVAL_SEED, EVAL_SEED + eval_episodes))
    rows, train_cpu_s, paths = {}, {}, {}
    for method in MAZE_METHODS:
        name = METHODS[method]
        run_dir = out / MAZE / f"{method}-n{episodes}-steps{steps}-s{seed}"
        settings = TrainSettings(
            task=MAZE,
            obs_mode="state",
            method=method,
            steps=steps,
            seed=seed,
            device="cpu",
            num_workers=0,
        )
        cpu = train_run(settings, dataset, run_dir)
        train_cpu_s[name] = cpu
        if cpu is None:
            print(f"cached agent {run_dir}", flush=True)
        else:
            print(f"trained {MAZE} {name} in {cpu / 60:.1f} CPU min -> {run_dir}", flush=True)
        evals = evaluate_cached(
            run_dir / "model.zip",
            run_dir / "evals.json",
            MAZE_PART,
            method,
            name,
            "state",
            seeds,
            trace,
        )
        rows.update(rows_of(name, evals))
        paths[name] = [np.array(p) for p in evals["euler-1"]["paths"]]
    results = {
        "task": MAZE,
        "demos_collected": episodes,
        "demos": demo_routes(dataset),
        "steps": steps,
        "seed": seed,
        "eval_seeds": [seeds[0], seeds[-1]],
        "train_cpu_s": train_cpu_s,
        "rows": rows,
    }
    return results, paths


# ------------------------------------------------------------------------------ push-T
def find_pusht_models(runs: Path) -> tuple[dict[str, tuple[Path, dict[str, Any]]], list[str]]:
    """The models ``benchmarks/pusht_recipe.py run`` wrote under ``runs``, by table name
    (``"COT"``, ``"CFM s1"`` for another training seed), in :data:`METHODS` order, with their
    ``config.json``; and the run folders that hold no model (yet)."""
    found, waiting = [], []
    for config_path in sorted(runs.glob("*-s*/config.json")):
        config = json.loads(config_path.read_text())
        model = config_path.parent / "model.zip"
        if not model.exists():
            waiting.append(config_path.parent.name)
            continue
        name = METHODS[config["method"]] + ("" if config["seed"] == 0 else f" s{config['seed']}")
        found.append((list(METHODS).index(config["method"]), config["seed"], name, model, config))
    return {name: (model, config) for *_, name, model, config in sorted(found)}, waiting


def demo_directions(obs_mode: str, episodes: int, pool: int, root: Path) -> dict[str, Any]:
    """How the demos a recipe run trained on turn the block from large-error starts.

    The first ``episodes`` demos of the pool ``pusht_recipe.demo_episodes`` keeps under
    ``root`` (collected there first if missing), labelled from their stored observations:
    no replay of the expert.
    """
    folder = root / "cot_gym" / f"pusht-{obs_mode}-pool{pool}-v0"
    collected = not folder.is_dir()
    start = time.perf_counter()
    demos = demo_episodes(obs_mode, episodes, pool, root)
    rotations = [rotation_of(block_angles(d["observations"], obs_mode)) for d in demos]
    large = [r["label"] for r in rotations if abs(r["start_error_deg"]) > LARGE_ERROR_DEG]
    return {
        "obs": obs_mode,
        "demos": len(demos),
        "pool": pool,
        "dataset": str(folder),
        "collected_here": collected,
        "read_s": time.perf_counter() - start,
        "large_error": len(large),
        "shares": shares_of(large, DIRECTIONS),
    }


def pusht_part(runs: Path, eval_episodes: int, out: Path, trace: bool) -> dict[str, Any]:
    """Evaluate every push-T model under ``runs`` on large-error starts; ``{"skipped": why}``
    when there is none."""
    models, waiting = find_pusht_models(runs) if runs.is_dir() else ({}, [])
    if not models:
        why = f"no `<method>-s<seed>/model.zip` with its `config.json` under {runs}"
        if not runs.is_dir():
            why = f"{runs} is not a folder"
        if waiting:
            why += f" ({', '.join(waiting)}: a config.json but no model yet, still training?)"
        message = (
            f"push-T part skipped: {why}; pass --pusht-runs a folder of "
            "`benchmarks/pusht_recipe.py run` models"
        )
        print(message, flush=True)
        return {"runs": str(runs), "skipped": message}
    if waiting:
        print(f"push-T: no model yet in {', '.join(waiting)} under {runs}", flush=True)
    seeds = large_error_seeds(eval_episodes)
    rows, described, demos = {}, {}, {}
    for name, (model, config) in models.items():
        evals = evaluate_cached(
            model,
            out / "pusht" / runs.name / model.parent.name / "evals.json",
            PUSHT_PART,
            config["method"],
            name,
            config["obs"],
            seeds,
            trace,
        )
        # The recipe rewrites model.zip at every checkpoint: one rewritten between two
        # samplers' loads leaves records of two steps (a rerun redoes them: the file changed).
        steps = sorted({r["model_step"] for r in evals.values()})
        step = steps[-1]
        if len(steps) > 1:
            print(
                f"push-T {name}: {model} changed while evaluated (steps {steps}); rerun", flush=True
            )
        demo_set = f"{config['obs']}, first {config['episodes']} of {config['pool']}"
        if demo_set not in demos:
            demos[demo_set] = demo_directions(
                config["obs"], config["episodes"], config["pool"], runs.parent / "datasets"
            )
        if step < config["steps"]:
            print(
                f"push-T {name}: {model} is at step {step} of {config['steps']} planned "
                "(a checkpoint of a run still training?)",
                flush=True,
            )
        described[name] = {
            "model": str(model),
            "method": config["method"],
            "step": step,
            "steps_evaluated": steps,
            "planned_steps": config["steps"],
            "obs": config["obs"],
            "policy": config["policy"],
            "policy_kwargs": config["policy_kwargs"],
            "batch_size": config["batch_size"],
            "lr": config["lr"],
            "demos": config["episodes"],
            "demo_set": demo_set,
        }
        rows.update(rows_of(name, evals))
    return {
        "runs": str(runs),
        "waiting": waiting,
        "eval_seeds": seeds,
        "models": described,
        "demos": demos,
        "rows": rows,
    }


def train_quick_pusht(out: Path) -> Path:
    """Tiny push-T agents of every method, trained by ``benchmarks/pusht_recipe.py run``
    under ``out/pusht_quick`` unless there; returns their run folder (``--pusht-runs``)."""
    root, name = out / "pusht_quick", "tiny"
    for method in METHODS:
        run_dir = root / name / f"{method}-s0"
        if (run_dir / "model.zip").exists():
            print(f"cached agent {run_dir}", flush=True)
            continue
        demos, steps = QUICK["pusht_demos"], QUICK["pusht_steps"]
        argv = (
            f"run --name {name} --method {method} --episodes {demos} --pool {demos} --steps "
            f"{steps} --eval-every {steps} --eval-episodes 1 --batch-size 64 --out {root}"
        ).split()
        pusht_recipe_main([*argv, "--policy-kwargs", QUICK_POLICY_KWARGS])
        print(f"trained pusht {METHODS[method]} -> {run_dir}", flush=True)
    return root / name


# ------------------------------------------------------------------------------ report


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100, help="maze expert demos")
    parser.add_argument("--steps", type=int, default=8000, help="maze training steps")
    parser.add_argument("--eval-episodes", type=int, default=50, help="maze episodes a sampler")
    parser.add_argument(
        "--pusht-eval-episodes", type=int, default=50, help="push-T large-error episodes a sampler"
    )
    parser.add_argument("--seed", type=int, default=0, help="maze training seed")
    parser.add_argument(
        "--pusht-runs",
        default=PUSHT_RUNS,
        help="folder of pusht_recipe.py run's <method>-s<seed>/model.zip",
    )
    parser.add_argument("--quick", action="store_true", help="tiny budgets (CI)")
    parser.add_argument("--out", default=None, help="cache folder (runs/diversity[_quick])")
    parser.add_argument(
        "--results",
        default=None,
        help="md, JSON and PNG folder (docs/results; quick: <out>/results)",
    )
    args = parser.parse_args(argv)
    if args.quick:
        for key, value in QUICK.items():
            setattr(args, key, value)
    if min(args.eval_episodes, args.pusht_eval_episodes) < 2:
        parser.error("trajectory variance needs at least 2 evaluation episodes")
    # train.json and evals.json record absolute paths: keep them valid from any cwd.
    out = Path(args.out or ("runs/diversity_quick" if args.quick else "runs/diversity")).resolve()
    results_dir = Path(args.results or (out / "results" if args.quick else "docs/results"))
    torch.set_num_threads(1)
    start = time.perf_counter()
    trace = not args.quick
    maze, paths = maze_part(args.episodes, args.steps, args.seed, args.eval_episodes, out, trace)
    runs = train_quick_pusht(out) if args.quick else Path(args.pusht_runs)
    pusht = pusht_part(runs, args.pusht_eval_episodes, out, trace)
    config = {
        **vars(args),
        "out": repo_relative(out),
        "pusht_runs": str(runs),
        "machine": describe_machine(),
        "wall_s": time.perf_counter() - start,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
    results = {"config": config, "maze": maze, "pusht": pusht}
    stem = "diversity_quick" if args.quick else "diversity"
    results_dir.mkdir(parents=True, exist_ok=True)
    write_json(results_dir / f"{stem}.json", results)
    write_markdown(results, results_dir / f"{stem}.md", stem)
    plot_paths(maze["rows"], paths, results_dir / f"{stem}.png")
    print(f"wrote {results_dir / stem}.md, .json and .png", flush=True)


if __name__ == "__main__":
    main()
