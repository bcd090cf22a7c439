"""`success_vs_nfe.py import-recipe`: the learning-curve runs of `pusht_recipe.py` and
`pusht_pixels.py`, at the benchmark's step of the same schedule, taken over as the
benchmark's own runs (an hour of training per method is not spent twice)."""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict
from pathlib import Path
from typing import Any

from _common import repo_relative, write_json
from _nfe_records import RUN_FILE
from _runs import Budget, resolved_network

from cot_gym.tasks import get_task


def import_recipe(
    task: str, budget: Budget, task_mode: tuple[str, str], recipe: Path, out: Path
) -> list[Path]:
    """Take the finished learning-curve runs of ``task`` under ``recipe`` as
    `success_vs_nfe.py`'s runs of it.

    push-T's come from `pusht_recipe.py`, push-T pixels' from `pusht_pixels.py`
    (``success_vs_nfe.RECIPE_RUNS``); ``task_mode`` is the registry task and observation
    mode they ran, ``budget`` the benchmark's for ``task``. A run trained with the
    benchmark's settings for the task (`recipe_settings`: the task's demos, network, batch,
    lr, chunking and schedule; no time or coupling-batch options) whose saved model is at
    the budget's steps *is* the run the benchmark would train: its ``model.zip`` is copied
    to ``out/<task>/<method>-s<seed>/`` with an ``evals.json`` header that names where it
    came from (``imported_from``) and its training CPU time from the run's curve; the
    evaluations are then the benchmark's own. A method already under ``out`` is left alone,
    a run at another step (or not yet saved) is skipped by name, so a folder where runs
    still train can be imported from, and a run of other settings is refused.
    """
    import agents

    needed = recipe_settings(budget, *task_mode)
    name, obs_mode = task_mode
    network = resolved_network(get_task(name).agent_settings(obs_mode, cpu=True)["policy_kwargs"])
    imported = []
    for config_path in sorted(recipe.glob("*-s*/config.json")):
        run_dir = config_path.parent
        config = json.loads(config_path.read_text())
        differ = {k: (config.get(k), v) for k, v in needed.items() if config.get(k) != v}
        if resolved_network(json.loads(config["policy_kwargs"])) != network:
            differ["policy_kwargs"] = config["policy_kwargs"]
        for key in ("time_beta", "coupling_batch"):
            if config.get(key) is not None:
                differ[key] = config[key]
        if differ:
            raise SystemExit(f"{run_dir} is not this script's {task} run: (saved, needed) {differ}")
        target = out / task / run_dir.name
        if (target / "model.zip").exists():
            continue
        if not (run_dir / "model.zip").exists():
            print(f"skipped {run_dir}: no model saved yet", flush=True)
            continue
        agent = agents.load(run_dir / "model.zip", device="cpu")
        if agent.num_timesteps != budget.steps:
            # Still training (or stopped elsewhere): its model is not this script's run.
            print(f"skipped {run_dir}: at step {agent.num_timesteps} of {budget.steps}", flush=True)
            continue
        curve = [json.loads(line) for line in (run_dir / "curve.jsonl").read_text().splitlines()]
        at_budget = next(p for p in curve if p["step"] == budget.steps)
        target.mkdir(parents=True, exist_ok=True)
        # The header first: a model.zip without it would be taken for an unrecorded run.
        write_json(target / RUN_FILE, {
            "task": task, "method": config["method"], "seed": config["seed"],
            "obs_mode": obs_mode, "demos_collected": config["pool"],
            "demos": config["episodes"], "steps": budget.steps, "quick": False,
            "train_cpu_s": at_budget["train_cpu_s"], "machine": config["machine"],
            "trained_at": config["date"], "imported_from": repo_relative(run_dir),
            "agent": asdict(agent.config), "evals": {},
        })  # fmt: skip
        tmp = target / ".model.zip.importing"
        shutil.copyfile(run_dir / "model.zip", tmp)
        os.replace(tmp, target / "model.zip")
        imported.append(target)
        print(f"imported {run_dir} -> {target}", flush=True)
    return imported


def recipe_settings(budget: Budget, name: str, obs_mode: str) -> dict[str, Any]:
    """The learning-curve script's ``run`` arguments of `success_vs_nfe.py`'s run at
    ``budget`` of registry task ``name`` in ``obs_mode`` (all but the network): its
    ``steps`` are the schedule's length."""
    agent = get_task(name).agent_settings(obs_mode, cpu=True)
    return {
        "obs": obs_mode, "episodes": budget.demos, "pool": budget.demos,
        "steps": budget.schedule_steps or budget.steps, "policy": agent["policy"],
        "batch_size": agent["batch_size"], "lr": agent["learning_rate"],
        "horizon": agent["horizon"], "n_obs_steps": agent["n_obs_steps"],
        "n_action_steps": agent["n_action_steps"], "lr_warmup_steps": None, "n_clusters": None,
    }  # fmt: skip
