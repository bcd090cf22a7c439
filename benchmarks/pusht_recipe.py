"""The push-T training recipe, measured: learning curves of COT, CFM and Diffusion Policy.

Each ``run`` trains one agent on push-T expert demos and, every ``--eval-every`` steps,
evaluates the EMA network on 50 held-out seeds (100000-100049, fresh seeded noise per
chunk): mean max coverage (Diffusion Policy's push-T score) and success rate (coverage >
0.95), at midpoint NFE 2 and Euler NFE 1 for flows, DDIM 20 and 100 for Diffusion Policy.
Each point records the training steps and the CPU seconds the training itself used
(``time.process_time`` of this process, evaluation excluded), so curves from runs that
shared the machine compare on CPU time; wall time is recorded too. A run is one process
with one torch thread and batches built in-process, so "60 CPU minutes" means one core.

A run longer than one sitting is split with ``--stop-at STEP`` and continued with
``--resume`` (same settings): the checkpoint carries the optimiser, EMA and learning-rate
schedule, so the continued run trains exactly as one uninterrupted call would.

``report`` gathers every run under ``--out`` into ``docs/results/pusht_recipe.md``, a JSON
twin and a PNG of the curves (coverage vs steps and vs CPU minutes). ``samplers`` grades
each run's latest model on the whole sampler grid, ``execution`` with 8, 4 or 2 of each
chunk's actions executed before the next prediction, ``couplings`` measures how much each
coupling shortens the (noise, chunk) pairs, ``straightness`` how far each flow's Euler NFE 1
chunk lands from the dopri5 chunk of the same noise.

Examples::

    python benchmarks/pusht_recipe.py run --name mlp512 --method cot --episodes 500 \\
        --policy-kwargs '{"hidden_dim": 512, "n_blocks": 4}' --steps 60000
    python benchmarks/pusht_recipe.py report
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _common import describe_machine, kept_notes, write_atomic
from _pair_costs import mean_pair_cost, record_crossing_pairs
from _recipe_report import (
    NOTES_MARKER,
    UNTRAINED_ARGS,
    _cell,
    _execution_table,
    _headline,
    _name,
    _plot,
    _sampler_table,
    load_runs,
    merge_committed,
)
from stable_baselines3.common.callbacks import BaseCallback

RUNS = Path("runs/pusht_recipe")
RESULTS = Path("docs/results")
EVAL_SEED = 100_000
METHODS = {"cot": "cot", "cfm": "independent", "ot": "ot", "dp": "dp"}
FLOW_SAMPLERS = [("midpoint", 2), ("euler", 1)]
DP_SAMPLERS = [("ddim", 20), ("ddim", 100)]
#: Samplers a curve evaluates only where a call stops, not at every checkpoint: DDIM 100
#: is 100 network calls a chunk, which at 2 executed actions is most of a run's evaluation.
FINAL_ONLY = {("ddim", 100)}
#: The grids ``samplers`` evaluates each finished run's model on.
FLOW_GRID = [("euler", 1), ("euler", 2), ("midpoint", 2), ("midpoint", 4), ("midpoint", 10)]
DP_GRID = [("ddim", 2), ("ddim", 4), ("ddim", 10), ("ddim", 20), ("ddim", 100)]
#: Actions executed per chunk that ``execution`` compares.
EXECUTED_STEPS = (8, 4, 2)
EPISODE_STEPS_HELP = "end evaluation episodes after this many env steps (default: push-T's 300)"
#: (coupling, K, batch size) rows of the ``couplings`` diagnostic.
COUPLING_GRID = [
    ("independent", 64, 64), ("ot", 64, 64), ("cot", 8, 64), ("cot", 16, 64), ("cot", 64, 64),
    ("independent", 64, 256), ("ot", 64, 256), ("cot", 1, 256), ("cot", 8, 256),
    ("cot", 64, 256), ("cot", 256, 256), ("independent", 64, 1024), ("cot", 16, 1024),
    ("cot", 64, 1024),
]  # fmt: skip


class CurveRecorder(BaseCallback):
    """Every ``every`` steps (and at the end), evaluate and append a point to ``path``.

    ``evaluate_fn(model, final)`` returns the point's scores; ``final`` is true at step
    ``n_steps``, where this call stops.
    """

    def __init__(
        self, every: int, n_steps: int, evaluate_fn, path: Path, resumed_from: dict | None = None
    ) -> None:
        super().__init__()
        self.every, self.n_steps, self.evaluate_fn, self.path = every, n_steps, evaluate_fn, path
        self.eval_cpu = 0.0
        # A resumed run's clocks continue from its last recorded point.
        done_cpu, done_wall = (
            (0.0, 0.0) if resumed_from is None
            else (resumed_from["train_cpu_s"], resumed_from["wall_s"])
        )  # fmt: skip
        self.start_cpu = time.process_time() - done_cpu
        self.start_wall = time.perf_counter() - done_wall

    def _on_step(self) -> bool:
        step = self.model.num_timesteps
        if step % self.every == 0 or step == self.n_steps:
            train_cpu = time.process_time() - self.start_cpu - self.eval_cpu
            train_wall = time.perf_counter() - self.start_wall
            before = time.process_time()
            scores = self.evaluate_fn(self.model, step == self.n_steps)
            self.eval_cpu += time.process_time() - before
            point = {"step": step, "train_cpu_s": train_cpu, "wall_s": train_wall, **scores}
            with self.path.open("a") as log:
                log.write(json.dumps(point) + "\n")
            print(json.dumps(point), flush=True)
            # The latest checkpoint, so a run stopped early can still be graded.
            self.model.save(self.path.parent / "model.zip")
        return True


def evaluate_samplers(
    agent, samplers, episodes: int, obs_mode: str, episode_steps: int | None = None
) -> dict[str, Any]:
    """Coverage, success and trajectory variance at each sampler on the held-out seeds;
    ``episode_steps`` ends the episodes before push-T's time limit (quick checks)."""
    from dataclasses import replace

    from cot_gym.tasks import get_task
    from cot_gym.train import evaluate_agent

    task = get_task("pusht")
    if episode_steps is not None:
        task = replace(task, max_episode_steps=episode_steps)
    scores: dict[str, Any] = {}
    for solver, nfe in samplers:
        if solver != "ddim":
            agent.solver = solver
        agent.nfe = nfe
        result = evaluate_agent(
            agent, task, obs_mode, episodes, n_envs=10, seed=EVAL_SEED, vectorization="sync"
        )
        label = f"{solver}-{nfe}"
        scores[label] = {
            "coverage": result.mean_score,
            "success": result.success_rate,
            "trajectory_variance": result.trajectory_variance,
            # Each episode's max coverage: how far the failures end from the 0.95 line.
            "episode_coverage": [e.score for e in result.episodes],
        }
    return scores


def curve_evaluation(samplers, args: argparse.Namespace):
    """The ``CurveRecorder`` evaluation: every sampler where the call stops, the samplers
    outside ``FINAL_ONLY`` at the checkpoints before (and at the stop too with
    ``--no-final-samplers``)."""

    def evaluate(agent, final: bool) -> dict[str, Any]:
        with_final_only = final and args.final_samplers
        chosen = [s for s in samplers if with_final_only or s not in FINAL_ONLY]
        return evaluate_samplers(agent, chosen, args.eval_episodes, args.obs, args.episode_steps)

    return evaluate


def demo_dataset(obs: str, episodes: int, pool: int, root: Path, jobs: int = 1) -> Any:
    """The first ``episodes`` of a pool of expert demos (seeds 0, 1, ...), collected once
    (in ``jobs`` processes), as a ``minari.MinariDataset`` read when `learn` is given it: a
    run then holds the demos once, in `agents.data.Demonstrations` (pixel demos are GBs),
    not a list of them too."""
    import minari

    from cot_gym.train import ensure_dataset

    if episodes > pool:
        raise ValueError(f"--episodes {episodes} exceeds the demo pool of {pool}")
    folder = ensure_dataset(
        "pusht", obs, dataset_id=f"cot_gym/pusht-{obs}-pool{pool}-v0", episodes=pool,
        root=root, progress=False, jobs=jobs,
    )  # fmt: skip
    return minari.MinariDataset(folder / "data", episode_indices=np.arange(episodes))


def demo_episodes(obs: str, episodes: int, pool: int, root: Path) -> list[dict[str, Any]]:
    """`demo_dataset`'s episodes read into a list of episode dicts."""
    return [
        {"observations": ep.observations, "actions": ep.actions}
        for ep in demo_dataset(obs, episodes, pool, root).iterate_episodes()
    ]


def gamma_setting(text: str) -> float | str:
    """``--gamma`` as `agents.config.CotConfig` takes it: ``"adaptive"`` or a number."""
    return text if text == "adaptive" else float(text)


def run(args: argparse.Namespace) -> None:
    from agents import CotAgent, DiffusionAgent

    torch.set_num_threads(args.threads)
    out = Path(args.out) / args.name / f"{args.method}-s{args.seed}"
    out.mkdir(parents=True, exist_ok=True)
    curve = out / "curve.jsonl"
    dataset = demo_dataset(args.obs, args.episodes, args.pool, Path(args.out) / "datasets")
    if args.resume:
        resume(args, out, dataset)
        return
    curve.unlink(missing_ok=True)
    common = dict(
        horizon=args.horizon,
        n_obs_steps=args.n_obs_steps,
        n_action_steps=args.n_action_steps,
        batch_size=args.batch_size,
        learning_rate=args.lr,
        policy_kwargs=json.loads(args.policy_kwargs),
        device="cpu",
        seed=args.seed,
        verbose=0,
    )
    if args.lr_warmup_steps is not None:
        common["lr_warmup_steps"] = args.lr_warmup_steps
    # The schedule spans --steps even when --stop-at ends this call early.
    common["lr_schedule_steps"] = args.steps
    stop = args.steps if args.stop_at is None else args.stop_at
    if not 0 < stop <= args.steps:
        sys.exit(f"--stop-at must be in 1..--steps ({args.steps}), got {stop}")
    if args.method == "dp" and (args.time_beta, args.coupling_batch) != (None, None):
        sys.exit("--time-beta and --coupling-batch apply to flows, not Diffusion Policy")
    if args.method != "cot" and (args.rows_per_cluster, args.gamma) != (None, None):
        sys.exit("--rows-per-cluster and --gamma apply to COT only")
    if args.method == "dp":
        agent = DiffusionAgent(args.policy, nfe=20, **common)
        samplers = DP_SAMPLERS
    else:
        extra = {} if args.n_clusters is None else {"n_clusters": args.n_clusters}
        if args.time_beta is not None:
            extra["time_beta"] = tuple(args.time_beta)
        if args.coupling_batch is not None:
            extra["coupling_batch_size"] = args.coupling_batch
        if args.rows_per_cluster is not None:
            extra["rows_per_cluster"] = args.rows_per_cluster
        if args.gamma is not None:
            extra["gamma"] = gamma_setting(args.gamma)
        agent = CotAgent(args.policy, coupling=METHODS[args.method], **extra, **common)
        samplers = FLOW_SAMPLERS
    config = {
        **vars(args),
        "demo_steps": int(dataset.total_steps),
        "machine": describe_machine(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
    write_atomic(out / "config.json", json.dumps(config, indent=2) + "\n")
    recorder = CurveRecorder(
        args.eval_every,
        stop,
        curve_evaluation(samplers, args),
        curve,
    )
    agent.learn(dataset, stop, callback=recorder, progress_bar=False)
    agent.save(out / "model.zip")


#: Run arguments that do not change what a run trains (a resumed run may differ in them).
def resume(args: argparse.Namespace, out: Path, dataset: Any) -> None:
    """Continue the run in ``out`` from its latest checkpoint to ``args.steps``.

    The checkpoint holds the optimiser, EMA and learning-rate schedule, so the continued run
    is the run that was stopped (`agents.common.training`); curve points after the
    checkpoint (evaluated but not saved) are dropped and re-evaluated.
    """
    import agents

    config_path, model_path, curve = out / "config.json", out / "model.zip", out / "curve.jsonl"
    if not (config_path.exists() and model_path.exists() and curve.exists()):
        sys.exit(f"--resume: no stopped run in {out} (config.json, model.zip, curve.jsonl)")
    saved = json.loads(config_path.read_text())
    differ = {
        key: (saved.get(key), value)
        for key, value in vars(args).items()
        if key not in UNTRAINED_ARGS and saved.get(key) != value
    }
    if differ:
        sys.exit(f"--resume: the run in {out} was trained with other settings (saved, given): "
                 f"{differ}")  # fmt: skip
    agent = agents.load(model_path, device="cpu")
    points = [json.loads(line) for line in curve.read_text().splitlines() if line]
    points = [p for p in points if p["step"] <= agent.num_timesteps]
    if not points or points[-1]["step"] != agent.num_timesteps:
        sys.exit(f"--resume: {curve} has no point at the checkpoint's step {agent.num_timesteps}")
    stop = args.steps if args.stop_at is None else args.stop_at
    if not agent.num_timesteps < stop <= args.steps:
        sys.exit(f"--resume: the run in {out} is at step {agent.num_timesteps}; nothing to "
                 f"train up to step {stop} of {args.steps}")  # fmt: skip
    write_atomic(curve, "".join(json.dumps(p) + "\n" for p in points))
    saved.setdefault("resumed", []).append(
        {"step": agent.num_timesteps, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    )
    write_atomic(config_path, json.dumps(saved, indent=2) + "\n")
    samplers = DP_SAMPLERS if args.method == "dp" else FLOW_SAMPLERS
    recorder = CurveRecorder(
        args.eval_every,
        stop,
        curve_evaluation(samplers, args),
        curve,
        resumed_from=points[-1],
    )
    agent.learn(
        dataset, stop - agent.num_timesteps, callback=recorder, progress_bar=False,
        reset_num_timesteps=False,
    )  # fmt: skip
    agent.save(model_path)


def coupling_costs(args: argparse.Namespace) -> None:
    """Mean ``||x0 - x1||^2`` of the pairs each coupling builds on the recipe's demos.

    Minibatch OT straightens the flow only as far as it shortens the pairs: this measures, on
    the training batches themselves (no network involved), how much shorter OT and COT make
    them than independent pairing, for several K and batch sizes.
    """
    from agents import CotAgent
    from agents.data import Demonstrations

    demos = Demonstrations.from_dataset(
        demo_dataset(args.obs, args.episodes, args.pool, Path(args.out) / "datasets")
    )
    rows = []
    for coupling, k, batch_size in COUPLING_GRID:
        agent = CotAgent(args.policy, coupling=coupling, n_clusters=k, batch_size=batch_size,
                         device="cpu", seed=0, verbose=0)  # fmt: skip
        windows = agent._setup(demos)
        builder = agent._batch_builder(windows, agent._prepare_training(windows))
        crossing = record_crossing_pairs(builder.coupling)
        cost = mean_pair_cost(builder, args.batches, args.seed)
        sharing = residual = None
        if builder.conditions is not None:
            # The condition variance the clusters leave unexplained: how unlike one another
            # the observations COT treats as "the same condition" still are.
            features = agent.condition_features(windows)
            spread = ((features - features.mean(0)) ** 2).sum()
            residual = float(((features - builder.conditions) ** 2).sum() / spread)
            # Expected batch rows in a row's own cluster: 1 + (B - 1) * sum_k p_k^2.
            _, counts = np.unique(builder.conditions, axis=0, return_counts=True)
            p = counts / counts.sum()
            sharing = float(1 + (batch_size - 1) * np.sum(p**2))
        rows.append(
            {
                "coupling": coupling,
                "n_clusters": k if coupling == "cot" else None,
                "batch_size": batch_size,
                "pair_cost": cost,
                "batch_per_cluster": sharing,
                "within_cluster_variance": residual,
                "cross_cluster_pairs": float(np.mean(crossing)) if crossing else None,
            }
        )
        print(rows[-1], flush=True)
    independent = {r["batch_size"]: r["pair_cost"] for r in rows if r["coupling"] == "independent"}
    lines = [
        "Mean squared distance `||x0 - x1||^2` of the (noise, chunk) pairs each coupling builds "
        f"on the recipe's demos ({args.episodes} demos, {args.obs} obs, chunks of "
        f"{agent.config.horizon} x 2 normalised actions = {2 * agent.config.horizon}-D), "
        f"mean over {args.batches} training batches:",
        "",
        "| coupling | K | batch | mean squared pair distance | vs independent "
        "| batch rows per cluster | condition variance left within clusters "
        "| pairs across clusters |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ratio = r["pair_cost"] / independent[r["batch_size"]]
        share = "" if r["batch_per_cluster"] is None else f"{r['batch_per_cluster']:.1f}"
        left = r["within_cluster_variance"]
        left = "" if left is None else f"{left:.3f}"
        cross = r["cross_cluster_pairs"]
        cross = "" if cross is None else f"{100 * cross:.1f} %"
        lines.append(
            f"| {r['coupling']} | {r['n_clusters'] or ''} | {r['batch_size']} | "
            f"{r['pair_cost']:.2f} | {ratio:.3f} | {share} | {left} | {cross} |"
        )
    RESULTS.mkdir(parents=True, exist_ok=True)
    write_atomic(RESULTS / "pusht_recipe_couplings.md", "\n".join(lines) + "\n")
    write_atomic(RESULTS / "pusht_recipe_couplings.json", json.dumps(rows, indent=2) + "\n")
    print("\n".join(lines))


def sampler_grid(args: argparse.Namespace) -> None:
    """Evaluate each run's latest model (saved at every checkpoint) on the sampler grid.

    Separates the two things a few-step score mixes: how good the learned policy is (the
    score at NFE 10) and how much of it a one- or two-step sampler keeps. Results go to
    ``samplers.json`` beside each model; a model already evaluated at its step is skipped.
    """
    import agents

    torch.set_num_threads(1)
    for model in sorted(Path(args.out).glob(f"{args.runs}/model.zip")):
        target = model.parent / "samplers.json"
        agent = agents.load(model, device="cpu")
        if target.exists() and json.loads(target.read_text())["step"] == agent.num_timesteps:
            continue
        config = json.loads((model.parent / "config.json").read_text())
        grid = DP_GRID if config["method"] == "dp" else FLOW_GRID
        scores = evaluate_samplers(
            agent, grid, args.eval_episodes, config["obs"], args.episode_steps
        )
        record = {"step": agent.num_timesteps, "episode_steps": args.episode_steps,
                  "scores": scores}  # fmt: skip
        write_atomic(target, json.dumps(record, indent=2) + "\n")
        print(model, json.dumps(record), flush=True)


#: The few-step samplers `straightness` compares with dopri5 from the same noise.
STRAIGHTNESS_SAMPLERS = [("euler", 1), ("midpoint", 2)]


def held_out_windows(
    obs: str, episodes: int, windows: int, root: Path, layout: tuple[int, int, int]
) -> dict[str, np.ndarray]:
    """``windows`` observation windows (env units) drawn, seeded, from expert demos on the
    first ``episodes`` evaluation seeds (``EVAL_SEED`` on): observations no run trains on.
    ``layout`` is ``(horizon, n_obs_steps, n_action_steps)``."""
    import minari

    from agents.data import Demonstrations, WindowDataset
    from cot_gym.train import ensure_dataset

    folder = ensure_dataset(
        "pusht", obs, dataset_id=f"cot_gym/pusht-{obs}-heldout{EVAL_SEED}-{episodes}-v0",
        episodes=episodes, root=root, seed=EVAL_SEED, progress=False,
    )  # fmt: skip
    demos = Demonstrations.from_dataset(minari.MinariDataset(folder / "data"))
    all_windows = WindowDataset(demos, *layout)
    picked = np.random.default_rng(0).choice(len(all_windows), windows, replace=False)
    rows = all_windows.obs_rows(np.sort(picked))
    return {key: value[rows] for key, value in demos.observations.items()}


def straightness_record(
    agent: Any, windows: dict[str, np.ndarray], episodes: int, seed: int
) -> dict[str, Any]:
    """``agent``'s Euler NFE 1 and midpoint NFE 2 chunks against dopri5 chunks from the same
    noise on held-out ``windows`` (`held_out_windows` of ``episodes`` demos), as
    ``straightness.json`` keeps them: per sampler the distance, per dimension, dopri5's NFE
    per batch and the CPU seconds."""
    from agents.flow.straightness import chunk_straightness

    record: dict[str, Any] = {
        "step": agent.num_timesteps, "windows": len(next(iter(windows.values()))),
        "episodes": episodes,
        "units": "normalised actions (each dimension's training range mapped to [-1, 1])",
    }  # fmt: skip
    for solver, nfe in STRAIGHTNESS_SAMPLERS:
        begin = time.process_time()
        result = chunk_straightness(agent, windows, solver, nfe, seed=seed)
        record[f"{solver}-{nfe}"] = {
            "distance": result.distance,
            "per_dimension": result.per_dimension.tolist(),
            "reference_nfe": result.reference_nfe,
            "cpu_s": time.process_time() - begin,
        }
    return record


def straightness(args: argparse.Namespace) -> None:
    """Each flow run's latest model: the distance between its Euler NFE 1 (and midpoint NFE
    2) chunks and dopri5 chunks from the same noise, on held-out windows
    (`agents.flow.straightness`). Results go to ``straightness.json`` beside each model; a
    model already measured at its step is skipped."""
    import agents

    torch.set_num_threads(1)
    held_out: dict[tuple[str, tuple[int, int, int]], dict[str, np.ndarray]] = {}
    for model in sorted(Path(args.out).glob(f"{args.runs}/model.zip")):
        config = json.loads((model.parent / "config.json").read_text())
        target = model.parent / "straightness.json"
        if config["method"] == "dp":
            continue
        agent = agents.load(model, device="cpu")
        if target.exists() and json.loads(target.read_text())["step"] == agent.num_timesteps:
            continue
        layout = (agent.horizon, agent.n_obs_steps, agent.n_action_steps)
        key = (config["obs"], layout)
        if key not in held_out:
            held_out[key] = held_out_windows(
                config["obs"], args.episodes, args.windows, Path(args.out) / "datasets", layout
            )
        record = straightness_record(agent, held_out[key], args.episodes, args.seed)
        write_atomic(target, json.dumps(record, indent=2) + "\n")
        print(model, json.dumps(record), flush=True)


def execution_grid(args: argparse.Namespace) -> None:
    """Each run's latest model executing 8, 4 or 2 actions of every chunk.

    The chunk is trained once (16 rows, 2 observation frames); how many of its rows run
    before the next prediction is a choice made at evaluation. Fewer rows mean feedback
    sooner, and more predictions: more chances for a few-step sampler's error, and for a
    switch between modes, to reach the env. Same 50 seeds and samplers as the curves
    (flows: midpoint NFE 2, Euler NFE 1; Diffusion Policy: DDIM 20 and 100). Results go to
    ``execution.json`` beside each model; a model already evaluated at its step is skipped.
    """
    import dataclasses

    import agents

    torch.set_num_threads(1)
    for model in sorted(Path(args.out).glob(f"{args.runs}/model.zip")):
        config = json.loads((model.parent / "config.json").read_text())
        target = model.parent / "execution.json"
        agent = agents.load(model, device="cpu")
        if target.exists() and json.loads(target.read_text())["step"] == agent.num_timesteps:
            continue
        samplers = DP_SAMPLERS if config["method"] == "dp" else FLOW_SAMPLERS
        trained = agent.config
        scores = {}
        for steps in EXECUTED_STEPS:
            agent.config = dataclasses.replace(trained, n_action_steps=steps)
            scores[str(steps)] = evaluate_samplers(
                agent, samplers, args.eval_episodes, config["obs"], args.episode_steps
            )
        record = {"step": agent.num_timesteps, "trained_n_action_steps": trained.n_action_steps,
                  "episode_steps": args.episode_steps, "scores": scores}  # fmt: skip
        write_atomic(target, json.dumps(record, indent=2) + "\n")
        print(model, json.dumps(record), flush=True)


def report(args: argparse.Namespace) -> None:
    runs = merge_committed(load_runs(Path(args.out)), RESULTS / "pusht_recipe.json")
    if not runs:
        sys.exit(f"no runs with results under {args.out}")
    RESULTS.mkdir(parents=True, exist_ok=True)
    write_atomic(RESULTS / "pusht_recipe.json", json.dumps({"runs": runs}, indent=2) + "\n")
    _plot(runs, RESULTS / "pusht_recipe.png")
    md = RESULTS / "pusht_recipe.md"
    notes = kept_notes(md, NOTES_MARKER)
    machines = sorted({r["config"]["machine"] for r in runs})
    lines = [
        "# push-T training recipe: learning curves of COT, CFM and Diffusion Policy",
        "",
        "Written by `python benchmarks/pusht_recipe.py report` from the runs of "
        "`benchmarks/pusht_recipe.py run` (each: one process, one torch thread, batches built "
        "in-process). Machine: " + "; ".join(machines) + ". Evaluation: 50 held-out seeds "
        f"({EVAL_SEED}-{EVAL_SEED + 49}), fresh seeded noise per chunk, EMA weights. "
        "*coverage* = mean over episodes of each episode's max coverage (Diffusion Policy's "
        "push-T score); *success* = share of episodes reaching coverage > 0.95. Training CPU "
        "minutes exclude evaluation.",
        "",
        "![curves](pusht_recipe.png)",
        "",
        "## Last checkpoint of each run",
        "",
        "| run | method | seed | obs | demos | network | batch | lr | executed per chunk "
        "| steps (planned) | train CPU min | NFE 2 coverage / success "
        "| NFE 1 coverage / success |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        c, last = r["config"], r["points"][-1]
        first, second = _headline(last)
        network = c["policy"] + ("" if c["policy_kwargs"] == "{}" else f" {c['policy_kwargs']}")
        lines.append(
            f"| {_name(c)} | {c['method']} | {c['seed']} | {c['obs']} | {c['episodes']} | "
            f"{network} | {c['batch_size']} | {c['lr']:g} | {c['n_action_steps']} | "
            f"{last['step']} ({c['steps']}) | "
            f"{last['train_cpu_s'] / 60:.1f} | {first}: {_cell(last, first)} | "
            f"{second}: {_cell(last, second)} |"
        )
    lines += [
        "",
        "## Every checkpoint",
        "",
        "| run | method | seed | step | train CPU min | NFE 2 cov / succ | NFE 1 cov / succ |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        c = r["config"]
        for p in r["points"]:
            first, second = _headline(p)
            lines.append(
                f"| {_name(c)} | {c['method']} | {c['seed']} | {p['step']} | "
                f"{p['train_cpu_s'] / 60:.1f} | {_cell(p, first)} | {_cell(p, second)} |"
            )
    lines += _sampler_table(runs, (FLOW_GRID, DP_GRID))
    lines += _execution_table(runs, (FLOW_SAMPLERS, DP_SAMPLERS), EXECUTED_STEPS)
    couplings = RESULTS / "pusht_recipe_couplings.md"
    if couplings.exists():
        lines += ["", "## How much each coupling shortens the pairs", "",
                  "From `python benchmarks/pusht_recipe.py couplings`.", "",
                  couplings.read_text().rstrip()]  # fmt: skip
    write_atomic(md, "\n".join(lines) + "\n\n" + NOTES_MARKER + notes)
    print(md.read_text())


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("run", help="train one agent, evaluating checkpoints as it goes")
    p.add_argument("--name", required=True, help="recipe label (runs sharing it are compared)")
    p.add_argument("--method", choices=sorted(METHODS), default="cot")
    p.add_argument("--obs", default="keypoints", choices=["state", "keypoints", "pixels_agent_pos"])
    p.add_argument("--episodes", type=int, default=200, help="demos trained on")
    p.add_argument("--pool", type=int, default=1000, help="demos collected (seeds 0..pool-1)")
    p.add_argument("--policy", default="MlpPolicy")
    p.add_argument("--policy-kwargs", default="{}")
    p.add_argument("--horizon", type=int, default=16)
    p.add_argument("--n-obs-steps", type=int, default=2)
    p.add_argument("--n-action-steps", type=int, default=8)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--lr-warmup-steps", type=int, default=None)
    p.add_argument("--n-clusters", type=int, default=None)
    p.add_argument(
        "--time-beta",
        type=float,
        nargs=2,
        default=None,
        metavar=("A", "B"),
        help="flow times t ~ Beta(A, B) (flows only; default uniform)",
    )
    p.add_argument(
        "--coupling-batch",
        type=int,
        default=None,
        help="rows the coupling pairs together, a multiple of --batch-size (flows only)",
    )
    p.add_argument(
        "--rows-per-cluster",
        type=int,
        default=None,
        help="COT: draw each batch as groups of this many rows of one cluster (default: uniform)",
    )
    p.add_argument(
        "--gamma",
        default=None,
        help="COT's condition weight: 'adaptive' (default), a number or 'inf'",
    )
    p.add_argument("--steps", type=int, default=30_000)
    p.add_argument("--eval-every", type=int, default=5_000)
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--episode-steps", type=int, default=None, help=EPISODE_STEPS_HELP)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue this run from its latest checkpoint (same settings) to --steps",
    )
    p.add_argument(
        "--stop-at",
        type=int,
        default=None,
        metavar="STEP",
        help="stop at STEP of the --steps schedule (checkpointed; continue with --resume)",
    )
    p.add_argument(
        "--final-samplers",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="evaluate the slow samplers (DDIM 100) where the call stops; --no-final-samplers "
        "leaves them out, e.g. for a run that success_vs_nfe.py grades on its grid anyway",
    )
    p.add_argument("--out", default=str(RUNS))
    r = sub.add_parser("report", help="tables and plot from every run under --out")
    r.add_argument("--out", default=str(RUNS))
    c = sub.add_parser("couplings", help="pair lengths of each coupling on the demos")
    c.add_argument("--obs", default="keypoints", choices=["state", "keypoints"])
    c.add_argument("--episodes", type=int, default=1000)
    c.add_argument("--pool", type=int, default=1000)
    c.add_argument("--policy", default="MlpPolicy")
    c.add_argument("--batches", type=int, default=20)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--out", default=str(RUNS))
    g = sub.add_parser("samplers", help="each run's latest model on the whole sampler grid")
    g.add_argument("--eval-episodes", type=int, default=50)
    g.add_argument("--episode-steps", type=int, default=None, help=EPISODE_STEPS_HELP)
    g.add_argument("--runs", default="*/*", help="glob of run folders under --out")
    g.add_argument("--out", default=str(RUNS))
    s = sub.add_parser("straightness", help="each flow run's one-step chunk against dopri5")
    s.add_argument("--episodes", type=int, default=50, help="held-out demos (eval seeds)")
    s.add_argument("--windows", type=int, default=256, help="held-out windows measured")
    s.add_argument("--seed", type=int, default=0, help="seeds the noise both samplers share")
    s.add_argument("--runs", default="*/*", help="glob of run folders under --out")
    s.add_argument("--out", default=str(RUNS))
    x = sub.add_parser("execution", help="each run's latest model executing 8 / 4 / 2")
    x.add_argument("--eval-episodes", type=int, default=50)
    x.add_argument("--episode-steps", type=int, default=None, help=EPISODE_STEPS_HELP)
    x.add_argument("--runs", default="*/*", help="glob of run folders under --out")
    x.add_argument("--out", default=str(RUNS))
    args = parser.parse_args(argv)
    commands = {"run": run, "report": report, "couplings": coupling_costs,
                "samplers": sampler_grid, "execution": execution_grid,
                "straightness": straightness}  # fmt: skip
    commands[args.command](args)


if __name__ == "__main__":
    main()
