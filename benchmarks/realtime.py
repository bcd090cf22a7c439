"""Real-time control: success and score against inference delay, per joining, on push-T
(10 Hz; keypoints or camera frames) and PointMaze Medium (100 Hz).

A robot does not wait for its policy: a chunk computed from the observation at step t
arrives d control steps later and meanwhile the env executes what the controller already
holds (`cot_gym.wrappers.runtimes`). This script measures what each method's delay costs on
one task (``--task``):

1. **Latency** of one chunk at batch 1 on this CPU (the agent's default ``predict`` path),
   for the trained models and for the three U-Net sizes users train (``"small"``, the
   4.5M ``"cpu"`` preset, Diffusion Policy's 63.5M ``"dp"``), and the delay it is at the
   task's control rate (`cot_gym.tasks.TaskSpec.control_hz`): ``d = ceil(latency * rate)``.
2. **Success and score against d** for COT (Euler 1, midpoint 2), CFM (midpoint 4) and
   Diffusion Policy (DDIM 20, 100) under each joining (``switch``, ``ensemble``, ``rtc``,
   ``best_of_n``), evaluated with the simulated runtime at fixed d (deterministic), each
   chunk supplying ``max(n, d)`` actions, n being what the task executes per chunk
   synchronously (push-T 2, PointMaze 8; fewer than d would leave the robot holding still
   every chunk; ``--supply`` sets n, into its own ``--cache`` and ``--stem``). Each method
   is also run at its own measured d. The score is push-T's mean max coverage (Diffusion
   Policy's push-T score); PointMaze has success only.
3. **Smoothness**: the mean and the per-episode max of the executed actions' jerk (third
   difference per step^3), as RTC reports it.

Results are cached one configuration per line in ``--cache`` (resumable: a run skips what
is there) and reported as ``docs/results/realtime.md`` (``realtime_<task>.md`` for other
tasks) + ``.json`` + ``.png`` (`_realtime_report`).

    python benchmarks/realtime.py                       # push-T, the models of --models
    python benchmarks/realtime.py --task pusht-pixels --no-sizes
    python benchmarks/realtime.py --task pointmaze-medium
    python benchmarks/realtime.py --task pusht-pixels --delays 0 1 2 4 6 8  # a longer sweep
    python benchmarks/realtime.py --task pusht-pixels --seeds 0 1 2  # mean over training seeds
    python benchmarks/realtime.py --report-only         # tables and figure from the cache
    python benchmarks/realtime.py --task pusht-pixels --seeds 0 1 2 --report-only \
        --import-results docs/results/A.json runs/realtime/s1/B.json  # one report of several runs
    python benchmarks/realtime.py --quick --out /tmp/rt # tiny agents, minutes (CI)

The push-T models are keypoint runs of ``benchmarks/pusht_recipe.py`` (``<models>/<method>-s0/
model.zip``, their budget read from ``config.json`` and ``curve.jsonl``), the push-T pixel
models the runs of ``benchmarks/run_pusht_pixels.sh`` (the same layout); those of other tasks
are ``cot-gym train`` runs (``<models>/<method>-s0/model.zip`` and ``train.json``):

    cot-gym train --task pointmaze-medium --method cot --policy UnetPolicy --preset small \\
        --batch-size 64 --steps 4000 --eval-episodes 0 --out runs/realtime/pointmaze-medium/cot-s0
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _common import describe_machine, task_and_mode, write_atomic
from _realtime_report import ALL_JOINS, SAMPLERS, cell, report

from cot_gym.evaluate import evaluate, realtime_record
from cot_gym.tasks import TaskSpec, get_task
from cot_gym.wrappers import AsyncExecution, SimulatedRuntime
from cot_gym.wrappers.async_chunk import stack_observations
from cot_gym.wrappers.runtimes import steps_for

TITLES = {
    "pusht": "push-T",
    "pusht-pixels": "push-T from pixels",
    "pointmaze-medium": "PointMaze Medium",
}
TASKS = tuple(TITLES)
#: Trained models and the results cache of each task.
MODELS = {
    "pusht": Path("runs/realtime/recipe/rt-small-d200"),
    "pusht-pixels": Path("runs/pusht_pixels/cnn-d1000"),
    "pointmaze-medium": Path("runs/realtime/pointmaze-medium"),
}
TRAINED_WITH = {
    "pusht": "benchmarks/pusht_recipe.py run",
    "pusht-pixels": "benchmarks/run_pusht_pixels.sh",
}
CACHE = {"pusht": Path("runs/realtime/cache.jsonl")}
RESULTS = Path("docs/results")
EVAL_SEED = 100_000
#: What each sampler is swept over (d is added at its measured delay too): the few-step
#: flows under every joining, the slow samplers where their cost allows.
SWEEPS: dict[str, list[tuple[str, tuple[int, ...]]]] = {
    "COT midpoint-2": [(join, (0, 2, 4, 1)) for join in ALL_JOINS if join != "prefix"],
    "COT euler-1": [(join, (0, 2, 4)) for join in ("switch", "rtc", "best_of_n", "bid")],
    # rtc on DDIM costs a backward pass per network call: at the measured d only.
    "CFM midpoint-4": [("switch", (0, 2, 4)), ("rtc", (2, 4))],
    "DP ddim-20": [("switch", (0, 2, 4)), ("rtc", ())],
    "DP ddim-100": [("switch", ())],
    "COT-prefix midpoint-2": [("switch", (0, 2, 4)), ("prefix", (0, 1, 2, 4)), ("rtc", (2, 4))],
    "COT-prefix euler-1": [("switch", (0, 2, 4)), ("prefix", (0, 1, 2, 4))],
    "COT-prefix-balanced midpoint-2": [("switch", (0, 2, 4)), ("prefix", (0, 1, 2, 4))],
    "DP-prefix ddim-20": [("switch", (0, 2, 4)), ("prefix", (0, 1, 2, 4))],
}
#: Longer delays swept on tasks with a faster control rate than push-T's (PointMaze's 100
#: Hz puts the many-step samplers tens of steps late), added to every non-empty sweep.
LONG_DELAYS = (8, 16)
#: Cells left out unless --full: DDIM 100 synchronously is 100 network calls per chunk.
FULL_ONLY = {("DP ddim-100", "switch", 0)}
#: The model folders whose samplers a sweep runs under ``bid``: only they need a weak policy.
BID_MODELS = {
    folder for label, folder, *_ in SAMPLERS if any(j == "bid" for j, _ in SWEEPS.get(label, []))
}
N_CANDIDATES = 8
NETWORK_SIZES = ("small", "cpu", "dp")


@dataclasses.dataclass(frozen=True)
class Benchmark:
    """What one ``--task`` evaluates: a registry task in one observation mode."""

    name: str
    task: TaskSpec
    obs_mode: str

    @classmethod
    def named(cls, name: str) -> Benchmark:
        task_name, obs_mode = task_and_mode(name)
        return cls(name, get_task(task_name), obs_mode)

    def make_env(self):
        return self.task.make_env(self.obs_mode)

    @property
    def pixels(self) -> bool:
        return self.obs_mode.startswith("pixels")


def cache_of(task: str) -> Path:
    return CACHE.get(task, Path(f"runs/realtime/cache-{task}.jsonl"))


def stem_of(task: str, quick: bool) -> str:
    stem = "realtime" if task == "pusht" else f"realtime_{task}"
    return f"{stem}_quick" if quick else stem


def executed(task: TaskSpec) -> int:
    """Actions the task executes per chunk synchronously, what a chunk supplies at d = 0."""
    return task.agent_kwargs["n_action_steps"]


# ---------------------------------------------------------------------- agents
def recipe_budget(folder: Path) -> dict[str, Any] | None:
    """What a finished ``pusht_recipe.py run`` folder was trained with, or None."""
    if not (folder / "curve.jsonl").exists():
        return None
    config = json.loads((folder / "config.json").read_text())
    curve = [json.loads(line) for line in (folder / "curve.jsonl").read_text().splitlines()]
    return {
        "steps": curve[-1]["step"],
        "train_cpu_min": round(curve[-1]["train_cpu_s"] / 60, 1),
        "demos": config["episodes"],
        "network": f"{config['policy']} {config['policy_kwargs']}",
        "batch": config["batch_size"],
        "lr": config["lr"],
        "machine": config["machine"],
    }


def train_budget(folder: Path, agent: Any) -> dict[str, Any]:
    """What a finished ``cot-gym train`` folder was trained with (its CPU time; wall time
    where the run is older than ``train_cpu_s``)."""
    record = json.loads((folder / "train.json").read_text())
    settings = record["settings"]
    metadata = Path(record["dataset"]) / "data" / "metadata.json"
    demos = json.loads(metadata.read_text())["total_episodes"] if metadata.exists() else "?"
    network = agent.config.policy_kwargs  # what the run built: the task's recipe, if any
    config = agent.config
    prefix = (
        f"; prefix rows {config.prefix_rows}, {config.prefix_weighting} weighting"
        if config.prefix_rows
        else ""
    )
    return {
        "steps": settings["steps"],
        "train_cpu_min": f"{record['train_cpu_s'] / 60:.1f}"
        if "train_cpu_s" in record
        else f"{record['train_wall_s'] / 60:.1f} (wall)",
        "demos": demos,
        "network": f"{settings['policy'] or config.policy} {json.dumps(network)}{prefix}",
        "batch": config.batch_size,
        "lr": config.learning_rate,
    }


def trained_by_cli(folder: Path) -> bool:
    """Whether ``folder`` holds a ``cot-gym train`` run that saved its final model."""
    record = folder / "train.json"
    return record.exists() and "model" in json.loads(record.read_text())


def load_agents(
    models: Path, seed: int = 0, required: bool = True
) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """The agents of training seed ``seed`` (folders ``<name>-s<seed>``) by name, what they
    were trained with, and `weak_agent` of each that has checkpoints; none at all exits
    unless not ``required`` (every cell of the seed imported from a report)."""
    from agents import CotAgent, DiffusionAgent

    agents, budgets, weak, missing = {}, {}, {}, []
    for name in ("cot", "cfm", "dp", "cotp", "cotpb", "dpp"):
        folder = models / f"{name}-s{seed}"
        budget = recipe_budget(folder)
        if budget is None and not trained_by_cli(folder):
            missing.append(name)  # still training or never trained: a later call runs it
            continue
        cls = DiffusionAgent if name in ("dp", "dpp") else CotAgent
        agents[name] = cls.load(folder / "model.zip", device="cpu")
        budgets[name] = budget or train_budget(folder, agents[name])
        if name in BID_MODELS and (early := weak_agent(folder, cls)) is not None:
            weak[name] = early
    if not agents and required:
        sys.exit(f"no model of seed {seed} under {models}: train them as this script's "
                 "docstring says")  # fmt: skip
    if not agents:
        print(f"no model of seed {seed} under {models}: only its imported cells are "
              "reported", flush=True)  # fmt: skip
        return agents, budgets, weak
    if missing:
        print(f"no finished {', '.join(f'{n}-s{seed}' for n in missing)} under {models}: "
              "their samplers are skipped", flush=True)  # fmt: skip
    return agents, budgets, weak


def weak_agent(folder: Path, cls: Any) -> Any | None:
    """``bid``'s weak policy for the model of ``folder``: its earliest checkpoint
    (``checkpoints/model_<step>_steps.zip``, as ``cot-gym train --checkpoint-every`` writes
    them), or None where it has none."""
    paths = folder.glob("checkpoints/model_*_steps.zip")
    saved = sorted((int(path.stem.split("_")[1]), path) for path in paths)
    return cls.load(saved[0][1], device="cpu") if saved else None


def quick_agents(
    bench: Benchmark, seed: int = 0
) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """Tiny agents trained for a few steps on random actions in ``bench`` (pipeline check),
    from training seed ``seed``, and a weak COT (fewer steps) for ``bid``."""
    from agents import CotAgent, DiffusionAgent

    episodes = random_episodes(bench, 3, 30)
    policy, kwargs = "MlpPolicy", {"hidden_dim": 32, "n_blocks": 1, "time_embed_dim": 8}
    if bench.pixels:
        policy, kwargs = "CnnUnetPolicy", {
            "preset": "tiny", "obs_encoder_kwargs": {"backbone": "small-cnn"}
        }  # fmt: skip
    common = dict(
        horizon=16, n_obs_steps=2, n_action_steps=executed(bench.task), batch_size=16,
        device="cpu", policy_kwargs=kwargs, seed=seed, verbose=0,
    )  # fmt: skip
    # The committed prefix reports' models were trained under the uniform weighting.
    prefixed = dict(common, prefix_rows=9, prefix_weighting="uniform")
    agents = {
        "cot": CotAgent(policy, coupling="cot", n_clusters=4, **common),
        "cfm": CotAgent(policy, coupling="independent", **common),
        "dp": DiffusionAgent(policy, **common),
        "cotp": CotAgent(policy, coupling="cot", n_clusters=4, **prefixed),
        "dpp": DiffusionAgent(policy, **prefixed),
    }
    for agent in agents.values():
        agent.learn(episodes, n_steps=10, progress_bar=False)
    weak = CotAgent(policy, coupling="cot", n_clusters=4, **common)
    weak.learn(episodes, n_steps=2, progress_bar=False)
    budget = {"steps": 10, "train_cpu_min": 0.0, "demos": 3, "network": f"{policy} (tiny)",
              "batch": 16, "lr": None, "machine": describe_machine()}  # fmt: skip
    return agents, {name: budget for name in agents}, {"cot": weak}


def random_episodes(bench: Benchmark, n: int, length: int) -> list[dict[str, Any]]:
    env = bench.make_env()
    env.action_space.seed(0)
    episodes = []
    for i in range(n):
        obs, _ = env.reset(seed=i)
        observations, actions = [obs], []
        for _ in range(length):
            actions.append(env.action_space.sample())
            observations.append(env.step(actions[-1])[0])
        episodes.append(
            {"observations": stack_observations(observations), "actions": np.stack(actions)}
        )
    return episodes


def set_sampler(agent: Any, solver: str | None, nfe: int) -> None:
    if solver is not None:
        agent.solver = solver
    agent.nfe = nfe


def eager_only(agent: Any, nfe: int, quick: bool) -> None:
    """The default path, except where its graph (one per NFE, unrolled) would take minutes
    to build: DDIM 100, and everything in a quick run."""
    agent.fast_predict = not quick and nfe < 100


def predict_path(agent: Any) -> str:
    return agent.predict_backend if agent.fast_predict else "eager"


# ---------------------------------------------------------------------- latency
def window_of(agent: Any, bench: Benchmark) -> np.ndarray | dict[str, np.ndarray]:
    obs, _ = bench.make_env().reset(seed=EVAL_SEED)
    return stack_observations([obs] * agent.n_obs_steps)


def median_ms(call, repeats: int) -> float:
    call()  # warm-up: builds the traced graph
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(1e3 * (time.perf_counter() - start))
    return float(np.median(times))


def join_calls(
    agent: Any, window: np.ndarray | dict[str, np.ndarray], weak: Any = None
) -> dict[str, Any]:
    """One chunk request per joining, as the runtime makes it at batch 1 (``bid``: the
    candidates of the agent and, where it has one, of its weak policy)."""
    target = agent.predict_chunks(window)
    weights = np.linspace(1, 0, agent.horizon)
    candidates = stack_observations([window] * N_CANDIDATES)
    calls = {
        "switch": lambda: agent.predict_chunks(window),
        "rtc": lambda: agent.predict_inpainted(window, target, weights),
        "best_of_n": lambda: agent.predict_chunks(candidates),
        "bid": lambda: [a.predict_chunks(candidates) for a in (agent, weak) if a is not None],
    }
    if agent.prefix_rows:
        known = min(agent.prefix_rows, agent.n_obs_steps)
        calls["prefix"] = lambda: agent.predict_prefixed(window, target, known)
    return calls


def missing_latencies(agent: Any, measured: dict[str, Any]) -> list[str]:
    """The joinings of ``agent`` whose latency ``measured`` lacks (``bid`` in reports written
    before it)."""
    joins = ["switch", "rtc", "best_of_n", "bid"] + (["prefix"] if agent.prefix_rows else [])
    return [join for join in joins if join not in measured]


def latency_table(
    agents: dict[str, Any],
    bench: Benchmark,
    quick: bool,
    done: dict[str, Any],
    weak: dict[str, Any] | None = None,
    labels: set[str] | None = None,
) -> dict[str, dict[str, Any]]:
    """Batch-1 latency (ms) per sampler and joining (ensemble's call is switch's), for the
    samplers of ``agents`` (only ``labels`` where given) and joinings not in ``done``
    (measured by an earlier call, kept); ``weak``: the models' `weak_agent`, by name."""
    weak = weak or {}
    out = {label: dict(latencies) for label, latencies in done.items()}
    for label, name, solver, nfe in SAMPLERS:
        if name not in agents or (labels is not None and label not in labels):
            continue
        if not missing_latencies(agents[name], out.get(label, {})):
            continue
        agent = agents[name]
        set_sampler(agent, solver, nfe)
        eager_only(agent, nfe, quick)
        repeats = 3 if quick or nfe >= 100 else 15
        if name in weak:
            set_sampler(weak[name], solver, nfe)
            eager_only(weak[name], nfe, quick)
        calls = join_calls(agent, window_of(agent, bench), weak.get(name))
        kept = out.get(label, {})
        out[label] = {
            join: kept[join] if join in kept else median_ms(call, repeats)
            for join, call in calls.items()
        }
        out[label].update(ensemble=out[label]["switch"], path=kept.get("path", predict_path(agent)))
        print(f"latency {label}: {json.dumps(out[label])}",
              flush=True)  # fmt: skip
    return out


def size_latencies(bench: Benchmark, quick: bool) -> dict[str, dict[str, Any]]:
    """Batch-1 chunk latency (ms) of untrained U-Nets of each size users train, on the
    task's low-dim observations."""
    from agents import CotAgent, DiffusionAgent

    low_dim = Benchmark.named(bench.task.name)  # the registry task in its default mode
    episodes = random_episodes(low_dim, 2, 20)
    out = {}
    for preset in ("tiny",) if quick else NETWORK_SIZES:
        common = dict(
            horizon=16, n_obs_steps=2, n_action_steps=executed(low_dim.task), batch_size=4,
            device="cpu", policy_kwargs={"preset": preset}, seed=0, verbose=0,
        )  # fmt: skip
        flow = CotAgent("UnetPolicy", coupling="independent", **common).learn(
            episodes, n_steps=1, progress_bar=False
        )
        dp = DiffusionAgent("UnetPolicy", **common).learn(episodes, n_steps=1, progress_bar=False)
        window = window_of(flow, low_dim)
        row: dict[str, Any] = {"parameters": sum(p.numel() for p in flow.policy.parameters())}
        for label, agent, solver, nfe in [
            ("euler-1", flow, "euler", 1), ("midpoint-2", flow, "midpoint", 2),
            ("midpoint-4", flow, "midpoint", 4), ("ddim-10", dp, None, 10),
            ("ddim-20", dp, None, 20), ("ddim-100", dp, None, 100),
        ]:  # fmt: skip
            set_sampler(agent, solver, nfe)
            # DDIM eagerly: graphs of 10-100 unrolled calls of the 63.5M U-Net take minutes
            # to build (eager is what a user gets before any graph exists).
            agent.fast_predict = not quick and solver is not None
            repeats = 2 if quick or (preset == "dp" and nfe >= 20) else 7
            row[label] = median_ms(lambda a=agent, w=window: a.predict_chunks(w), repeats)
        print(f"size {preset}: {json.dumps({k: round(v, 1) for k, v in row.items()})}", flush=True)
        out[preset] = row
    return out


# ---------------------------------------------------------------------- evaluation
class RecordingRuntime(SimulatedRuntime):
    """`SimulatedRuntime` that keeps each sub-env's first episode of executed actions."""

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        actions, state = super().predict(observation, state, episode_start, deterministic)
        if not hasattr(self, "episodes"):
            self.episodes = [[] for _ in actions]
            self.finished = [False] * len(actions)
        for i, action in enumerate(actions):
            if episode_start is not None and episode_start[i] and self.episodes[i]:
                self.finished[i] = True
            if not self.finished[i]:
                self.episodes[i].append(np.asarray(action, dtype=np.float64))
        return actions, state


def jerk(episodes: list[list[np.ndarray]]) -> dict[str, float]:
    """Mean jerk over all steps and mean of the per-episode max, px / step^3."""
    norms = [np.linalg.norm(np.diff(np.stack(e), n=3, axis=0), axis=1) for e in episodes if
             len(e) > 3]  # fmt: skip
    return {
        "jerk_mean": float(np.mean(np.concatenate(norms))),
        "jerk_max": float(np.mean([n.max() for n in norms])),
    }


def evaluate_config(
    agent, bench, sampler, join, delay, episodes, max_steps, supply: int, weak: Any = None
) -> dict[str, Any]:
    """One cell: ``sampler`` under ``join`` at fixed ``delay``, each chunk supplying
    ``max(supply, delay)`` actions; ``weak``: ``bid``'s weak policy (ignored by the other
    joinings), sampled as ``agent`` is."""
    _, _, solver, nfe = sampler
    task = bench.task
    weak = weak if join == "bid" else None
    for model in (agent, weak) if weak is not None else (agent,):
        set_sampler(model, solver, nfe)
        eager_only(model, nfe, quick=False)
        # Every cell from the same noise stream: a cell does not depend on those run before.
        model.seed_noise()
    execution = AsyncExecution(
        join=join, n_action_steps=max(supply, delay), n_candidates=N_CANDIDATES
    )
    # LONG_DELAYS reach past the horizon on purpose: the cliff where every chunk is late.
    runtime = RecordingRuntime(
        agent, delay, execution, task.control_hz, allow_unusable_delay=True, weak_policy=weak
    )
    if max_steps is not None:
        task = dataclasses.replace(task, max_episode_steps=max_steps)
    seeds = list(range(EVAL_SEED, EVAL_SEED + episodes))
    start = time.perf_counter()
    # tv_max_iter=0: no trajectory variance (not reported here; its compile costs minutes).
    result = evaluate(
        runtime, task, seeds=seeds, n_envs=episodes, vectorization="sync", tv_max_iter=0,
        obs_mode=bench.obs_mode,
    )  # fmt: skip
    record = realtime_record(runtime)
    return {
        "coverage": result.mean_score,
        "success": result.success_rate,
        "episode_coverage": [e.score for e in result.episodes],
        "episode_success": [e.success for e in result.episodes],
        **jerk(runtime.episodes),
        "chunk_calls": len(record["latencies_ms"]),
        "wall_s": round(time.perf_counter() - start, 1),
        **({"weak_steps": weak.num_timesteps} if weak is not None else {}),
    }


def grid(
    measured: dict[str, int], task: TaskSpec, delays_of_sweeps: tuple[int, ...] | None = None
) -> list[tuple[str, str, int]]:
    """(sampler label, join, d) in priority order: every method at its own measured d and
    at d = 0 first, then the sweeps, DDIM 100 at d = 0 (the costliest cell) last.
    ``delays_of_sweeps`` replaces every non-empty sweep's delays (and `LONG_DELAYS`)."""
    first, sweeps, last = [], [], []
    longer = LONG_DELAYS if task.name != "pusht" else ()
    for label, sweeps_of in SWEEPS.items():
        if label not in measured:
            continue
        for join, delays in sweeps_of:
            if delays and delays_of_sweeps is not None:
                delays, longer = tuple(delays_of_sweeps), ()
            for d in sorted({0, measured[label]} if join == "switch" else {measured[label]}):
                (last if (label, d) == ("DP ddim-100", 0) else first).append((label, join, d))
            sweeps += [(label, join, d) for d in delays + (longer if delays else ())]
    return list(dict.fromkeys(first + sweeps + last))


def load_cache(path: Path) -> dict[str, Any]:
    if not path.exists():
        return {}
    lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return {line["key"]: line for line in lines}


def cache_key(label: str, join: str, delay: int, episodes: int, seed: int = 0) -> str:
    """A cell's key; training seed 0 keeps the key of the caches written before seeds."""
    return f"{label}|{join}|d{delay}|n{episodes}" + (f"|s{seed}" if seed else "")


def import_results(paths: list[Path], about: dict[str, Any], episodes: int) -> dict[str, Any]:
    """The cells (by key), budgets (``<model>-s<seed>``) and latencies of committed reports
    (``.json``) of this call's task, episodes, supply and evaluation seeds: cells that other
    calls evaluated, maybe on machines whose models are gone, counted as done. A report of
    another run exits naming what differs; a cell two reports hold is taken from the later."""
    merged: dict[str, Any] = {
        "results": {}, "budgets": {}, "latency_ms": {}, "first": None, "sources": []
    }  # fmt: skip
    for path in paths:
        if not path.exists():
            sys.exit(f"--import-results: no report {path}")
        saved = json.loads(path.read_text())
        saved.setdefault("supply", saved.get("executed"))  # reports from before --supply
        wanted = {"task": about["task"], "supply": about["supply"],
                  "eval_seed": about["eval_seed"], "episodes": episodes}  # fmt: skip
        wrong = [f"{k} {saved.get(k)!r}, this call's {v!r}" for k, v in wanted.items()
                 if saved.get(k) != v]  # fmt: skip
        if wrong:
            sys.exit(f"--import-results: {path} is another run's report: " + "; ".join(wrong))
        seeds = sorted({row.get("seed", 0) for row in saved["results"]})
        for name, budget in saved["budgets"].items():
            # A one-seed report names its models without the seed.
            seeded = name.rsplit("-s", 1)[-1].isdigit() or len(seeds) != 1
            merged["budgets"][name if seeded else f"{name}-s{seeds[0]}"] = budget
        merged["results"].update({row["key"]: row for row in saved["results"]})
        for label, latency in saved["latency_ms"].items():
            merged["latency_ms"].setdefault(label, latency)
        merged["first"] = merged["first"] or saved
        # Where the cells came from, through earlier imports too.
        merged["sources"] += [
            *saved.get("imported_from", []),
            {"report": str(path), "command": saved.get("command", "?")},
        ]
    return merged


def same_model(name: str, here: dict[str, Any], imported: dict[str, Any] | None) -> dict[str, Any]:
    """The budget to report for model ``name``, loaded here and maybe also in an imported
    report: the imported one (its cells were evaluated first) where the two runs differ in
    CPU time only (a retraining by the same command on a busier machine); exits where they
    differ in anything else (its cells and this call's would be of two models)."""
    if imported is None:
        return here
    ignored = ("train_cpu_min", "machine")
    differ = {k: (imported.get(k), v) for k, v in here.items()
              if k not in ignored and imported.get(k) != v}  # fmt: skip
    if differ:
        sys.exit(f"--import-results: the imported cells of {name} are of another model than "
                 f"the one here: (imported, here) {differ}")  # fmt: skip
    return imported


def named_budgets(budgets: dict[str, Any], several: bool) -> dict[str, Any]:
    """``<model>-s<seed>`` budgets as the report names them: without the seed for one seed."""
    return budgets if several else {k.rsplit("-s", 1)[0]: b for k, b in budgets.items()}


def reported(done: dict[str, Any], episodes: int, seeds: list[int]) -> list[dict[str, Any]]:
    """The cached cells of this call: ``episodes`` episodes, one of the training ``seeds``."""
    return [
        row for key, row in done.items()
        if key.split("|")[3] == f"n{episodes}" and row.get("seed", 0) in seeds
    ]  # fmt: skip


# ---------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--task", choices=TASKS, default="pusht", help="the task (default: pusht)")
    parser.add_argument("--models", help="the trained models' folder (default: the task's)")
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes per cell")
    parser.add_argument("--cache", help="results cache, JSON lines (default: the task's)")
    parser.add_argument("--out", default=str(RESULTS), help="folder of the report")
    parser.add_argument("--quick", action="store_true", help="tiny agents, short episodes (CI)")
    parser.add_argument("--report-only", action="store_true", help="report the cache, run nothing")
    parser.add_argument("--no-sizes", action="store_true", help="skip the network-size latencies")
    parser.add_argument("--full", action="store_true", help="also DDIM 100 at d = 0 (slow)")
    parser.add_argument("--stem", help="the report's file name (default: the task's)")
    parser.add_argument("--samplers", nargs="+", help="only these sampler labels (default: all)")
    parser.add_argument("--joins", nargs="+", choices=ALL_JOINS, help="only these joinings")
    parser.add_argument(
        "--delays", type=int, nargs="+",
        help="sweep these d for every sampler and joining that has a sweep (default: each "
        "sweep's own, e.g. 0 2 4 and 1 on push-T)",
    )  # fmt: skip
    parser.add_argument(
        "--seeds", type=int, nargs="+", default=[0],
        help="training seeds: every cell for each model folder <name>-s<seed> there is "
        "(default: 0); the report gives the mean over seeds and its standard error",
    )  # fmt: skip
    parser.add_argument(
        "--import-results", nargs="+", type=Path, default=[], metavar="REPORT_JSON",
        help="committed reports (.json) of this task, episodes and supply whose cells count "
        "as done: a seed whose cells they all hold needs no model here; with --report-only, "
        "one report of their cells and the cache's (e.g. training seeds run on other machines)",
    )  # fmt: skip
    parser.add_argument(
        "--supply", type=int,
        help="each chunk supplies max(SUPPLY, d) actions (default: what the task executes "
        "per chunk synchronously); use its own --cache and --stem",
    )  # fmt: skip
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    bench = Benchmark.named(args.task)
    task = bench.task
    out, stem = Path(args.out), args.stem or stem_of(bench.name, args.quick)
    cache = out / f"{stem}_cache.jsonl" if args.quick else Path(args.cache or cache_of(bench.name))
    episodes, max_steps = (2, 30) if args.quick else (args.episodes, None)
    state_path = cache.with_suffix(".state.json")
    command = shlex.join(["python", "benchmarks/realtime.py", *(argv or sys.argv[1:])])
    about = dict(
        task=bench.name, title=TITLES[bench.name], rate_title=TITLES[task.name],
        obs_mode=bench.obs_mode,
        control_hz=task.control_hz, executed=executed(task),
        supply=executed(task) if args.supply is None else args.supply,
        score_name=task.score_key, eval_seed=EVAL_SEED,
        trained_with=TRAINED_WITH.get(bench.name, "cot-gym train"),
    )  # fmt: skip
    imported = import_results(args.import_results, about, episodes)
    if args.report_only and imported["first"]:
        kept = {k: v for k, v in imported["first"].items() if k not in ("results", "budgets")}
        cells = {**imported["results"], **load_cache(cache)}  # this machine's runs win
        several = len({row.get("seed", 0) for row in cells.values()}) > 1
        saved = {**kept, "latency_ms": imported["latency_ms"], "command": command,
                 "imported_from": imported["sources"],
                 "budgets": named_budgets(imported["budgets"], several),
                 "results": list(cells.values())}  # fmt: skip
        report({**saved, **about, **{k: kept[k] for k in ("trained_with",) if k in kept}},
               out, stem)  # fmt: skip
        return
    if args.report_only:
        if state_path.exists():
            saved = json.loads(state_path.read_text())
            saved["results"] = list(load_cache(cache).values())
        elif (out / f"{stem}.json").exists():  # no cache here: the committed results, re-rendered
            saved = {"command": "python benchmarks/realtime.py",
                     **json.loads((out / f"{stem}.json").read_text())}  # fmt: skip
        else:
            sys.exit(
                f"--report-only: nothing to report, neither a cache state {state_path} "
                f"nor a report {out / f'{stem}.json'} (--cache, --out and --stem name them)"
            )
        # How the models were trained and how many actions a chunk supplied are the run's,
        # not this call's defaults (no model is loaded and nothing runs here).
        kept = {key: saved[key] for key in ("trained_with", "supply") if key in saved}
        report({**saved, **about, **kept}, out, stem)
        return
    models = Path(args.models or MODELS[bench.name])
    by_seed, weak_by_seed, budgets = {}, {}, dict(imported["budgets"])
    imported_seeds = {row.get("seed", 0) for row in imported["results"].values()}
    for seed in args.seeds:
        by_seed[seed], trained, weak_by_seed[seed] = (
            quick_agents(bench, seed) if args.quick
            else load_agents(models, seed, required=seed not in imported_seeds)
        )  # fmt: skip
        for name, budget in trained.items():
            budgets[f"{name}-s{seed}"] = same_model(
                f"{name}-s{seed}", budget, imported["budgets"].get(f"{name}-s{seed}")
            )
    budgets = named_budgets(budgets, len(set(args.seeds) | imported_seeds) > 1)
    # Latency does not depend on the weights: any seed's agents measure it.
    seed_of_agents = next((seed for seed, a in by_seed.items() if a), args.seeds[0])
    agents, weak = by_seed.get(seed_of_agents, {}), weak_by_seed.get(seed_of_agents, {})
    if not args.quick and not any(recipe_budget(models / f"{n}-s0") for n in agents):
        about["trained_with"] = "cot-gym train"  # --models of cot-gym train runs
    # Latencies measured by an earlier call are kept (a resumed run adds the missing ones).
    resumed = state_path.exists()
    data = json.loads(state_path.read_text()) if resumed else {"latency_ms": {}, "sizes": {}}
    data["latency_ms"] = {**imported["latency_ms"], **data["latency_ms"]}
    if "latency_load" in (imported["first"] or {}):
        data.setdefault("latency_load", imported["first"]["latency_load"])
    # Only the samplers asked for: a loaded DDIM 100 model costs minutes of latency calls.
    wanted = set(args.samplers) if args.samplers else None
    if any(
        missing_latencies(agents[name], data["latency_ms"].get(label, {}))
        for label, name, *_ in SAMPLERS
        if name in agents and (wanted is None or label in wanted)
    ):  # fmt: skip
        load_before = os.getloadavg()[0]
        data["latency_ms"] = latency_table(
            agents, bench, args.quick, data["latency_ms"], weak, wanted
        )
        # The load of the first latencies measured: those added later only fill gaps.
        data.setdefault("latency_load", [load_before, os.getloadavg()[0]])
    if not data["sizes"] and not args.no_sizes:
        data["sizes"] = size_latencies(bench, args.quick)
    data.update(
        machine=describe_machine(), episodes=episodes, quick=args.quick, budgets=budgets,
        measured_delay={k: steps_for(v["switch"] / 1e3, task.control_hz)
                        for k, v in data["latency_ms"].items()}, command=command, **about,
    )  # fmt: skip
    if imported["sources"]:
        data["imported_from"] = imported["sources"]
    write_atomic(state_path, json.dumps(data, indent=1) + "\n")
    done = {**imported["results"], **load_cache(cache)}
    configs = grid(data["measured_delay"], task, args.delays and tuple(args.delays))
    if not args.full:
        configs = [c for c in configs if c not in FULL_ONLY]
    if args.quick:
        configs = [(label, join, d) for label, join, d in configs if d in (args.delays or (0, 2))]
    configs = [
        (label, join, d) for label, join, d in configs
        if (args.samplers is None or label in args.samplers)
        and (args.joins is None or join in args.joins)
    ]  # fmt: skip
    samplers = {s[0]: s for s in SAMPLERS}
    # Every seed of a cell before the next cell: a stopped call leaves whole cells.
    cells = [(config, seed) for config in configs for seed in args.seeds]
    for (label, join, delay), seed in cells:
        key = cache_key(label, join, delay, episodes, seed)
        sampler = samplers[label]
        agent = by_seed[seed].get(sampler[1])
        if key in done or agent is None:
            continue
        scores = evaluate_config(
            agent, bench, sampler, join, delay, episodes, max_steps, about["supply"],
            weak_by_seed[seed].get(sampler[1]),
        )  # fmt: skip
        line = {"key": key, "sampler": label, "join": join, "delay": delay, "seed": seed,
                **scores}  # fmt: skip
        done[key] = line
        with cache.open("a") as log:
            log.write(json.dumps(line) + "\n")
        print(f"{label} {join} d={delay} seed {seed}: {cell(scores)} ({scores['wall_s']} s)",
              flush=True)  # fmt: skip
        data["results"] = reported(done, episodes, args.seeds)
        report(data, out, stem)
    data["results"] = reported(done, episodes, args.seeds)
    report(data, out, stem)


if __name__ == "__main__":
    main()
