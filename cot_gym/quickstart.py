"""``cot-gym quickstart``: the README's main job, from nothing to COT vs CFM on push-T.

1. Collect push-T (state) demos with the scripted expert, once (``OUT/datasets``).
2. Train COT (``coupling="cot"``) and plain conditional flow matching (CFM,
   ``coupling="independent"``) with the same network, data, seed and number of steps,
   side by side in two processes (one core each).
3. Evaluate both on the same held-out seeds at the same NFE, print the table, save both
   agents, a GIF of COT rollouts and ``OUT/quickstart.json``.

Every seed is fixed (demos, weights, batches, initial noise, evaluation resets), so a rerun
on the same machine reproduces the numbers.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import time
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agents.config import EVALS_PER_STEP, CotConfig, TrainConfig
from cot_gym.cli_options import HelpFormatter, _positive, add_optimiser_options, fields_from_args
from cot_gym.train import (
    EVAL_SEED,
    TrainSettings,
    ensure_dataset,
    evaluate_agent,
    load_agent,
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

    ``policy="MlpPolicy"`` because a CPU core trains it many times more steps per minute than
    the U-Net ``cpu`` preset, which is what decides the score in a few minutes of training;
    for the same reason the learning rate is above the agents' default. Every other
    training default is the agents' own (`agents.config`).
    """

    out: Path = Path("quickstart")
    episodes: int = 200
    steps: int = 36000
    policy: str = "MlpPolicy"
    preset: str | None = "cpu"
    policy_kwargs: dict[str, Any] | None = None
    batch_size: int = TrainConfig.batch_size
    learning_rate: float = 1e-3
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

    start = time.perf_counter()
    out = Path(config.out)
    dataset = ensure_dataset(
        "pusht", "state", episodes=config.episodes, root=out / "datasets", progress=config.progress
    )
    collect_s = time.perf_counter() - start

    base = TrainSettings(
        task="pusht",
        obs_mode="state",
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
    runs = {label: replace(base, method=method) for label, method in METHODS.items()}
    train_start = time.perf_counter()
    model_paths = _train_all(runs, dataset, out, config.jobs, config.progress)
    train_s = time.perf_counter() - train_start

    # Headline sampler first, then (unless off) both methods at one Euler step, NFE 1.
    samplers = [(config.solver, config.nfe)]
    if config.nfe1_columns and (config.solver, config.nfe) != ("euler", 1):
        samplers.append(("euler", 1))
    results: dict[str, EvalResult] = {}
    eval_start = time.perf_counter()
    for solver, nfe in samplers:
        for method, path in model_paths.items():
            agent = load_agent(path, device=config.device, solver=solver, nfe=nfe)
            headline = (solver, nfe) == samplers[0]
            gif = out / "cot_rollouts.gif" if config.gif and headline and method == "COT" else None
            results[f"{method} {solver} NFE {nfe}"] = evaluate_agent(
                agent, "pusht", "state", config.eval_episodes, n_envs=2, seed=EVAL_SEED,
                gif=gif, n_gif_episodes=1,
            )  # fmt: skip
    eval_s = time.perf_counter() - eval_start

    table = results_table(list(results.values()), list(results))
    wall_s = time.perf_counter() - start
    print(
        f"\npush-T (state), {config.episodes} expert demos, {config.policy}, "
        f"{config.steps} training steps each (batch {config.batch_size}), "
        f"{config.eval_episodes} held-out seeds from {EVAL_SEED}:\n"
    )
    print(table)
    print(
        "\nmean max coverage: mean over episodes of each episode's best coverage of the goal "
        "(Diffusion Policy's push-T score; the reward is coverage / 0.95 clipped to 1).\n"
        "success rate: share of episodes that reach coverage > 0.95."
    )
    print(
        f"\nwall time {wall_s:.0f} s (collect {collect_s:.0f} s, train {train_s:.0f} s, "
        f"evaluate {eval_s:.0f} s); agents: {', '.join(str(p) for p in model_paths.values())}"
        + (f"; GIF: {out / 'cot_rollouts.gif'}" if config.gif else "")
    )
    record = {
        "config": {**asdict(config), "out": str(config.out)},
        "table": table,
        "results": {label: result.to_dict() for label, result in results.items()},
        "models": {label: str(path) for label, path in model_paths.items()},
        "wall_s": wall_s,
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
    runs: dict[str, TrainSettings], dataset: Path, out: Path, jobs: int, progress: bool
) -> dict[str, Path]:
    """Train every run, ``jobs`` at a time in spawned processes; returns the model paths."""
    jobs = max(1, min(jobs, len(runs)))
    threads = max(1, (os.cpu_count() or 1) // jobs)
    context = multiprocessing.get_context("spawn")
    with context.Manager() as manager, ProcessPoolExecutor(jobs, mp_context=context) as pool:
        done_steps = manager.dict({label: 0 for label in runs})
        futures: dict[str, Future[Path]] = {
            label: pool.submit(
                _train_job, settings, dataset, out / label.lower(), threads, done_steps, label
            )
            for label, settings in runs.items()
        }
        _show_progress(futures, done_steps, runs, progress)
        return {label: future.result() for label, future in futures.items()}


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
            "Collect push-T (state) expert demos, train COT and plain CFM (coupling "
            "'independent') with the same network, data, seed and steps (in parallel, one "
            "core each), evaluate both on the same held-out seeds at the same NFE, print the "
            "table and save both agents, a GIF of COT rollouts and OUT/quickstart.json. All "
            "seeds are fixed."
        ),
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--out", type=Path, default=d.out, help="output folder")
    parser.add_argument(
        "--episodes", type=_positive, default=d.episodes, help="expert demos to collect"
    )
    parser.add_argument(
        "--steps", type=_positive, default=d.steps, help="training steps of each method"
    )
    parser.add_argument(
        "--policy",
        choices=("MlpPolicy", "UnetPolicy"),
        default=d.policy,
        help="network of both methods",
    )
    parser.add_argument(
        "--preset",
        choices=("dp", "cpu", "tiny"),
        default=d.preset,
        help="U-Net size preset (with --policy UnetPolicy)",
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
        "--jobs", type=_positive, default=d.jobs, help="methods trained at the same time"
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
