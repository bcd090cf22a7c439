"""The cached runs the task benchmarks share (`success_vs_nfe.py`, `clusters.py`,
`diversity.py`): expert demos collected once, a training run that continues from its last
checkpoint when killed, one evaluation record per sampler, and units of work spread over
worker processes. The methods, their sampler grids and the settings a comparison needs
every method to share are defined here too."""

from __future__ import annotations

import json
import multiprocessing
import os
import re
import shutil
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _common import write_json

from cot_gym.tasks import get_task
from cot_gym.train import (
    EVAL_SEED,
    RUN_RECORD,
    TrainSettings,
    _train,
    ensure_dataset,
    evaluate_agent,
    load_agent,
    make_agent,
    resume_training,
    train_agent,
)


@dataclass(frozen=True)
class Budget:
    """Demos collected (expert episodes, seeds 0 ..), gradient steps and, where the task's
    own would not fit the CPU, the batch size (None: the task's) of one run; with
    ``schedule_steps``, the run is the first ``steps`` of a learning-rate schedule that
    many steps long (a learning curve's run stopped early), else the schedule ends at
    ``steps``; ``obs_mode``: what the demos and the agent observe (None: the benchmark
    task's mode, `_common.task_and_mode`)."""

    demos: int
    steps: int
    batch_size: int | None = None
    schedule_steps: int | None = None
    obs_mode: str | None = None


#: ``--methods`` keys (those of `cot_gym.train.METHODS`) -> the names the tables use.
METHODS = {"cfm": "CFM", "ot": "OT-CFM", "cot": "COT", "dp": "DP"}
#: The (solver, NFE) grids the flows and Diffusion Policy are evaluated on.
FLOW_SAMPLERS = (("euler", 1), ("euler", 2), ("midpoint", 2), ("midpoint", 4), ("midpoint", 10))
DP_SAMPLERS = (("ddim", 2), ("ddim", 4), ("ddim", 10), ("ddim", 20), ("ddim", 100))
#: Sub-envs stepped together in one process: one batched predict call serves them all.
EVAL_ENVS = 10
#: Steps between a run's checkpoints (kept only until its model is saved).
CHECKPOINT_EVERY = 5000


def samplers_of(method: str) -> tuple[tuple[str, int], ...]:
    """The (solver, NFE) grid a method is evaluated on."""
    return DP_SAMPLERS if method == "dp" else FLOW_SAMPLERS


def label_of(solver: str, nfe: int) -> str:
    """A sampler's name in records and tables, e.g. ``"midpoint-2"``."""
    return f"{solver}-{nfe}"


def dataset_folder(task: str, obs_mode: str, demos: int, root: Path) -> Path:
    """Where `demo_dataset` keeps ``demos`` expert episodes of ``task`` under ``root``."""
    return root / f"cot_gym/{task}-{obs_mode}-n{demos}-v0"


def demo_dataset(task: str, obs_mode: str, demos: int, root: Path) -> Path:
    """The folder of ``demos`` expert episodes of ``task`` under ``root``, collected once.

    Collection goes to a private folder renamed into place when complete, so a killed
    collection is never mistaken for a dataset and two processes never write one folder.
    """
    folder = dataset_folder(task, obs_mode, demos, root)
    dataset_id = folder.relative_to(root).as_posix()
    if folder.is_dir():
        return folder
    root.mkdir(parents=True, exist_ok=True)
    private = Path(tempfile.mkdtemp(dir=root, prefix=".collecting-"))
    try:
        collected = ensure_dataset(
            task, obs_mode, dataset_id=dataset_id, episodes=demos, root=private, progress=False
        )
        folder.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.rename(collected, folder)
        except OSError:  # another process finished the same dataset first: use theirs
            if not folder.is_dir():
                raise
    finally:
        shutil.rmtree(private, ignore_errors=True)
    return folder


def kept_demos(folder: Path) -> int:
    """Episodes in a dataset folder (the expert's successful ones)."""
    import minari

    return minari.MinariDataset(folder / "data").total_episodes


def make_run_agent(settings: TrainSettings, agent_kwargs: dict[str, Any] | None = None):
    """`cot_gym.train.make_agent`'s agent for ``settings``, with ``agent_kwargs`` (agent
    settings `TrainSettings` lacks, e.g. COT's ``gamma``) replacing its config's."""
    agent = make_agent(settings)
    if not agent_kwargs:
        return agent
    config = replace(agent.config, **agent_kwargs)
    return type(agent)(config=config, device=settings.device)


def _acting(settings: TrainSettings) -> dict[str, Any]:
    """The settings that change what a run trains: without a prefix (``prefix_rows`` 0) its
    loss weighting does nothing, so runs recorded before its default changed still match."""
    acting = asdict(settings)
    if not settings.prefix_rows:
        acting.pop("prefix_weighting")
    return acting


def train_run(
    settings: TrainSettings,
    dataset: Path,
    run_dir: Path,
    agent_kwargs: dict[str, Any] | None = None,
) -> float | None:
    """Train ``run_dir/model.zip`` unless it exists; returns this call's training CPU seconds.

    A run with checkpoints but no model was killed: it continues from its last checkpoint
    (the CPU seconds returned are then those after the resumption). Returns None when the
    model was already there (nothing was trained). ``agent_kwargs`` go to
    `make_run_agent` and are kept in ``train.json`` beside the settings.

    Raises:
        SystemExit: If ``run_dir`` holds a run of other settings or another dataset.
    """
    record_path = run_dir / RUN_RECORD
    if record_path.exists():
        record = json.loads(record_path.read_text())
        # A setting added since the run was recorded had its default then: fill it in.
        if (
            _acting(TrainSettings(**record["settings"])) != _acting(settings)
            or record["dataset"] != str(dataset)
            or record.get("agent_kwargs", {}) != (agent_kwargs or {})
        ):
            raise SystemExit(
                f"{run_dir} holds a run with other settings or demos than asked for "
                f"({record['settings']}, {record.get('agent_kwargs', {})}, "
                f"{record['dataset']}); delete it or pass another --out"
            )
    if (run_dir / "model.zip").exists():
        return None
    start = time.process_time()
    checkpoints = sorted(
        (run_dir / "checkpoints").glob("model_*_steps.zip"),
        key=lambda p: int(re.findall(r"\d+", p.name)[0]),
    )
    if checkpoints and record_path.exists():
        resume_training(checkpoints[-1], progress=False)
    else:
        every = CHECKPOINT_EVERY if settings.steps > CHECKPOINT_EVERY else 0
        if agent_kwargs:
            # train_agent's run, with the agent make_run_agent builds (resume_training
            # continues it from a checkpoint, whose config holds agent_kwargs).
            record = {"settings": asdict(settings), "dataset": str(dataset),
                      "checkpoint_every": every, "resumed_from": [],
                      "agent_kwargs": agent_kwargs}  # fmt: skip
            write_json(record_path, record)
            agent = make_run_agent(settings, agent_kwargs)
            _train(agent, settings.steps, dataset, run_dir, record, False, None)
        else:
            train_agent(settings, dataset, run_dir, checkpoint_every=every, progress=False)
    # The checkpoints served only a resumption; the finished model replaces them.
    shutil.rmtree(run_dir / "checkpoints", ignore_errors=True)
    return time.process_time() - start


def evaluate_sampler(
    model: Path,
    task: str,
    obs_mode: str,
    solver: str,
    nfe: int,
    episodes: int,
    trace: bool,
    episode_steps: int | None = None,
) -> dict[str, Any]:
    """Evaluate the saved agent at one sampler; the record `evals.json` keeps for it.

    ``trace=False`` samples step by step instead of through the traced sampler graph (the
    same chunks within 1e-5): tracing a 100-step DDIM graph takes longer than the few
    chunks a quick evaluation samples. ``episode_steps`` ends episodes sooner than the
    task's time limit.
    """
    start = time.process_time()
    agent = load_agent(model, device="cpu")
    agent.fast_predict = trace
    if solver != "ddim":
        agent.solver = solver
    agent.nfe = nfe
    spec = get_task(task)
    if episode_steps is not None:
        spec = replace(spec, max_episode_steps=min(episode_steps, spec.max_episode_steps))
    result = evaluate_agent(
        agent, spec, obs_mode, episodes, n_envs=EVAL_ENVS, seed=EVAL_SEED, vectorization="sync"
    )
    by_coverage = result.score_name is not None
    scores = [e.score if by_coverage else e.max_reward for e in result.episodes]
    return {
        "solver": solver,
        "nfe": nfe,
        "n_episodes": result.n_episodes,
        "first_seed": EVAL_SEED,
        "success": result.success_rate,
        "score_name": f"mean max {result.score_name}" if by_coverage else "mean max reward",
        "score": float(np.mean(scores)),
        "trajectory_variance": result.trajectory_variance,
        "mean_length": result.mean_length,
        "episode_success": [e.success for e in result.episodes],
        "episode_score": scores,
        "episode_length": [e.length for e in result.episodes],
        "wall_s": result.wall_s,
        # One process (sync envs): its CPU time is the evaluation's, env steps included.
        "cpu_s": time.process_time() - start,
        "evaluated_at": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
    }


def resolved_network(policy_kwargs: dict[str, Any]) -> dict[str, Any]:
    """``policy_kwargs`` with a ``preset`` expanded into its settings (lists for tuples)."""
    from agents.config import UNET_PRESETS

    kwargs = dict(policy_kwargs or {})
    preset = kwargs.pop("preset", None)
    merged = {**(UNET_PRESETS[preset] if preset is not None else {}), **kwargs}
    return json.loads(json.dumps(merged))


def run_all(units: list[tuple[Any, ...]], jobs: int, fn: Callable[..., Any]) -> None:
    """``fn(*unit)`` for every unit, in this process (``jobs=1``) or in ``jobs`` worker
    processes of one torch thread each (``fn`` must then be a module-level function).
    Stopping the workers takes stopping their process group."""
    if jobs == 1:
        for unit in units:
            fn(*unit)
        return
    # Spawned, not forked: a forked child inherits torch's OpenMP state and can hang.
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(
        jobs, mp_context=context, initializer=torch.set_num_threads, initargs=(1,)
    ) as pool:
        for future in as_completed([pool.submit(fn, *unit) for unit in units]):
            future.result()


#: The agent settings every method of a task must share to be compared.
SHARED_SETTINGS = (
    "policy",
    "policy_kwargs",
    "batch_size",
    "learning_rate",
    "horizon",
    "n_obs_steps",
    "n_action_steps",
    "ema",
    "lr_schedule_steps",
)


def shared_settings(agent: dict[str, Any]) -> dict[str, Any]:
    """A run's :data:`SHARED_SETTINGS`, its network's preset expanded (`resolved_network`)."""
    # Records written before a setting was shared lack it: they ran with its default, None.
    shared = {k: agent.get(k) for k in SHARED_SETTINGS}
    shared["policy_kwargs"] = resolved_network(shared["policy_kwargs"])
    return shared
