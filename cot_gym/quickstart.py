"""``cot-gym quickstart``: the README's main job, from nothing to COT vs CFM on push-T.

0. Conditioned two moons (`cot_gym.moons`, about a minute): CFM, OT-CFM and COT at Euler
   NFE 1 and midpoint NFE 2, scored by W2^2: where the coupling decides, shown first.
1. Collect push-T (keypoints) demos with the scripted expert, once (``OUT/datasets``), in
   ``jobs`` processes.
2. Train COT (``coupling="cot"``) and plain conditional flow matching (CFM,
   ``coupling="independent"``) with the same network, data, seed and number of steps,
   side by side in two processes (one core each). The whole run has a wall-clock budget
   (``minutes``): a short probe of both methods, side by side as they train, measures this
   machine's step, and the steps fill what the earlier stages and a reserve for the
   evaluation leave.
3. Evaluate both on the same held-out seeds at the same NFE, print the table, save both
   agents, a GIF of COT rollouts and ``OUT/quickstart.json``.

Every seed is fixed (demos, weights, batches, initial noise, evaluation resets): a rerun that
trains the same number of steps (``minutes=0`` with ``steps``, or the same machine) reproduces
the numbers.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import time
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agents.config import EVALS_PER_STEP, UNET_PRESETS, CotConfig
from cot_gym.cli_options import HelpFormatter, _positive, add_optimiser_options, fields_from_args
from cot_gym.train import (
    EVAL_SEED,
    TrainSettings,
    ensure_dataset,
    evaluate_agent,
    load_agent,
    make_agent,
    train_agent,
)

if TYPE_CHECKING:
    from cot_gym.evaluate import EvalResult

__all__ = ["METHODS", "QuickstartConfig", "add_quickstart_command", "run_quickstart"]

#: Method label -> training method (`cot_gym.train.METHODS`), in table order.
METHODS = {"COT": "cot", "CFM": "cfm"}


@dataclass(frozen=True)
class QuickstartConfig:
    """The quickstart's budget; the defaults are the README's run (its time and table:
    ``docs/results/quickstart.md``).

    Network, batch and learning rate left None are push-T's recipe, as for ``cot-gym train``
    (`cot_gym.tasks.PUSHT_RECIPE`); every other training default is the agents' own
    (`agents.config`). ``minutes`` is the wall-clock budget of the whole run (moons,
    collection, training, evaluation; not the install): the steps of both methods are set
    to what fits the time left after collection at the probed step time (times
    :data:`STEP_MARGIN`), less :data:`EVAL_RESERVE_STEPS` steps per 50 evaluation episodes
    and sampler (at most ``steps``); 0 trains exactly ``steps``.
    """

    out: Path = Path("quickstart")
    moons_steps: int = 400
    episodes: int = 200
    obs_mode: str = "keypoints"
    minutes: float = 11.5
    steps: int = 36000
    policy: str | None = None
    preset: str | None = None
    policy_kwargs: dict[str, Any] | None = None
    batch_size: int | None = None
    learning_rate: float | None = None
    eval_episodes: int = 50
    nfe: int = CotConfig.nfe
    solver: str = CotConfig.solver
    seed: int = 0
    jobs: int = 2
    device: str = "cpu"
    nfe1_columns: bool = True
    gif: bool = True
    progress: bool = True


def run_quickstart(config: QuickstartConfig) -> dict[str, Any]:
    """Run the quickstart; prints the table and returns what ``quickstart.json`` holds."""
    from cot_gym.evaluate import results_table
    from cot_gym.moons import moons_table, run_moons

    start = time.perf_counter()
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    moons = None
    if config.moons_steps > 0:
        moons = run_moons(config.moons_steps, seed=config.seed)
        print(
            f"conditioned two moons, {config.moons_steps} steps per method (same network and "
            "data; condition = which moon): W2^2 of the samples to that moon, lower is better\n"
            + moons_table(moons)
            + "\n"
        )
    moons_s = time.perf_counter() - start
    dataset = ensure_dataset(
        "pusht", config.obs_mode, episodes=config.episodes, root=out / "datasets",
        progress=config.progress, jobs=config.jobs,
    )  # fmt: skip
    collect_s = time.perf_counter() - start - moons_s

    base = TrainSettings(
        task="pusht",
        obs_mode=config.obs_mode,
        steps=config.steps,
        policy=config.policy,
        preset=config.preset,
        policy_kwargs=config.policy_kwargs,
        nfe=config.nfe,
        solver=config.solver,
        batch_size=config.batch_size,
        learning_rate=config.learning_rate,
        seed=config.seed,
        device=config.device,
    )
    # Headline sampler first, then (unless off) both methods at one Euler step, NFE 1.
    samplers = [(config.solver, config.nfe)]
    if config.nfe1_columns and (config.solver, config.nfe) != ("euler", 1):
        samplers.append(("euler", 1))
    runs = {label: replace(base, method=method) for label, method in METHODS.items()}
    trained = make_agent(base).config  # the recipe's network and batch, for the record
    network = trained.policy + (f" {trained.policy_kwargs}" if trained.policy_kwargs else "")
    reserve_steps = EVAL_RESERVE_STEPS * len(samplers) * config.eval_episodes / 50
    plan: dict[str, float] = {}

    def fit(probed_s: float) -> int:
        """Steps that fill the budget left now, less the evaluation's reserve."""
        step_s = probed_s * STEP_MARGIN
        plan["step_ms"], plan["reserve_s"] = probed_s * 1000, reserve_steps * step_s
        plan["left_s"] = config.minutes * 60 - (time.perf_counter() - start) - plan["reserve_s"]
        steps = _steps_in_budget(plan["left_s"], step_s, config.steps)
        if config.progress:
            print(f"training step {probed_s * 1000:.1f} ms here (planned at x{STEP_MARGIN:g}): "
                  f"{steps} steps per method fill "
                  f"the {plan['left_s']:.0f} s left of {config.minutes:g} min (after "
                  f"{plan['reserve_s']:.0f} s kept for the evaluation)")  # fmt: skip
        return steps

    train_start = time.perf_counter()
    model_paths, steps = _train_all(runs, dataset, out, config.jobs, config.progress,
                                    fit if config.minutes > 0 else None)  # fmt: skip
    base = replace(base, steps=steps)
    train_s = time.perf_counter() - train_start
    eval_start = time.perf_counter()
    gifs = {"COT": out / "cot_rollouts.gif"} if config.gif else {}
    per_method = _evaluate_all(model_paths, samplers, gifs, config)
    results = {
        f"{method} {solver} NFE {nfe}": per_method[method][(solver, nfe)]
        for solver, nfe in samplers
        for method in model_paths
    }
    eval_s = time.perf_counter() - eval_start

    table = results_table(list(results.values()), list(results))
    wall_s = time.perf_counter() - start
    budget = (
        f", fitted to a {config.minutes:g}-min run at {plan['step_ms']:.1f} ms/step" if plan else ""
    )
    print(
        f"\npush-T ({config.obs_mode}), {config.episodes} expert demos, {network}, "
        f"{base.steps} training steps each (batch {trained.batch_size}, lr "
        f"{trained.learning_rate:g}{budget}), "
        f"{config.eval_episodes} held-out seeds from {EVAL_SEED}:\n"
    )
    print(table)
    print(
        "\nmean max coverage: mean over episodes of each episode's best coverage of the goal "
        "(Diffusion Policy's push-T score; the reward is coverage / 0.95 clipped to 1).\n"
        "success rate: share of episodes that reach coverage > 0.95."
    )
    print(
        f"\nwall time {wall_s:.0f} s"
        + (f" of a {config.minutes:g}-min budget" if plan else "")
        + f" (moons {moons_s:.0f} s, collect {collect_s:.0f} s, "
        f"train {train_s:.0f} s, "
        f"evaluate {eval_s:.0f} s); agents: {', '.join(str(p) for p in model_paths.values())}"
        + (f"; GIF: {out / 'cot_rollouts.gif'}" if config.gif else "")
    )
    record = {
        "config": {**asdict(config), "out": str(config.out)},
        "table": table,
        "moons": moons,
        "steps": base.steps,
        "network": network,
        "batch_size": trained.batch_size,
        "learning_rate": trained.learning_rate,
        "step_ms": plan.get("step_ms"),
        "budget": plan,
        "results": {label: result.to_dict() for label, result in results.items()},
        "models": {label: str(path) for label, path in model_paths.items()},
        "wall_s": wall_s,
        "moons_s": moons_s,
        "collect_s": collect_s,
        "train_s": train_s,
        "eval_s": eval_s,
        "machine": {
            "nproc": os.cpu_count(),
            "cpu": _cpu_model(),
            "python": platform.python_version(),
        },
    }
    (out / "quickstart.json").write_text(json.dumps(record, indent=2) + "\n")
    return record


def _train_all(
    runs: dict[str, TrainSettings],
    dataset: Path,
    out: Path,
    jobs: int,
    progress: bool,
    fit: Callable[[float], int] | None = None,
) -> tuple[dict[str, Path], int]:
    """Train every run, ``jobs`` at a time in spawned processes; the model paths and steps.

    With ``fit``, each run first trains :data:`PROBE_STEPS` steps in the same workers, side
    by side as they will train (two methods on two cores run slower than one alone), and
    every run trains ``fit(slowest median step in s)`` steps.
    """
    jobs = max(1, min(jobs, len(runs)))
    threads = _threads_per_job(jobs, len(runs))
    context = multiprocessing.get_context("spawn")
    with context.Manager() as manager, ProcessPoolExecutor(jobs, mp_context=context) as pool:
        if fit is not None:
            probes = [pool.submit(_probe_step_s, s, dataset, threads) for s in runs.values()]
            steps = fit(max(probe.result() for probe in probes))
            runs = {label: replace(s, steps=steps) for label, s in runs.items()}
        done_steps = manager.dict({label: 0 for label in runs})
        futures: dict[str, Future[Path]] = {
            label: pool.submit(
                _train_job, settings, dataset, out / label.lower(), threads, done_steps, label
            )
            for label, settings in runs.items()
        }
        _show_progress(futures, done_steps, runs, progress)
        paths = {label: future.result() for label, future in futures.items()}
    return paths, next(iter(runs.values())).steps


def _evaluate_all(
    model_paths: dict[str, Path],
    samplers: list[tuple[str, int]],
    gifs: dict[str, Path],
    config: QuickstartConfig,
) -> dict[str, dict[tuple[str, int], EvalResult]]:
    """Evaluate every method at every sampler, ``config.jobs`` methods at a time.

    Each method's episodes run in one process, its envs stepped in that process
    (``EVAL_ENVS`` at a time, one batched prediction for all of them), so the numbers do
    not depend on ``jobs``; with more than one job the methods run side by side in spawned
    processes, one core each, as they trained.
    """
    jobs = max(1, min(config.jobs, len(model_paths)))
    threads = _threads_per_job(jobs, len(model_paths))
    args = {
        method: (path, samplers, gifs.get(method), config.eval_episodes, config.obs_mode,
                 config.device, threads)
        for method, path in model_paths.items()
    }  # fmt: skip
    if jobs == 1:
        return {method: _evaluate_job(*job) for method, job in args.items()}
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(jobs, mp_context=context) as pool:
        futures = {method: pool.submit(_evaluate_job, *job) for method, job in args.items()}
        return {method: future.result() for method, future in futures.items()}


#: Envs one evaluation process steps together (``vectorization="sync"``).
EVAL_ENVS = 10


def _evaluate_job(
    path: Path,
    samplers: list[tuple[str, int]],
    gif: Path | None,
    episodes: int,
    obs_mode: str,
    device: str,
    threads: int,
) -> dict[tuple[str, int], EvalResult]:
    """A worker: one saved agent on the held-out seeds at each sampler (GIF at the first)."""
    import torch

    torch.set_num_threads(threads)
    results = {}
    for i, (solver, nfe) in enumerate(samplers):
        agent = load_agent(path, device=device, solver=solver, nfe=nfe)
        results[(solver, nfe)] = evaluate_agent(
            agent, "pusht", obs_mode, episodes, n_envs=EVAL_ENVS, seed=EVAL_SEED,
            gif=gif if i == 0 else None, n_gif_episodes=1, vectorization="sync",
        )  # fmt: skip
    return results


def _threads_per_job(jobs: int, n_runs: int) -> int:
    return max(1, (os.cpu_count() or 1) // max(1, min(jobs, n_runs)))


#: Training steps a probe runs; the median of the steps after the first 20 is the step time.
PROBE_STEPS = 60
#: The budget plans with the probed step times this: on a shared host a long run's steps
#: came out to about 27 % slower than its probe's (docs/results/quickstart.md).
STEP_MARGIN = 1.25
#: What 50 evaluation episodes at one sampler cost, in (margined) training steps of the same
#: host: rollouts, the trajectory variance (whose DTW compiles in each fresh process) and
#: the GIF. Measured in docs/results/quickstart.md (stage times).
EVAL_RESERVE_STEPS = 450


def _probe_step_s(settings: TrainSettings, dataset: Path, threads: int) -> float:
    """The median training step of ``settings`` in s, from :data:`PROBE_STEPS` steps on
    ``threads`` (a worker, or this process: the thread count is restored)."""
    import numpy as np
    import torch

    from cot_gym.train import _as_dataset, make_agent

    stamps: list[float] = []

    def stamp(_locals: dict, _globals: dict) -> bool:
        stamps.append(time.perf_counter())
        return True

    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        probe = make_agent(settings)
        probe.learn(_as_dataset(dataset), PROBE_STEPS, callback=stamp, progress_bar=False)
    finally:
        torch.set_num_threads(previous)
    return float(np.median(np.diff(stamps[20:])))


def _steps_in_budget(budget_s: float, step_s: float, cap: int) -> int:
    """Steps of ``step_s`` that fit ``budget_s``: a multiple of 100, in [100, ``cap``]."""
    fitted = int(max(budget_s, 0.0) / step_s) // 100 * 100
    return min(cap, max(fitted, 100))


def _show_progress(
    futures: dict[str, Future[Path]], done_steps: Any, runs: dict[str, TrainSettings], show: bool
) -> None:
    """One bar per run, fed by the steps each worker reports; returns when all are done."""
    from tqdm.auto import tqdm

    bars = {
        label: tqdm(total=s.steps, desc=f"train {label}", position=i, disable=not show)
        for i, (label, s) in enumerate(runs.items())
    }
    try:
        while not all(f.done() for f in futures.values()):
            time.sleep(0.5)
            for label, bar in bars.items():
                bar.update(done_steps[label] - bar.n)
        for label, bar in bars.items():
            bar.update(done_steps[label] - bar.n)
    finally:
        for bar in bars.values():
            bar.close()


def _train_job(
    settings: TrainSettings, dataset: Path, out: Path, threads: int, done_steps: Any, key: str
) -> Path:
    """A worker: train one run on ``threads`` cores, reporting steps into ``done_steps``."""
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(threads)

    class ReportSteps(BaseCallback):
        def _on_step(self) -> bool:
            if self.n_calls % 10 == 0:
                done_steps[key] = self.n_calls
            return True

        def _on_training_end(self) -> None:
            done_steps[key] = self.n_calls

    train_agent(settings, dataset, out, progress=False, callbacks=[ReportSteps()])
    return out / "model.zip"


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def add_quickstart_command(subparsers: argparse._SubParsersAction) -> None:
    d = QuickstartConfig()
    parser = subparsers.add_parser(
        "quickstart",
        help="the README's main job: push-T demos, COT vs CFM trained and evaluated on CPU",
        description=(
            "First, CFM, OT-CFM and COT on conditioned two moons at NFE 1 and 2 (about a "
            "minute). Then collect push-T (keypoints) expert demos, train COT and plain CFM "
            "(coupling 'independent') with the same network, data, seed and steps (in "
            "parallel, one core each), evaluate both on the same held-out seeds at the same "
            "NFE, print the table and save both agents, a GIF of COT rollouts and "
            "OUT/quickstart.json. All seeds are fixed."
        ),
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--out", type=Path, default=d.out, help="output folder")
    parser.add_argument(
        "--moons-steps",
        type=int,
        default=d.moons_steps,
        help="training steps of each method on the two-moons stage (0 skips it)",
    )
    parser.add_argument(
        "--episodes", type=_positive, default=d.episodes, help="expert demos to collect"
    )
    parser.add_argument(
        "--obs",
        dest="obs_mode",
        choices=("keypoints", "state"),
        default=d.obs_mode,
        help="push-T observation mode",
    )
    parser.add_argument(
        "--minutes",
        type=float,
        default=d.minutes,
        help="wall-clock budget of the whole run (not the install): both methods train the "
        "steps that fill what collection leaves, less a reserve for the evaluation, at the "
        "step time probed here (at most --steps); 0 trains exactly --steps",
    )
    parser.add_argument(
        "--steps", type=_positive, default=d.steps, help="training steps of each method (cap)"
    )
    parser.add_argument(
        "--policy",
        choices=("MlpPolicy", "UnetPolicy"),
        default=d.policy,
        help="network of both methods (default: push-T's recipe, UnetPolicy preset small)",
    )
    parser.add_argument(
        "--preset",
        choices=list(UNET_PRESETS),
        default=d.preset,
        help="U-Net size preset (default: the recipe's)",
    )
    add_optimiser_options(parser, d)
    parser.add_argument(
        "--eval-episodes", type=_positive, default=d.eval_episodes, help="evaluation episodes"
    )
    parser.add_argument("--nfe", type=_positive, default=d.nfe, help="NFE of both methods")
    parser.add_argument(
        "--solver",
        choices=list(EVALS_PER_STEP),
        default=d.solver,
        help="ODE solver of both methods (midpoint: 2 NFE per step)",
    )
    parser.add_argument("--seed", type=int, default=d.seed, help="training seed of both")
    parser.add_argument(
        "--jobs",
        type=_positive,
        default=d.jobs,
        help="processes: demos collected, methods trained and evaluated at the same time",
    )
    parser.add_argument("--device", default=d.device, help="torch device")
    parser.add_argument(
        "--no-nfe1", action="store_true", help="skip the extra columns of both at Euler NFE 1"
    )
    parser.add_argument("--no-gif", action="store_true", help="skip the rollout GIF")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.set_defaults(func=_quickstart)


def _quickstart(args: argparse.Namespace) -> int:
    config = fields_from_args(
        QuickstartConfig,
        args,
        nfe1_columns=not args.no_nfe1,
        gif=not args.no_gif,
        progress=not args.no_progress,
    )
    run_quickstart(config)
    return 0
