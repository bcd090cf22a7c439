"""`metaworld_suite.py`'s report: per difficulty group and per task the success of every
(method, sampler) cell with its standard error over training seeds, the two-standard-error
verdicts the protocol targets, the expert check, the CPU minutes and the published anchors,
as markdown, its JSON twin and one plot of success per group against NFE."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from _common import describe_machine, repo_relative, save_figure, write_atomic, write_json
from _metaworld_ddim import DDIM_FILE, ddim_lines
from _metaworld_experts import TRIES_PER_DEMO, success_within
from _nfe_report import RECORDS_KEY
from _runs import METHODS, label_of, shared_settings
from _stats import compare, mean_se

from cot_gym.train import EVAL_SEED

#: 3D Diffusion Policy's published success per group [%] (10 demos, point-cloud observations).
DP3_ANCHORS = {"easy": 90.9, "medium": 72.7, "hard": 38.0}
#: The published one-step anchors: means over their own Adroit + Meta-World task sets [%].
ONE_STEP_ANCHORS = (
    "MP1 (MeanFlow, 1 NFE) reports 78.9 % mean success over its Adroit + Meta-World tasks, "
    "7.3 points above FlowPolicy (consistency flow matching, 1 NFE) and 10.2 above 3D "
    "Diffusion Policy on the same tasks"
)
#: What the agents observe, per ``--obs`` of `metaworld_suite.py`.
OBSERVATIONS = {
    "state": "Meta-World's 39-D state",
    "pixels_agent_pos": "one 84x84 RGB camera and the hand's position and gripper opening",
}
#: The state report the camera report compares with (`carry_over`).
STATE_STEM = "metaworld"


def observation_note(obs_mode: str) -> str:
    """Why the published anchors are beside ours for scale only."""
    return (
        f"The published numbers are on point clouds; ours are on {OBSERVATIONS[obs_mode]}, "
        "so they are beside ours for scale, not a like-for-like comparison."
    )


#: The protocol's targets: (name, method, sampler, reference method, sampler, passing verdicts).
TARGETS = (
    ("COT Euler 1 within 2 SE of DP DDIM 100", "cot", "euler-1", "dp", "ddim-100",
     ("matches", "above")),
    ("COT Euler 1 ahead of CFM Euler 1", "cot", "euler-1", "cfm", "euler-1", ("above",)),
)  # fmt: skip


def cells(samplers: dict[str, list[list[Any]]]) -> list[tuple[str, str]]:
    """Every (method, sampler label) the protocol evaluates, in table order."""
    return [(m, label_of(*s)) for m in METHODS if m in samplers for s in samplers[m]]


def cell_name(method: str, label: str) -> str:
    """A column heading, e.g. ``"COT euler-1"``."""
    return f"{METHODS[method]} {label}"


def success_of(run: dict[str, Any] | None, label: str) -> float | None:
    """A run's success rate at ``label``; None where it has no such evaluation."""
    entry = (run or {}).get("evals", {}).get(label)
    return None if entry is None else entry["success"]


def task_cpu_s(methods: dict[str, list[dict[str, Any]]], expert: dict[str, Any]) -> float:
    """CPU seconds a task has cost: expert check, training and evaluation of every run."""
    runs = [r for rs in methods.values() for r in rs]
    return (
        expert.get("cpu_s", 0.0)
        + sum(r["train_cpu_s"] or 0.0 for r in runs)
        + sum(e.get("cpu_s", 0.0) for r in runs for e in r["evals"].values())
    )


def complete_at(
    methods: dict[str, list[dict[str, Any]]], seed: int, grid: list[tuple[str, str]]
) -> bool:
    """Whether every cell of ``grid`` has an evaluation of training seed ``seed``."""
    by_seed = {m: {r["seed"]: r for r in rs} for m, rs in methods.items()}
    return all(success_of(by_seed.get(m, {}).get(seed), lab) is not None for m, lab in grid)


def summarise(
    runs: dict[str, dict[str, list[dict[str, Any]]]],
    experts: dict[str, dict[str, Any]],
    config: dict[str, Any],
) -> dict[str, Any]:
    """Per task and per group the cells' numbers, the verdicts and what is not done yet.

    A task's cell is the mean over the seeds at which the task is complete, once one is
    (before, over the seeds evaluated so far). A group's cell at a training seed is the mean
    over the group's tasks complete at that seed (every cell evaluated), so all columns
    average the same tasks; the cell is the mean of those over the counted seeds with its
    standard error. Once a seed has every included
    task of the group complete, only such seeds are counted: a seed still running would add
    the mean of an easier or harder subset of the tasks. The verdicts pool the episodes of
    the counted seeds' complete (task, seed) pairs (`_stats.compare`).
    """
    grid = cells(config["samplers"])
    tasks: dict[str, Any] = {}
    groups: dict[str, Any] = {}
    for group, members in config["groups"].items():
        included = config["included"][group]
        seeds = range(config["seeds"][group])
        done = {s: [] for s in seeds}
        for name in members:
            task = f"mw-{name}"
            methods = runs.get(task, {})
            status = "in" if task in included else (
                "left out" if task in config["left_out"] else "expert not checked"
            )  # fmt: skip
            row: dict[str, Any] = {"group": group, "status": status}
            if task in experts:
                row["expert_success"] = success_within(experts[task], config["demos"])
                row["expert_episodes"] = config["expert_episodes"].get(task)
                row["cpu_min"] = task_cpu_s(methods, experts[task]) / 60
            by_seed = {m: {r["seed"]: r for r in rs} for m, rs in methods.items()}
            row["seeds_done"] = [s for s in seeds if complete_at(methods, s, grid)]
            # As for groups: once a seed is complete, a seed still running would give some
            # columns of the row one more seed than others.
            task_seeds = row["seeds_done"] or seeds
            row["cells"] = {
                cell_name(m, lab): mean_se(
                    [
                        v
                        for s in task_seeds
                        if (v := success_of(by_seed.get(m, {}).get(s), lab)) is not None
                    ]
                )
                for m, lab in grid
            }
            for s in row["seeds_done"]:
                if task in included:
                    done[s].append(task)
            tasks[task] = row
        whole = {s for s, ts in done.items() if ts and len(ts) == len(included)}
        counted = {s: ts for s, ts in done.items() if ts and (s in whole or not whole)}
        per_seed = {
            cell_name(m, lab): [
                float(np.mean([success_of(_run(runs, t, m, s), lab) for t in ts]))
                for s, ts in counted.items()
            ]
            for m, lab in grid
        }
        verdicts = {}
        for name, m1, l1, m2, l2, passing in TARGETS:
            if (m1, l1) not in grid or (m2, l2) not in grid:
                continue
            pairs = [(t, s) for s, ts in counted.items() for t in ts]
            a = [v for t, s in pairs for v in _run(runs, t, m1, s)["evals"][l1]["episode_success"]]
            b = [v for t, s in pairs for v in _run(runs, t, m2, s)["evals"][l2]["episode_success"]]
            if len(a) > 1 and len(b) > 1:
                result = compare([float(v) for v in a], [float(v) for v in b])
                verdicts[name] = {**result, "met": result["verdict"] in passing}
        groups[group] = {
            "tasks": len(members),
            "included": len(included),
            "done_per_seed": {str(s): len(ts) for s, ts in done.items()},
            "seeds_counted": sorted(counted),
            "cells": {k: mean_se(v) for k, v in per_seed.items()},
            "verdicts": verdicts,
            "cpu_min": sum(tasks[f"mw-{n}"].get("cpu_min", 0.0) for n in members),
        }
    return {"groups": groups, "tasks": tasks}


def _run(runs: dict[str, Any], task: str, method: str, seed: int) -> dict[str, Any] | None:
    return next((r for r in runs.get(task, {}).get(method, []) if r["seed"] == seed), None)


def carry_over(
    summary: dict[str, Any],
    runs: dict[str, dict[str, list[dict[str, Any]]]],
    state_runs: dict[str, dict[str, list[dict[str, Any]]]],
    config: dict[str, Any],
) -> dict[str, Any]:
    """Per group, camera against state on the same (task, seed) pairs: the tasks complete
    at a seed in both reports, each cell's mean success over those pairs from either."""
    grid = cells(config["samplers"])
    result = {}
    for group, members in config["groups"].items():
        pairs = [
            (task, seed)
            for task in (f"mw-{n}" for n in members)
            for seed in summary["tasks"][task]["seeds_done"]
            if complete_at(state_runs.get(task, {}), seed, grid)
        ]
        result[group] = {
            "pairs": [list(p) for p in pairs],
            "cells": {
                cell_name(m, lab): {
                    source: float(np.mean([success_of(_run(r, t, m, s), lab) for t, s in pairs]))
                    for source, r in (("pixels", runs), ("state", state_runs))
                }
                for m, lab in grid
            }
            if pairs
            else {},
        }
    return result


def carry_over_lines(groups: dict[str, Any], grid: list[str]) -> list[str]:
    """`carry_over` as a markdown section."""
    lines = [
        "## Camera against state",
        "",
        f"Success [%] from the camera / from the state report (`{STATE_STEM}.md`), on the "
        "same (task, training seed) pairs: those complete in both.",
        "",
        "| group | pairs |" + "".join(f" {h} |" for h in grid),
        "|---|---|" + "---|" * len(grid),
    ]
    for group, g in groups.items():
        lines.append(
            f"| {group} | {len(g['pairs'])} |"
            + "".join(
                f" {100 * g['cells'][h]['pixels']:.0f} / {100 * g['cells'][h]['state']:.0f} |"
                if g["cells"]
                else " - |"
                for h in grid
            )
        )
    return [*lines, ""]


def unfinished(summary: dict[str, Any]) -> list[str]:
    """Per group what the protocol still lacks, e.g. ``"hard: tasks done s0 2, s1 0 of 6"``."""
    lines = []
    for group, g in summary["groups"].items():
        if any(n < g["included"] for n in g["done_per_seed"].values()):
            done = ", ".join(f"s{seed} {n}" for seed, n in g["done_per_seed"].items())
            lines.append(f"{group}: tasks done {done} of {g['included']}")
    return lines


def _pct(c: dict[str, Any] | None) -> str:
    if c is None:
        return "-"
    text = f"{100 * c['mean']:.0f}"
    return text + (f" ± {100 * c['se']:.0f}" if c["se"] is not None else "")


def markdown(results: dict[str, Any], command: str) -> str:
    """The report as markdown."""
    c, s = results["config"], results["summary"]
    obs_mode = c.get("obs_mode", "state")
    grid = [cell_name(m, lab) for m, lab in cells(c["samplers"])]
    a = c.get("agent") or {}
    network = (
        f"`{a['policy']}`{' ' + str(a['policy_kwargs']) if a['policy_kwargs'] else ''}, "
        f"batch {a['batch_size']}, lr "
        f"{a['learning_rate']:g}, chunks of {a['horizon']} actions from {a['n_obs_steps']} "
        f"observations ({a['n_action_steps']} executed)"
        if a
        else "the task's recipe"
    )
    lines = [
        f"# Meta-World, {c['demos']} demos per task"
        + ("" if obs_mode == "state" else ", from a camera")
        + ": COT, CFM, OT-CFM and Diffusion Policy",
        "",
        f"Written by `python benchmarks/metaworld_suite.py` on {c['date']} from the runs "
        f"cached under `{c['out']}` and the run records kept in the JSON twin (key "
        f"`{RECORDS_KEY}`). Machine: {'; '.join(c['machines']) or describe_machine()}; one "
        f"process, one torch thread. The Meta-World V3 tasks (`mw-<name>`, observing "
        f"{OBSERVATIONS[obs_mode]}) in 3D Diffusion Policy's difficulty groups; per task "
        f"{c['demos']} successful demos of Meta-World's scripted expert, {c['steps']:,} "
        f"gradient steps of {network}, the same for every method. Training seeds: "
        + ", ".join(f"{g} {n}" for g, n in c["seeds"].items())
        + f". Evaluation: {', '.join(map(str, c['eval_episodes'])) or '-'} held-out reset "
        f"seeds from {EVAL_SEED} per cell, EMA weights, fresh noise per chunk. "
        + observation_note(obs_mode),
        "",
        f"Reproduce (resumable: a stopped run continues from its cache): `{command}`.",
        "",
    ]
    if c["quick"]:
        lines += ["**Quick mode (tiny budgets): these numbers say nothing about the methods.**", ""]
    todo = unfinished(s)
    if todo:
        lines += ["**Unfinished:** " + "; ".join(todo) + f". Continue with `{command}`.", ""]
    if c["left_out"]:
        lines += ["**Left out:** " + "; ".join(c["left_out"].values()) + ".", ""]
    if set(c["eval_episodes"]) - {50}:
        lines += [
            f"Evaluation episodes per cell: {c['eval_episodes']} (the protocol's 50 cut "
            "where the session's CPU time demanded it).",
            "",
        ]
    lines += [
        "## Per group",
        "",
        "Success [%]: per training seed the mean over the group's tasks with every cell done "
        "at that seed, then the mean over the seeds counted ± its standard error (none for "
        "one seed). Once a seed has every task of the group done, only such seeds are "
        "counted (a seed still running would add an easier or harder subset); *seeds* names "
        "them. DP3: 3D Diffusion Policy's published group mean (10 demos, point clouds).",
        "",
        "| group | tasks done / in group | seeds | CPU min |" + "".join(f" {h} |" for h in grid)
        + " DP3, 10 demos (point clouds) |",
        "|---|---|---|---|" + "---|" * (len(grid) + 1),
    ]  # fmt: skip
    for group, g in s["groups"].items():
        done = ", ".join(f"s{k}: {n}" for k, n in g["done_per_seed"].items())
        counted = ", ".join(map(str, g.get("seeds_counted", []))) or "-"
        anchor = DP3_ANCHORS.get(group)
        lines.append(
            f"| {group} | {done} of {g['included']} ({g['tasks']} in group) | {counted} | "
            f"{g['cpu_min']:.0f} |" + "".join(f" {_pct(g['cells'][h])} |" for h in grid)
            + f" {'-' if anchor is None else f'{anchor:g}'} |"
        )  # fmt: skip
    lines += ["", f"One-step anchors: {ONE_STEP_ANCHORS}. {observation_note(obs_mode)}", ""]
    if "carry_over" in results:
        lines += carry_over_lines(results["carry_over"], grid)
    lines += [f"![success per group against NFE]({c['stem']}.png)", "", "## Targets", ""]
    lines += [
        "Episodes of the complete (task, seed) pairs of the counted seeds pooled; *matches* = "
        "the means "
        "differ by at most two standard errors of the difference (`benchmarks/_stats.py`).",
        "",
    ]
    for group, g in s["groups"].items():
        for name, _, _, _, _, _ in TARGETS:
            v = g["verdicts"].get(name)
            lines.append(
                f"- {group}: {name}: "
                + (
                    f"**{'yes' if v['met'] else 'no'}** — {100 * v['a']:.1f} vs "
                    f"{100 * v['b']:.1f} % (difference {100 * v['diff']:+.1f}, 2 SE "
                    f"{100 * v['two_se']:.1f}: {v['verdict']})."
                    if v
                    else "not computed (no task done)."
                )
            )
    lines += [
        "",
        "## Per task",
        "",
        f"Expert: its success rate over {TRIES_PER_DEMO * c['demos']} tries (seeds 0 ..), and "
        f"the expert episodes whose successes are the {c['demos']} demos. Cells: success [%], "
        "mean over the seeds done ± its standard error.",
        "",
        "| task | group | expert | episodes | seeds done | CPU min |"
        + "".join(f" {h} |" for h in grid),
        "|---|---|---|---|---|---|" + "---|" * len(grid),
    ]
    for task, t in s["tasks"].items():
        expert = f"{100 * t['expert_success']:.0f} %" if "expert_success" in t else "-"
        lines.append(
            f"| {task}{'' if t['status'] == 'in' else ' (' + t['status'] + ')'} | {t['group']} | "
            f"{expert} | "
            f"{t.get('expert_episodes') or '-'} | "
            f"{', '.join(map(str, t['seeds_done'])) or '-'} | {t.get('cpu_min', 0.0):.0f} |"
            + "".join(f" {_pct(t['cells'][h])} |" for h in grid)
        )
    total = sum(g["cpu_min"] for g in s["groups"].values())
    lines += ["", f"CPU minutes in all: {total:.0f} (expert check, training and evaluation).", ""]
    return "\n".join(lines)


def plot(results: dict[str, Any], path: Path) -> None:
    """Success per group against NFE (log x), one line per method, DP3's anchor dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = results["summary"]["groups"]
    fig, axes = plt.subplots(1, len(groups), figsize=(4 * len(groups), 3.6), squeeze=False)
    for ax, (group, g) in zip(axes[0], groups.items(), strict=True):
        for i, method in enumerate(m for m in METHODS if m in results["config"]["samplers"]):
            points = [
                (int(lab.rsplit("-", 1)[1]), c)
                for m, lab in cells(results["config"]["samplers"])
                if m == method and (c := g["cells"][cell_name(m, lab)]) is not None
            ]
            if points:
                ax.errorbar(
                    [n for n, _ in points],
                    [100 * c["mean"] for _, c in points],
                    yerr=[100 * (c["se"] or 0.0) for _, c in points],
                    fmt="o:" if method == "dp" else "o-",
                    color=f"C{i}",
                    capsize=3,
                    label=METHODS[method],
                )
        if group in DP3_ANCHORS:
            ax.axhline(
                DP3_ANCHORS[group],
                color="gray",
                ls="--",
                lw=1,
                label="DP3, 10 demos (point clouds)",
            )
        done = ", ".join(f"s{k} {n}" for k, n in g["done_per_seed"].items())
        ax.set_title(f"{group} ({done} of {g['included']} tasks)", fontsize=9)
        ax.set_xscale("log")
        ax.set_xticks([1, 2, 4, 10, 100], ["1", "2", "4", "10", "100"])
        ax.set_xlabel("network evaluations per chunk (NFE)")
        ax.set_ylim(-3, 103)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("success [%]")
    axes[0][0].legend(fontsize=7)
    c = results["config"]
    fig.suptitle(
        f"Meta-World, {c['demos']} demos per task ({OBSERVATIONS[c.get('obs_mode', 'state')]})",
        fontsize=10,
    )
    fig.tight_layout()
    save_figure(fig, path)


def write_report(
    runs: dict[str, dict[str, list[dict[str, Any]]]],
    experts: dict[str, dict[str, Any]],
    config: dict[str, Any],
    out: Path,
    results_dir: Path,
    stem: str,
    command: str,
) -> None:
    """Write ``<stem>.md``, ``.json`` (the run records kept under :data:`RECORDS_KEY`) and
    ``.png`` to ``results_dir`` from ``runs`` (the cached runs and earlier kept records)."""
    every = [r for ms in runs.values() for rs in ms.values() for r in rs]
    agents = {repr(shared_settings(r["agent"])) for r in every}
    if len(agents) > 1:
        raise SystemExit(f"runs of different agent settings under {out}: {sorted(agents)}")
    config = {
        **config,
        "stem": stem,
        "out": repo_relative(out),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machines": sorted({r["machine"] for r in every}),
        "eval_episodes": sorted({e["n_episodes"] for r in every for e in r["evals"].values()}),
        "agent": shared_settings(every[0]["agent"]) if every else None,
    }
    results = {"config": config, "summary": summarise(runs, experts, config)}
    state = results_dir / f"{STATE_STEM}.json"
    if config.get("obs_mode", "state") != "state" and state.exists():
        state_runs = json.loads(state.read_text()).get(RECORDS_KEY, {})
        results["carry_over"] = carry_over(results["summary"], runs, state_runs, config)
    results[RECORDS_KEY] = runs
    results_dir.mkdir(parents=True, exist_ok=True)
    write_json(results_dir / f"{stem}.json", results)
    ddim = ddim_lines(results_dir / DDIM_FILE) if stem == "metaworld" else []
    write_atomic(results_dir / f"{stem}.md", markdown(results, command) + "\n".join(ddim))
    plot(results, results_dir / f"{stem}.png")
    print(f"wrote {results_dir / stem}.md, .json and .png", flush=True)
