"""Real-time control on push-T: success and coverage against inference delay, per joining.

A robot does not wait for its policy: a chunk computed from the observation at step t
arrives d control steps later and meanwhile the env executes what the controller already
holds (`cot_gym.wrappers.runtimes`). This script measures what each method's delay costs:

1. **Latency** of one chunk at batch 1 on this CPU (the agent's default ``predict`` path),
   for the trained models and for the three U-Net sizes users train (``"small"``, the
   4.5M ``"cpu"`` preset, Diffusion Policy's 63.5M ``"dp"``), and the delay it is at
   push-T's 10 Hz: ``d = ceil(latency * 10)``.
2. **Success and coverage against d** for COT (Euler 1, midpoint 2), CFM (midpoint 4) and
   Diffusion Policy (DDIM 20, 100) under each joining (``switch``, ``ensemble``, ``rtc``,
   ``best_of_n``), evaluated with the simulated runtime at fixed d (deterministic), each
   chunk supplying ``max(2, d)`` actions (push-T's recipe executes 2; fewer than d would
   leave the robot holding still every chunk). Each method is also run at its own measured
   d. *coverage* is the mean over episodes of each episode's max coverage (Diffusion Policy's
   push-T score), *success* the share reaching coverage > 0.95.
3. **Smoothness**: the mean and the per-episode max of the executed actions' jerk (third
   difference, px per step^3), as RTC reports it.

Results are cached one configuration per line in ``--cache`` (resumable: a run skips what
is there) and reported as ``docs/results/realtime.md`` + ``.json`` + ``.png``.

    python benchmarks/realtime.py                       # the models of --models, all of it
    python benchmarks/realtime.py --report-only         # tables and figure from the cache
    python benchmarks/realtime.py --quick --out /tmp/rt # tiny agents, minutes (CI)

The models are push-T keypoint runs of ``benchmarks/pusht_recipe.py`` (``<models>/<method>-s0/
model.zip``); the budget they were trained at is read from their ``config.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _common import describe_machine, write_atomic

from cot_gym.evaluate import evaluate, realtime_record
from cot_gym.tasks import get_task
from cot_gym.wrappers import AsyncExecution, SimulatedRuntime
from cot_gym.wrappers.runtimes import steps_for

MODELS = Path("runs/realtime/recipe/rt-small-d200")
CACHE = Path("runs/realtime/cache.jsonl")
RESULTS = Path("docs/results")
EVAL_SEED = 100_000
CONTROL_HZ = 10.0
#: (label, model folder, solver, NFE); DDIM has no solver.
SAMPLERS = [
    ("COT euler-1", "cot", "euler", 1),
    ("COT midpoint-2", "cot", "midpoint", 2),
    ("CFM midpoint-4", "cfm", "midpoint", 4),
    ("DP ddim-20", "dp", None, 20),
    ("DP ddim-100", "dp", None, 100),
]
ALL_JOINS = ("switch", "ensemble", "rtc", "best_of_n")
#: What each sampler is swept over (d is added at its measured delay too): the few-step
#: flows under every joining, the slow samplers where their cost allows.
SWEEPS: dict[str, list[tuple[str, tuple[int, ...]]]] = {
    "COT midpoint-2": [(join, (0, 2, 4, 1)) for join in ALL_JOINS],
    "COT euler-1": [(join, (0, 2, 4)) for join in ("switch", "rtc", "best_of_n")],
    # rtc on the many-step samplers costs a backward pass per call: at the measured d only.
    "CFM midpoint-4": [("switch", (0, 4)), ("rtc", ())],
    "DP ddim-20": [("switch", (0, 4)), ("rtc", ())],
    "DP ddim-100": [("switch", ())],
}
#: Cells left out unless --full: DDIM 100 synchronously is 100 network calls per chunk.
FULL_ONLY = {("DP ddim-100", "switch", 0)}
N_CANDIDATES = 8
NETWORK_SIZES = ("small", "cpu", "dp")
EXECUTED = 2  # push-T's recipe: actions per chunk at d = 0


# ---------------------------------------------------------------------- agents
def load_agents(models: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """The trained agents by folder name and what they were trained with."""
    from agents import CotAgent, DiffusionAgent

    agents, budgets = {}, {}
    for name in ("cot", "cfm", "dp"):
        folder = models / f"{name}-s0"
        if not (folder / "curve.jsonl").exists():
            # Still training, or never trained: its cells wait for a later (resumed) call.
            print(f"no finished model at {folder}: its samplers are skipped", flush=True)
            continue
        cls = DiffusionAgent if name == "dp" else CotAgent
        agents[name] = cls.load(folder / "model.zip", device="cpu")
        config = json.loads((folder / "config.json").read_text())
        curve = [json.loads(line) for line in (folder / "curve.jsonl").read_text().splitlines()]
        budgets[name] = {
            "steps": curve[-1]["step"],
            "train_cpu_min": round(curve[-1]["train_cpu_s"] / 60, 1),
            "demos": config["episodes"],
            "network": f"{config['policy']} {config['policy_kwargs']}",
            "batch": config["batch_size"],
            "lr": config["lr"],
            "machine": config["machine"],
        }
    if not agents:
        sys.exit(f"no model under {models}: train them with benchmarks/pusht_recipe.py run")
    return agents, budgets


def quick_agents() -> tuple[dict[str, Any], dict[str, Any]]:
    """Tiny agents trained for a few steps on random push-T data (pipeline check only)."""
    from agents import CotAgent, DiffusionAgent

    episodes = random_episodes(get_task("pusht"), 3, 30)
    common = dict(
        horizon=16, n_obs_steps=2, n_action_steps=EXECUTED, batch_size=16, device="cpu",
        policy_kwargs={"hidden_dim": 32, "n_blocks": 1, "time_embed_dim": 8}, seed=0, verbose=0,
    )  # fmt: skip
    agents = {
        "cot": CotAgent("MlpPolicy", coupling="cot", n_clusters=4, **common),
        "cfm": CotAgent("MlpPolicy", coupling="independent", **common),
        "dp": DiffusionAgent("MlpPolicy", **common),
    }
    for agent in agents.values():
        agent.learn(episodes, n_steps=10, progress_bar=False)
    budget = {"steps": 10, "train_cpu_min": 0.0, "demos": 3, "network": "MlpPolicy (tiny)",
              "batch": 16, "lr": None, "machine": describe_machine()}  # fmt: skip
    return agents, {name: budget for name in agents}


def random_episodes(task, n: int, length: int) -> list[dict[str, np.ndarray]]:
    env, rng = task.make_env(), np.random.default_rng(0)
    episodes = []
    for i in range(n):
        obs, _ = env.reset(seed=i)
        observations, actions = [obs], []
        for _ in range(length):
            actions.append(rng.uniform(100, 400, 2).astype(np.float32))
            observations.append(env.step(actions[-1])[0])
        episodes.append({"observations": np.stack(observations), "actions": np.stack(actions)})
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
def window_of(agent: Any) -> np.ndarray:
    env = get_task("pusht").make_env()
    obs, _ = env.reset(seed=EVAL_SEED)
    return np.repeat(obs[None], agent.n_obs_steps, axis=0)


def median_ms(call, repeats: int) -> float:
    call()  # warm-up: builds the traced graph
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(1e3 * (time.perf_counter() - start))
    return float(np.median(times))


def join_calls(agent: Any, window: np.ndarray) -> dict[str, Any]:
    """One chunk request per joining, as the runtime makes it at batch 1."""
    target = agent.predict_chunks(window)
    weights = np.linspace(1, 0, agent.horizon)
    candidates = np.repeat(window[None], N_CANDIDATES, axis=0)
    return {
        "switch": lambda: agent.predict_chunks(window),
        "rtc": lambda: agent.predict_inpainted(window, target, weights),
        "best_of_n": lambda: agent.predict_chunks(candidates),
    }


def latency_table(
    agents: dict[str, Any], quick: bool, done: dict[str, Any]
) -> dict[str, dict[str, Any]]:
    """Batch-1 latency (ms) per sampler and joining (ensemble's call is switch's), for the
    samplers of ``agents`` not in ``done`` (measured by an earlier call)."""
    out = dict(done)
    for label, name, solver, nfe in SAMPLERS:
        if name not in agents or label in out:
            continue
        agent = agents[name]
        set_sampler(agent, solver, nfe)
        eager_only(agent, nfe, quick)
        repeats = 3 if quick or nfe >= 100 else 15
        calls = join_calls(agent, window_of(agent))
        out[label] = {join: median_ms(call, repeats) for join, call in calls.items()}
        out[label]["ensemble"] = out[label]["switch"]
        out[label]["path"] = predict_path(agent)
        print(f"latency {label}: {json.dumps(out[label])}",
              flush=True)  # fmt: skip
    return out


def size_latencies(quick: bool) -> dict[str, dict[str, Any]]:
    """Batch-1 chunk latency (ms) of untrained U-Nets of each size users train."""
    from agents import CotAgent, DiffusionAgent

    episodes = random_episodes(get_task("pusht"), 2, 20)
    out = {}
    for preset in ("tiny",) if quick else NETWORK_SIZES:
        common = dict(
            horizon=16, n_obs_steps=2, n_action_steps=EXECUTED, batch_size=4, device="cpu",
            policy_kwargs={"preset": preset}, seed=0, verbose=0,
        )  # fmt: skip
        flow = CotAgent("UnetPolicy", coupling="independent", **common).learn(
            episodes, n_steps=1, progress_bar=False
        )
        dp = DiffusionAgent("UnetPolicy", **common).learn(episodes, n_steps=1, progress_bar=False)
        window = window_of(flow)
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


def evaluate_config(agent, sampler, join, delay, episodes, max_steps) -> dict[str, Any]:
    _, _, solver, nfe = sampler
    set_sampler(agent, solver, nfe)
    eager_only(agent, nfe, quick=False)
    execution = AsyncExecution(
        join=join, n_action_steps=max(EXECUTED, delay), n_candidates=N_CANDIDATES
    )
    runtime = RecordingRuntime(agent, delay, execution, CONTROL_HZ)
    task = get_task("pusht")
    if max_steps is not None:
        task = dataclasses.replace(task, max_episode_steps=max_steps)
    seeds = list(range(EVAL_SEED, EVAL_SEED + episodes))
    start = time.perf_counter()
    # tv_max_iter=0: no trajectory variance (not reported here; its compile costs minutes).
    result = evaluate(
        runtime, task, seeds=seeds, n_envs=episodes, vectorization="sync", tv_max_iter=0
    )
    record = realtime_record(runtime)
    return {
        "coverage": result.mean_score,
        "success": result.success_rate,
        "episode_coverage": [e.score for e in result.episodes],
        **jerk(runtime.episodes),
        "chunk_calls": len(record["latencies_ms"]),
        "wall_s": round(time.perf_counter() - start, 1),
    }


def grid(measured: dict[str, int]) -> list[tuple[str, str, int]]:
    """(sampler label, join, d) in priority order: every method at its own measured d and
    at d = 0 first, then the sweeps, DDIM 100 at d = 0 (the costliest cell) last."""
    first, sweeps, last = [], [], []
    for label, sweeps_of in SWEEPS.items():
        if label not in measured:
            continue
        for join, delays in sweeps_of:
            for d in sorted({0, measured[label]} if join == "switch" else {measured[label]}):
                (last if (label, d) == ("DP ddim-100", 0) else first).append((label, join, d))
            sweeps += [(label, join, d) for d in delays]
    return list(dict.fromkeys(first + sweeps + last))


def load_cache(path: Path) -> dict[str, Any]:
    if not path.exists():
        return {}
    lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return {line["key"]: line for line in lines}


def cache_key(label: str, join: str, delay: int, episodes: int) -> str:
    return f"{label}|{join}|d{delay}|n{episodes}"


# ---------------------------------------------------------------------- report
def keeps(points: dict[int, dict[str, Any]], metric: str, up_to: int) -> str:
    base = points.get(0)
    later = [points[d] for d in sorted(points) if 0 < d <= up_to]
    if base is None or not later:
        return "not measured"
    values = ", ".join(f"d={d}: {points[d][metric]:.2f}" for d in sorted(points) if d <= up_to)
    if base[metric] == 0:
        return f"is 0 already at d = 0, nothing to keep ({values})"
    worst = min(p[metric] for p in later)
    verdict = "keeps" if worst >= base[metric] - 0.05 else "does not keep"
    return f"{verdict} it ({values})"


def report(data: dict[str, Any], out: Path, stem: str) -> None:
    rows = data["results"]
    measured = data["measured_delay"]
    lines = [
        "# Real-time control on push-T: success against inference delay",
        "",
        f"Written by `python benchmarks/realtime.py{' --quick' if data['quick'] else ''}`. "
        f"Machine: {data['machine']}. Evaluation: {data['episodes']} held-out seeds "
        f"({EVAL_SEED}-{EVAL_SEED + data['episodes'] - 1}), fresh seeded noise per chunk, the "
        f"simulated runtime at fixed d (deterministic), each chunk supplying max(2, d) actions, "
        "the last action held when none remains, the first chunk of an episode awaited. "
        "*coverage* = mean over episodes of each episode's max coverage; *success* = share of "
        "episodes with coverage > 0.95. Delays d are control steps at push-T's 10 Hz (100 ms).",
        "",
        (
            "Models: tiny agents trained for a few steps on random actions (a pipeline check: "
            "the numbers mean nothing):"
            if data["quick"]
            else "Models (all trained with `benchmarks/pusht_recipe.py run`, same demos, "
            "network and budget; far below the recipe's 30k steps, so success is low at "
            "every d and coverage is the informative number):"
        ),
        "",
        "| model | steps | train CPU min | demos | network | batch | lr |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, b in data["budgets"].items():
        lines.append(f"| {name} | {b['steps']} | {b['train_cpu_min']} | {b['demos']} | "
                     f"{b['network']} | {b['batch']} | {b['lr']} |")  # fmt: skip
    lines += [
        "",
        "## The delay each method really has here",
        "",
        "Median wall time of one chunk request at batch 1 (default `predict` path, one torch "
        "thread, while other jobs shared the 2 cores: treat them as upper bounds; `rtc` "
        "always runs eagerly, it needs gradients), and the delay at 10 Hz, "
        "`d = ceil(latency / 100 ms)`. On a shared machine they vary several-fold between "
        "calls of this script (the rtc and best_of_n rows most); the fixed-d cells below do "
        "not depend on them:",
        "",
        "| sampler | path | switch / ensemble ms | rtc ms | best_of_n (8) ms | d (switch) | "
        "d (rtc) |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, lat in data["latency_ms"].items():
        lines.append(
            f"| {label} | {lat['path']} | {lat['switch']:.1f} | {lat['rtc']:.1f} | "
            f"{lat['best_of_n']:.1f} | "
            f"{steps_for(lat['switch'] / 1e3, CONTROL_HZ)} | "
            f"{steps_for(lat['rtc'] / 1e3, CONTROL_HZ)} |"
        )
    if data.get("sizes"):
        lines += [
            "",
            "Chunk latency (ms, batch 1) of the U-Net sizes users train, untrained weights "
            "(latency does not depend on them): the flows on the default path, DDIM eagerly "
            "(graphs of its 10-100 unrolled calls take minutes to build for the 63.5M U-Net); "
            "in brackets the delay at 10 Hz:",
            "",
            "| preset | parameters | euler-1 | midpoint-2 | midpoint-4 | ddim-10 | ddim-20 | "
            "ddim-100 |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for preset, row in data["sizes"].items():
            cells = [
                f"{row[k]:.0f} ({steps_for(row[k] / 1e3, CONTROL_HZ)})"
                for k in ("euler-1", "midpoint-2", "midpoint-4", "ddim-10", "ddim-20", "ddim-100")
            ]
            lines.append(f"| {preset} | {row['parameters'] / 1e6:.1f}M | " + " | ".join(cells)
                         + " |")  # fmt: skip
    lines += [
        "",
        "## Coverage / success against d",
        "",
        "Each cell: coverage / success. **Bold**: the method's measured d (switch's latency). "
        "A dash: not run.",
        "",
    ]
    delays = sorted({r["delay"] for r in rows})
    lines += [
        "| sampler | join | " + " | ".join(f"d={d}" for d in delays) + " |",
        "|---|---|" + "---|" * len(delays),
    ]
    for label, *_ in SAMPLERS:
        for join in ALL_JOINS:
            points = {r["delay"]: r for r in rows if r["sampler"] == label and r["join"] == join}
            if not points:
                continue
            cells = []
            for d in delays:
                if d not in points:
                    cells.append("—")
                    continue
                cell = f"{points[d]['coverage']:.3f} / {points[d]['success']:.2f}"
                cells.append(f"**{cell}**" if d == measured[label] else cell)
            lines.append(f"| {label} | {join} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## At each method's own delay",
        "",
        "Each joining at the delay its own request costs here (`rtc`'s backward pass and "
        "`best_of_n`'s batch make a request slower than `switch`'s):",
        "",
        "| sampler | join | own d | coverage / success there |",
        "|---|---|---|---|",
    ]
    for label, lat in data["latency_ms"].items():
        for join in ALL_JOINS:
            own = steps_for(lat[join] / 1e3, CONTROL_HZ)
            hit = [r for r in rows if (r["sampler"], r["join"], r["delay"]) == (label, join, own)]
            if any(r["sampler"] == label and r["join"] == join for r in rows):
                cell = f"{hit[0]['coverage']:.3f} / {hit[0]['success']:.2f}" if hit else "not run"
                lines.append(f"| {label} | {join} | {own} | {cell} |")
    lines += ["", "## Does COT keep its d = 0 success up to d = 4?", ""]
    for label in ("COT midpoint-2", "COT euler-1"):
        for join in ("rtc", "best_of_n"):
            points = {r["delay"]: r for r in rows if r["sampler"] == label and r["join"] == join}
            switch0 = next((r for r in rows if r["sampler"] == label and r["join"] == "switch"
                            and r["delay"] == 0), None)  # fmt: skip
            if switch0 is not None:
                points.setdefault(0, switch0)  # at d = 0 nothing is in flight to join
            lines.append(
                f"- {label} with `{join}`: success {keeps(points, 'success', 4)}; coverage "
                f"{keeps(points, 'coverage', 4)}."
            )
    lines += [
        "",
        "(*keeps* = no d in 1..4 more than 0.05 below d = 0; with "
        f"{data['episodes']} episodes one episode is {1 / data['episodes']:.2f} of success.)",
        "",
        "## Smoothness",
        "",
        "Jerk of the executed actions (third difference, px / step^3): mean over all steps / "
        "mean of each episode's max.",
        "",
        "| sampler | join | " + " | ".join(f"d={d}" for d in delays) + " |",
        "|---|---|" + "---|" * len(delays),
    ]
    for label, *_ in SAMPLERS:
        for join in ALL_JOINS:
            points = {r["delay"]: r for r in rows if r["sampler"] == label and r["join"] == join}
            if points:
                cells = [f"{points[d]['jerk_mean']:.1f} / {points[d]['jerk_max']:.0f}"
                         if d in points else "—" for d in delays]  # fmt: skip
                lines.append(f"| {label} | {join} | " + " | ".join(cells) + " |")
    lines += ["", f"![coverage against delay]({stem}.png)", ""]
    write_atomic(out / f"{stem}.md", "\n".join(lines))
    write_atomic(out / f"{stem}.json", json.dumps(data, indent=1) + "\n")
    plot(data, out / f"{stem}.png")


def plot(data: dict[str, Any], path: Path) -> None:
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, measured = data["results"], data["measured_delay"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, label_filter, title in (
        (axes[0], lambda lab, j: j == "switch", "every method, switch"),
        (axes[1], lambda lab, j: lab.startswith("COT midpoint"), "COT midpoint-2, each joining"),
    ):
        for label, *_ in SAMPLERS:
            for join in ALL_JOINS:
                if not label_filter(label, join):
                    continue
                points = sorted((r["delay"], r["coverage"]) for r in rows
                                if r["sampler"] == label and r["join"] == join)  # fmt: skip
                if not points:
                    continue
                d, cov = zip(*points, strict=True)
                (line,) = ax.plot(d, cov, marker="o", label=f"{label} {join}")
                if measured[label] in d:
                    ax.plot([measured[label]], [cov[d.index(measured[label])]], marker="*",
                            markersize=16, color=line.get_color())  # fmt: skip
        ax.set_title(title)
        ax.set_xlabel("delay d [control steps at 10 Hz]  (star: the method's measured d)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("push-T mean max coverage")
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    write_atomic(path, buffer.getvalue())


# ---------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--models", default=str(MODELS), help="pusht_recipe run folder")
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes per cell")
    parser.add_argument("--cache", default=str(CACHE), help="results cache (JSON lines)")
    parser.add_argument("--out", default=str(RESULTS), help="folder of the report")
    parser.add_argument("--quick", action="store_true", help="tiny agents, short episodes (CI)")
    parser.add_argument("--report-only", action="store_true", help="report the cache, run nothing")
    parser.add_argument("--no-sizes", action="store_true", help="skip the network-size latencies")
    parser.add_argument("--full", action="store_true", help="also DDIM 100 at d = 0 (slow)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    out, stem = Path(args.out), "realtime_quick" if args.quick else "realtime"
    cache = Path(args.cache) if not args.quick else out / "realtime_quick_cache.jsonl"
    episodes, max_steps = (2, 30) if args.quick else (args.episodes, None)
    state_path = cache.with_suffix(".state.json")
    if args.report_only:
        data = json.loads(state_path.read_text())
        data["results"] = list(load_cache(cache).values())
        report(data, out, stem)
        return
    agents, budgets = quick_agents() if args.quick else load_agents(Path(args.models))
    # Latencies measured by an earlier call are kept (a resumed run adds the missing ones).
    resumed = state_path.exists()
    data = json.loads(state_path.read_text()) if resumed else {"latency_ms": {}, "sizes": {}}
    data["latency_ms"] = latency_table(agents, args.quick, data["latency_ms"])
    if not data["sizes"] and not args.no_sizes:
        data["sizes"] = size_latencies(args.quick)
    data.update(
        machine=describe_machine(), episodes=episodes, quick=args.quick, budgets=budgets,
        measured_delay={k: steps_for(v["switch"] / 1e3, CONTROL_HZ)
                        for k, v in data["latency_ms"].items()},
    )  # fmt: skip
    write_atomic(state_path, json.dumps(data, indent=1) + "\n")
    done = load_cache(cache)
    configs = grid(data["measured_delay"])
    if not args.full:
        configs = [c for c in configs if c not in FULL_ONLY]
    if args.quick:
        configs = [(label, join, d) for label, join, d in configs if d in (0, 2)]
    samplers = {s[0]: s for s in SAMPLERS}
    for label, join, delay in configs:
        key = cache_key(label, join, delay, episodes)
        if key in done:
            continue
        sampler = samplers[label]
        scores = evaluate_config(agents[sampler[1]], sampler, join, delay, episodes, max_steps)
        line = {"key": key, "sampler": label, "join": join, "delay": delay, **scores}
        done[key] = line
        with cache.open("a") as log:
            log.write(json.dumps(line) + "\n")
        print(f"{label} {join} d={delay}: coverage {scores['coverage']:.3f} success "
              f"{scores['success']:.2f} ({scores['wall_s']} s)", flush=True)  # fmt: skip
        data["results"] = [r for r in done.values() if r["key"].endswith(f"|n{episodes}")]
        report(data, out, stem)
    data["results"] = [r for r in done.values() if r["key"].endswith(f"|n{episodes}")]
    report(data, out, stem)


if __name__ == "__main__":
    main()
