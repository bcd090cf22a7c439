"""Success vs NFE: CFM, OT-CFM, COT and Diffusion Policy on seven tasks, one sampler grid.

For each task (push-T with keypoint observations, PointMaze Medium, Fetch push, Meta-World
push, pick-place and assembly, each in its default low-dim observation mode, and push-T on
pixels), every method
trains on the same demos with the same network, batch, learning rate and number of steps:
the task's own recipe (`cot_gym.tasks.TaskSpec.agent_settings`: on push-T the ``"small"``
``UnetPolicy``, lr 5e-4, batch 64; elsewhere ``MlpPolicy``, width 256, 3 blocks, lr 1e-3,
batch 256), built by `cot_gym.train.make_agent`. CFM is
`CotAgent` with coupling ``"independent"``, OT-CFM ``"ot"``, COT ``"cot"``; DP is
`DiffusionAgent`. Each trained agent is then evaluated, without retraining, at

- flows: Euler at NFE 1 and 2, midpoint at NFE 2, 4 and 10;
- Diffusion Policy: DDIM at 2, 4, 10, 20 and 100 steps,

on ``--eval-episodes`` held-out reset seeds from 100000 (`cot_gym.train.EVAL_SEED`), with
fresh seeded noise for every chunk and the EMA weights. Every evaluation loads the saved
agent anew, so its noise stream does not depend on which samplers ran before it and a
redone evaluation repeats the first one. Recorded per (task, method, training seed,
sampler): success rate, the task's score (push-T: mean max coverage; otherwise mean max
reward), trajectory variance of the executed actions and mean episode length [env steps].

Default budgets (one process, one torch thread, batches built in-process):

- push-T: the recipe of ``docs/results/pusht_recipe.md``, 1000 demos and 30,000 steps
  (about an hour of one core per method there: the task's budget is the recipe's);
- the other tasks: 200 demos and 30,000 steps of the MLP, under half an hour per method;
- ``pusht-pixels``: push-T on camera frames plus the agent's position (``pixels_agent_pos``)
  through the task's CPU image recipe (`cot_gym.tasks.PUSHT_PIXEL_CPU_RECIPE`: the
  ``small-cnn`` encoder per frame, the "small" U-Net, batch 64) with COT's conditions from
  the image PCA: 1000 demos and the first 15,000 steps of a 50,000-step schedule, the
  runs of ``benchmarks/pusht_pixels.py`` (``import-recipe --tasks pusht-pixels``; about
  half an hour of one core per method);
- 50 evaluation seeds and one training seed (``--seeds 2`` adds a second; a seed whose
  record the results JSON keeps at the same budget is not trained again, see below).

Runs are cached under ``--out`` as ``<task>/<method>-s<seed>/`` (``model.zip``, the
library's ``train.json``, and ``evals.json`` with the run's budget and one record per
sampler); every file is written atomically. A rerun skips trained models and recorded
evaluations, and a training killed midway continues from its last checkpoint (every 5,000
steps) to the weights an uninterrupted run ends with (`cot_gym.train.resume_training`).
``--jobs N`` runs N (task, method, seed) units side by side in worker processes, one
core each; separate invocations for different tasks or methods may share ``--out`` too.

``report`` rebuilds ``success_vs_nfe.md``, its JSON twin and one PNG per task from the
cached runs and the run records the previous JSON twin kept (key ``runs``: every record a
report shows, episodes included), so a table survives a deleted cache or runs trained on
another machine; a cached run replaces the kept record of its (task, method, seed).
``import-recipe`` takes the learning-curve runs of ``pusht_recipe.py`` (push-T) or
``pusht_pixels.py`` (``--tasks pusht-pixels``) at this script's steps (same demos, network,
batch, lr and schedule; refused otherwise) as this script's runs of the task, so an hour of
training per method is not spent twice; their records name where they came from, and a
``run`` evaluates them like any other.
``--quick`` runs the whole pipeline on tiny budgets (push-T and PointMaze Medium, 3 demos,
20 steps, 2 evaluation episodes of at most 40 env steps) into ``runs/success_vs_nfe_quick``
and its ``results/`` folder, never ``docs/results`` unless ``--results`` names it
(``--jobs 2`` splits the runs over two cores).

    python benchmarks/success_vs_nfe.py                        # everything, default budgets
    python benchmarks/success_vs_nfe.py --tasks pusht --methods cot dp --seeds 2
    python benchmarks/success_vs_nfe.py report                 # tables and plots only
    python benchmarks/success_vs_nfe.py import-recipe          # pusht_recipe.py's push-T runs
    python benchmarks/success_vs_nfe.py import-recipe --tasks pusht-pixels
    python benchmarks/success_vs_nfe.py --quick --out /tmp/q   # minutes, for CI
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import torch
from _common import describe_machine, repo_relative, task_and_mode, write_json
from _nfe_records import RUN_FILE, carried_tasks, kept_record_covers, kept_runs, merged_runs
from _nfe_report import RECORDS_KEY, STEM, VERDICT_METHODS, plot_task, write_markdown
from _recipe_import import import_recipe
from _runs import (
    FLOW_SAMPLERS,
    METHODS,
    SHARED_SETTINGS,
    Budget,
    dataset_folder,
    demo_dataset,
    evaluate_sampler,
    kept_demos,
    label_of,
    run_all,
    samplers_of,
    shared_settings,
    train_run,
)
from _stats import compare, spread

from cot_gym.train import EVAL_SEED, TrainSettings, load_agent

#: push-T pixels: the learning curves' runs of `benchmarks/pusht_pixels.py` (a 50,000-step
#: schedule), taken at the step where every method's curve was recorded.
PIXEL_STEPS, PIXEL_SCHEDULE_STEPS = 15_000, 50_000
#: Default budget per benchmark task (see the module docstring for the CPU minutes).
TASKS = {
    "pusht": Budget(demos=1000, steps=30_000),
    "pointmaze-medium": Budget(demos=200, steps=30_000),
    "fetch-push": Budget(demos=200, steps=30_000),
    "mw-push": Budget(demos=200, steps=30_000),
    "mw-pick-place": Budget(demos=200, steps=30_000),
    "mw-assembly": Budget(demos=200, steps=30_000),
    "pusht-pixels": Budget(demos=1000, steps=PIXEL_STEPS, schedule_steps=PIXEL_SCHEDULE_STEPS),
}
#: Where `import-recipe` takes each task's runs from by default, and the script that ran them.
RECIPE_RUNS = {
    "pusht": ("runs/pusht_recipe/unet1m-d1000-x2", "benchmarks/pusht_recipe.py"),
    "pusht-pixels": ("runs/pusht_pixels/cnn-d1000", "benchmarks/pusht_pixels.py"),
}
QUICK_TASKS = ("pusht", "pointmaze-medium")
QUICK_BUDGET = Budget(demos=3, steps=20)
#: Quick budgets of tasks whose step would make `QUICK_BUDGET` take minutes.
QUICK_BUDGETS = {"pusht-pixels": Budget(demos=3, steps=4, batch_size=4)}
QUICK_EVAL_EPISODES = 2
#: Env steps a quick evaluation episode lasts at most (push-T's 300 steps at 2 executed per
#: chunk are 150 predictions, DDIM 100's 15,000 network calls an episode).
QUICK_EPISODE_STEPS = 40
DEFAULT_EVAL_EPISODES = 50


def run_one(
    task: str,
    method: str,
    seed: int,
    budget: Budget,
    eval_episodes: int,
    out: Path,
    quick: bool,
    samplers: tuple[tuple[str, int], ...],
) -> None:
    """Train (or reuse) one agent and record its missing evaluations in ``evals.json``:
    one per (solver, NFE) of ``samplers`` (this script's grid is `samplers_of`).

    A model trained by this call starts a new ``evals.json``: records of an earlier model
    are not kept for it.
    """
    name, obs_mode = task_and_mode(task)
    obs_mode = budget.obs_mode or obs_mode
    run_dir = out / task / f"{method}-s{seed}"
    # Demos are collected for training only: an imported run is evaluated without them.
    dataset = (
        dataset_folder(name, obs_mode, budget.demos, out / "datasets")
        if (run_dir / "model.zip").exists()
        else demo_dataset(name, obs_mode, budget.demos, out / "datasets")
    )
    settings = TrainSettings(
        task=name,
        obs_mode=obs_mode,
        method=method,
        steps=budget.steps,
        batch_size=budget.batch_size,
        seed=seed,
        device="cpu",
        num_workers=0,
    )
    schedule = {} if budget.schedule_steps is None else {"lr_schedule_steps": budget.schedule_steps}
    train_cpu_s = train_run(settings, dataset, run_dir, agent_kwargs=schedule)
    if train_cpu_s is not None:
        print(f"trained {task} {run_dir.name} in {train_cpu_s / 60:.1f} CPU min", flush=True)
    path = run_dir / RUN_FILE
    if path.exists() and train_cpu_s is None:
        run = json.loads(path.read_text())
    else:
        run = {
            "task": task,
            "method": method,
            "seed": seed,
            "obs_mode": obs_mode,
            "demos_collected": budget.demos,
            "demos": kept_demos(dataset),
            "steps": budget.steps,
            "quick": quick,
            "train_cpu_s": train_cpu_s,
            "machine": describe_machine(),
            "trained_at": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            # What make_agent resolved from the task's settings (policy, lr, chunking).
            "agent": asdict(load_agent(run_dir / "model.zip").config),
            "evals": {},
        }
        write_json(path, run)
    for solver, nfe in samplers:
        label = label_of(solver, nfe)
        old = run["evals"].get(label)
        if old is not None and (old["n_episodes"], old["first_seed"]) == (eval_episodes, EVAL_SEED):
            continue
        run["evals"][label] = evaluate_sampler(
            run_dir / "model.zip", name, obs_mode, solver, nfe, eval_episodes, trace=not quick,
            episode_steps=QUICK_EPISODE_STEPS if quick else None,
        )  # fmt: skip
        write_json(path, run)
        r = run["evals"][label]
        print(
            f"evaluated {task} {run_dir.name} {label}: success {r['success']:.2f}, "
            f"{r['score_name']} {r['score']:.3f}",
            flush=True,
        )


# --------------------------------------------------------------------------------- report
def load_runs(out: Path) -> dict[str, dict[str, list[dict[str, Any]]]]:
    """Every cached run under ``out`` as ``{task: {method: [run, ...]}}``, seeds in order."""
    runs: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for path in sorted(out.glob(f"*/*-s*/{RUN_FILE}")):
        run = json.loads(path.read_text())
        runs.setdefault(run["task"], {}).setdefault(run["method"], []).append(run)
    for methods in runs.values():
        for seeds in methods.values():
            seeds.sort(key=lambda r: r["seed"])
    return runs


def pooled(runs: list[dict[str, Any]], label: str, metric: str) -> list[float]:
    """Per-episode ``metric`` (``"success"`` or ``"score"``) at ``label``, all seeds."""
    return [
        float(v)
        for r in runs
        if label in r["evals"]
        for v in r["evals"][label][f"episode_{metric}"]
    ]


def cell(runs: list[dict[str, Any]], label: str, key: str) -> dict[str, Any] | None:
    """`spread` over training seeds of one record entry at ``label``."""
    return spread([r["evals"][label][key] for r in runs if label in r["evals"]])


def task_verdicts(methods: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """The headline comparisons of one task; a comparison lacking a run is left out."""

    def versus(m1: str, l1: str, m2: str, l2: str) -> dict[str, Any] | None:
        rows = {}
        for metric in ("success", "score"):
            a, b = pooled(methods.get(m1, []), l1, metric), pooled(methods.get(m2, []), l2, metric)
            if len(a) < 2 or len(b) < 2:
                return None
            rows[metric] = compare(a, b)
        return rows

    out: dict[str, Any] = {
        "cot_nfe2_vs_dp_ddim20": versus("cot", "midpoint-2", "dp", "ddim-20"),
        "cot_nfe2_vs_cfm_nfe4": versus("cot", "midpoint-2", "cfm", "midpoint-4"),
        "ot_vs_cot": {},
    }
    for solver, nfe in FLOW_SAMPLERS:
        label = label_of(solver, nfe)
        row = versus("ot", label, "cot", label)
        if row is not None:
            out["ot_vs_cot"][label] = row
    return out


def task_notes(
    task: str,
    methods: dict[str, list[dict[str, Any]]],
    carried_seeds: dict[str, list[int]] | None = None,
) -> list[str]:
    """What keeps a task's runs from being the full, like-for-like benchmark.

    ``carried_seeds``: the training seeds of the methods whose rows an earlier report
    carries (`with_carried_methods`); they are not missing.
    """
    carried_seeds = carried_seeds or {}
    every = [r for rs in methods.values() for r in rs]
    budgets = sorted({(r["demos"], r["demos_collected"], r["steps"]) for r in every})
    eval_episodes = {e["n_episodes"] for r in every for e in r["evals"].values()}
    seeds = {METHODS[m]: [r["seed"] for r in rs] for m, rs in methods.items()}
    seeds |= {METHODS[m]: list(s) for m, s in carried_seeds.items()}
    seeds = {METHODS[m]: seeds[METHODS[m]] for m in METHODS if METHODS[m] in seeds}
    agents = {json.dumps(shared_settings(r["agent"])) for r in every}
    default = TASKS.get(task)
    notes = []
    if any(r["quick"] for r in every):
        notes.append(
            f"quick mode (tiny budgets, episodes of at most {QUICK_EPISODE_STEPS} env steps):"
            " these numbers say nothing about the methods"
        )
    elif (
        default is not None
        and any(demos < default.demos or steps < default.steps for _, demos, steps in budgets)
    ) or any(n < DEFAULT_EVAL_EPISODES for n in eval_episodes):
        notes.append("below the default budget")
    if len(budgets) > 1:
        notes.append(f"methods trained on different (demos, collected, steps) {budgets}")
    if len(agents) > 1:
        notes.append(f"methods trained with different agent settings {sorted(agents)}")
    if len({tuple(s) for s in seeds.values()}) > 1:
        notes.append(f"methods have different training seeds {seeds}")
    missing = [METHODS[m] for m in METHODS if m not in methods and m not in carried_seeds]
    missing += [
        f"{METHODS[m]} s{r['seed']} {label_of(*s)}"
        for m, rs in methods.items()
        for r in rs
        for s in samplers_of(m)
        if label_of(*s) not in r["evals"]
    ]
    if missing:
        notes.append("partial: missing " + ", ".join(missing))
    return notes


def method_summary(method: str, runs: list[dict[str, Any]]) -> dict[str, Any]:
    """One table row: training CPU minutes and every sampler's numbers over the seeds."""
    return {
        "train_cpu_min": spread(
            [None if r["train_cpu_s"] is None else r["train_cpu_s"] / 60 for r in runs]
        ),
        "samplers": {
            label_of(*s): {
                k: cell(runs, label_of(*s), k)
                for k in ("success", "score", "trajectory_variance", "mean_length")
            }
            for s in samplers_of(method)
        },
    }


def summarise(runs: dict[str, dict[str, list[dict[str, Any]]]]) -> dict[str, Any]:
    """The tables' numbers per task and method, the verdicts and what the runs lack."""
    tasks: dict[str, Any] = {}
    for task in [t for t in TASKS if t in runs] + sorted(set(runs) - set(TASKS)):
        methods = dict(sorted(runs[task].items(), key=lambda kv: list(METHODS).index(kv[0])))
        first = next(iter(methods.values()))[0]
        tasks[task] = {
            "obs_mode": first["obs_mode"],
            "demos": first["demos"],
            "demos_collected": first["demos_collected"],
            "steps": first["steps"],
            "agent": {k: first["agent"].get(k) for k in SHARED_SETTINGS},
            "eval_episodes": sorted(
                {
                    e["n_episodes"]
                    for rs in methods.values()
                    for r in rs
                    for e in r["evals"].values()
                }
            ),
            "seeds": {m: [r["seed"] for r in rs] for m, rs in methods.items()},
            "score_name": next(
                (
                    e["score_name"]
                    for rs in methods.values()
                    for r in rs
                    for e in r["evals"].values()
                ),
                "score",
            ),
            "notes": task_notes(task, methods),
            "imported": {
                f"{METHODS[m]} s{r['seed']}": r["imported_from"]
                for m, rs in methods.items()
                for r in rs
                if r.get("imported_from")
            },
            "methods": {m: method_summary(m, rs) for m, rs in methods.items()},
            "verdicts": task_verdicts(methods),
        }
    return tasks


def with_carried_methods(
    task: str,
    t: dict[str, Any],
    methods: dict[str, list[dict[str, Any]]],
    old: dict[str, Any] | None,
) -> dict[str, Any]:
    """``t`` (a task's summary of its run records ``methods``) plus the rows an earlier
    report carried for that task (``old``) of the methods no record backs.

    A carried row stays beside the new runs only when both were trained with the same
    observations, demos, steps and agent settings (the benchmark's like-for-like rule);
    otherwise the new runs replace the carried summary. A headline comparison keeps the
    carried verdict while neither of its methods has new runs; one between a carried and a
    new method needs the carried method's episodes, which were not kept, so it is left out.
    """
    if old is None:
        return t
    dates = old.get("carried_methods") or (
        dict.fromkeys(old["methods"], old["carried_from"]) if "carried_from" in old else {}
    )
    carried = {m: date for m, date in dates.items() if m not in methods}
    same = all(old[k] == t[k] for k in ("obs_mode", "demos", "steps")) and shared_settings(
        old["agent"]
    ) == shared_settings(t["agent"])
    if not carried or not same:
        return t
    order = list(METHODS)
    merged = {**t["methods"], **{m: old["methods"][m] for m in carried}}
    seeds = {**t["seeds"], **{m: old["seeds"][m] for m in carried}}
    verdicts = dict(t["verdicts"])
    for key, pair in VERDICT_METHODS.items():
        if not any(m in methods for m in pair):
            verdicts[key] = old["verdicts"][key]
    carried_names = {METHODS[m] for m in carried}
    return {
        **t,
        "eval_episodes": sorted(set(t["eval_episodes"]) | set(old["eval_episodes"])),
        "seeds": {m: seeds[m] for m in order if m in seeds},
        "notes": task_notes(task, methods, {m: old["seeds"][m] for m in carried}),
        "imported": {
            **{k: v for k, v in old.get("imported", {}).items() if k.split()[0] in carried_names},
            **t["imported"],
        },
        "methods": {m: merged[m] for m in order if m in merged},
        "verdicts": verdicts,
        "carried_methods": {m: carried[m] for m in order if m in carried},
    }


def report(out: Path, results_dir: Path) -> None:
    """Write the md, JSON and PNGs to ``results_dir`` from the runs cached under ``out``.

    The JSON keeps every run record it reports on (key :data:`RECORDS_KEY`), and the next
    report reads them back: runs trained on another machine, or whose cache was deleted,
    stay in the tables until a cached run of the same (task, method, seed) replaces them.
    Delete the JSON to report on the cache alone.
    """
    json_path = results_dir / f"{STEM}.json"
    previous = json.loads(json_path.read_text()) if json_path.exists() else {}
    runs = merged_runs(load_runs(out), kept_runs(previous))
    carried = carried_tasks(previous, runs)
    if not runs and not carried:
        raise SystemExit(f"no runs under {out} and no earlier report in {results_dir}")
    every = [r for ms in runs.values() for rs in ms.values() for r in rs]
    earlier = previous.get("tasks", {})
    tasks = {
        task: with_carried_methods(task, t, runs[task], earlier.get(task))
        for task, t in summarise(runs).items()
    }
    tasks |= carried
    keeps_old = carried or any("carried_methods" in t for t in tasks.values())
    old = previous.get("config", {}) if keeps_old else {}
    machines = sorted({r["machine"] for r in every} | set(old.get("machines", [])))
    trained = sorted([r["trained_at"] for r in every] + old.get("trained", []))
    results = {
        "config": {
            "out": repo_relative(out),
            "machines": machines,
            "trained": [trained[0], trained[-1]],
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        },
        "tasks": {t: tasks[t] for t in [*TASKS, *sorted(set(tasks) - set(TASKS))] if t in tasks},
        RECORDS_KEY: runs,
    }
    results_dir.mkdir(parents=True, exist_ok=True)
    write_json(json_path, results)
    write_markdown(results, results_dir / f"{STEM}.md", list(TASKS))
    for task, t in results["tasks"].items():
        png = results_dir / f"{STEM}_{task}.png"
        if "carried_from" not in t or not png.exists():
            plot_task(task, t, png)
    print(f"wrote {results_dir / STEM}.md, .json and {len(results['tasks'])} PNGs", flush=True)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument(
        "command",
        nargs="?",
        choices=["run", "report", "import-recipe"],
        default="run",
        help="run: train, evaluate, then report (default); report: tables only; "
        "import-recipe: take the learning-curve runs of --tasks (pusht: pusht_recipe.py's, "
        "pusht-pixels: pusht_pixels.py's; --recipe) as this script's (then `run --tasks "
        "TASK` evaluates them)",
    )
    parser.add_argument(
        "--recipe", default=None, help="import-recipe's runs folder (default: the task's)"
    )
    parser.add_argument("--tasks", nargs="+", choices=list(TASKS), default=None)
    parser.add_argument("--methods", nargs="+", choices=list(METHODS), default=list(METHODS))
    parser.add_argument("--seeds", type=int, default=1, help="training seeds 0 .. N-1")
    parser.add_argument("--steps", type=int, default=None, help="gradient steps (all tasks)")
    parser.add_argument("--episodes", type=int, default=None, help="demos collected (all tasks)")
    parser.add_argument("--eval-episodes", type=int, default=None)
    parser.add_argument("--jobs", type=int, default=1, help="runs side by side (one a core)")
    parser.add_argument("--quick", action="store_true", help="tiny budgets, minutes (CI)")
    parser.add_argument("--out", default=None, help="runs folder")
    parser.add_argument("--results", default=None, help="where the md, JSON and PNGs go")
    args = parser.parse_args(argv)
    out = Path(args.out or ("runs/success_vs_nfe_quick" if args.quick else "runs/success_vs_nfe"))
    out = out.resolve()  # train.json records the dataset path: keep it valid from any cwd
    results = (
        Path(args.results)
        if args.results
        else (out / "results" if args.quick else Path("docs/results"))
    )
    torch.set_num_threads(1)
    if args.command == "import-recipe":
        tasks = args.tasks or ["pusht"]
        if not set(tasks) <= set(RECIPE_RUNS):
            parser.error(f"import-recipe takes the tasks {list(RECIPE_RUNS)}, got {tasks}")
        if len(tasks) > 1 and args.recipe:
            parser.error("--recipe names one task's runs folder: import one task at a time")
        for task in tasks:
            recipe = Path(args.recipe or RECIPE_RUNS[task][0])
            import_recipe(task, TASKS[task], task_and_mode(task), recipe, out)
        return
    if args.command == "run":
        tasks = args.tasks or (list(QUICK_TASKS) if args.quick else list(TASKS))
        eval_episodes = args.eval_episodes or (
            QUICK_EVAL_EPISODES if args.quick else DEFAULT_EVAL_EPISODES
        )
        json_path = results / f"{STEM}.json"
        kept = kept_runs(json.loads(json_path.read_text())) if json_path.exists() else {}
        units = []
        for task in tasks:
            default = QUICK_BUDGETS.get(task, QUICK_BUDGET) if args.quick else TASKS[task]
            budget = replace(
                default, demos=args.episodes or default.demos, steps=args.steps or default.steps
            )
            todo = []
            for seed in range(args.seeds):
                for method in args.methods:
                    unit = (
                        task, method, seed, budget, eval_episodes, out, args.quick,
                        samplers_of(method),
                    )  # fmt: skip
                    if kept_record_covers(kept, unit):
                        print(f"kept {task} {method}-s{seed}: recorded in {json_path}", flush=True)
                    else:
                        todo.append(unit)
            if any(not (out / task / f"{u[1]}-s{u[2]}" / "model.zip").exists() for u in todo):
                # Collected here, once, before any run of the task needs the demos.
                demo_dataset(*task_and_mode(task), budget.demos, out / "datasets")
            units += todo
        run_all(units, args.jobs, run_one)
    report(out, results)


if __name__ == "__main__":
    main()
