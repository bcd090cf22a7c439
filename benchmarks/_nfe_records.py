"""Which run records a `success_vs_nfe.py` report keeps: the records its JSON twin kept
(key :data:`RECORDS_KEY`) beside the runs cached under ``--out``, the tasks of an earlier
report no record backs, and whether a kept record already covers a unit of work."""

from __future__ import annotations

from typing import Any

from _nfe_report import RECORDS_KEY
from _runs import label_of

from cot_gym.train import EVAL_SEED

#: A cached run's record in its folder: budget, settings and one entry per sampler.
RUN_FILE = "evals.json"


def kept_runs(previous: dict[str, Any]) -> dict[str, dict[str, list[dict[str, Any]]]]:
    """The run records an earlier report's JSON kept, as `load_runs` returns cached ones."""
    return previous.get(RECORDS_KEY, {})


def kept_record_covers(
    kept: dict[str, dict[str, list[dict[str, Any]]]], unit: tuple[Any, ...]
) -> bool:
    """Whether a `run_one` unit has nothing to do that the report's kept records lack.

    True when the unit's run is not cached under ``out`` and the previous report kept a
    record of its (task, method, seed) with the same budget, evaluated on every sampler
    of the unit's grid at the same number of episodes: ``--seeds 2`` then trains seed 1 only,
    instead of training seed 0 again because its cache is gone.
    """
    task, method, seed, budget, eval_episodes, out, quick, samplers = unit
    if (out / task / f"{method}-s{seed}" / RUN_FILE).exists():
        return False
    record = next((r for r in kept.get(task, {}).get(method, []) if r["seed"] == seed), None)
    if record is None or (record["demos_collected"], record["steps"], record["quick"]) != (
        budget.demos,
        budget.steps,
        quick,
    ):
        return False
    if budget.obs_mode is not None and record["obs_mode"] != budget.obs_mode:
        return False
    if budget.batch_size is not None and record["agent"]["batch_size"] != budget.batch_size:
        return False
    if record["agent"].get("lr_schedule_steps") != budget.schedule_steps:
        return False
    for solver, nfe in samplers:
        entry = record["evals"].get(label_of(solver, nfe), {})
        if (entry.get("n_episodes"), entry.get("first_seed")) != (eval_episodes, EVAL_SEED):
            return False
    return True


def merged_runs(
    cached: dict[str, dict[str, list[dict[str, Any]]]],
    kept: dict[str, dict[str, list[dict[str, Any]]]],
) -> dict[str, dict[str, list[dict[str, Any]]]]:
    """``cached`` plus the ``kept`` runs whose (task, method, seed) is not cached.

    A cached run wins: it is the one on disk, with whatever was evaluated since.
    """
    runs = {task: {m: list(rs) for m, rs in ms.items()} for task, ms in cached.items()}
    for task, methods in kept.items():
        for method, records in methods.items():
            seeds = runs.setdefault(task, {}).setdefault(method, [])
            have = {r["seed"] for r in seeds}
            seeds += [r for r in records if r["seed"] not in have]
            seeds.sort(key=lambda r: r["seed"])
    return runs


def carried_tasks(previous: dict[str, Any], runs: dict[str, Any]) -> dict[str, Any]:
    """Tasks of an earlier report that no run record backs: their summaries, as they were.

    Reports before run records were kept in the JSON (key :data:`RECORDS_KEY`) held only the
    summaries; a task whose cached runs are gone keeps those numbers, marked with the date
    of the report they come from, until runs of that task are cached again.
    """
    date = previous.get("config", {}).get("date")
    return {
        task: {**t, "carried_from": t.get("carried_from", date)}
        for task, t in previous.get("tasks", {}).items()
        if task not in runs
    }
