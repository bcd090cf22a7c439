"""`diversity.py`'s report: the markdown (per method and sampler: success, mode shares
against the demos', trajectory variance) and the plot of the maze ball paths at NFE 1."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from _common import kept_notes, save_figure, write_atomic
from _modes import DIRECTIONS, LARGE_ERROR_DEG, MAZE, NEITHER_DEG, ROUTES

from cot_gym.tasks import get_task
from cot_gym.train import EVAL_SEED

#: Below this line of the md, the notes written by hand survive a rewrite.
NOTES_MARKER = "<!-- notes: kept by `benchmarks/diversity.py` -->"


def _tv_line(rows: dict[str, dict[str, Any]], where: str) -> list[str]:
    """The sentence comparing COT's and CFM's trajectory variance at Euler NFE 1."""
    cot, cfm = rows.get("COT euler-1"), rows.get("CFM euler-1")
    if cot is None or cfm is None:
        return []
    a, b = cot["trajectory_variance"], cfm["trajectory_variance"]
    return [
        f"Trajectory variance at Euler NFE 1 {where}: COT **{a:.1f}**, CFM **{b:.1f}** "
        f"(COT / CFM = {a / b:.2f}).",
        "",
    ]


def _share_table(
    rows: dict[str, dict[str, Any]],
    names: Sequence[str],
    demos: dict[str, dict[str, float]],
    coverage: bool,
) -> list[str]:
    """Rows of success, shares (and the first name's share minus the demos'), TV."""
    first = names[0]
    head = "| method | sampler | success |" + (" mean max coverage |" if coverage else "")
    head += "".join(f" {n} |" for n in names) + f" {first} − demos | trajectory variance |"
    lines = [head, "|---" * (head.count("|") - 1) + "|"]
    for label, r in rows.items():
        demo = demos[label]
        s = r["shares"]
        cells = [r["method"], r["sampler"], f"{r['success']:.2f}"]
        cells += [f"{r['mean_max_coverage']:.3f}"] if coverage else []
        cells += [f"{s[n]:.2f}" for n in names]
        cells += ["-" if demo is None else f"{s[first] - demo[first]:+.2f}"]
        cells += [f"{r['trajectory_variance']:.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _shares_text(shares: dict[str, float] | None) -> str:
    if shares is None:
        return "none (no such demo)"
    return ", ".join(f"{k} {v:.2f}" for k, v in shares.items())


def write_markdown(results: dict[str, Any], path: Path, stem: str) -> None:
    """The report; notes below :data:`NOTES_MARKER` in an existing ``path`` are kept."""
    c, maze, pusht = results["config"], results["maze"], results["pusht"]
    first_row = next(iter(maze["rows"].values()))
    a = first_row["agent"]
    network = a["policy"] + (f" {a['policy_kwargs']}" if a["policy_kwargs"] else "")
    n = c["eval_episodes"]
    lines = [
        "# Diversity: trajectory variance and mode shares per method and NFE",
        "",
        f"Written by `benchmarks/diversity.py` on {c['date']}; machine: {c['machine']}; "
        f"{c['wall_s'] / 60:.1f} min wall for this invocation (what it found cached under "
        f"`{c['out']}` cost next to nothing here).",
        "",
    ]
    if c["quick"]:
        lines += ["**Quick mode (tiny budgets): these numbers say nothing about the methods.**", ""]
    lines += [
        "Each model is loaded anew per sampler and rolled out once per held-out seed, with "
        "fresh seeded noise per chunk and its EMA weights: flows at Euler NFE 1, midpoint NFE 2 "
        "and midpoint NFE 4, Diffusion Policy at DDIM 2, 4 and 10. Trajectory variance: mean "
        "squared DTW distance of the executed action sequences (scaled to [-1, 1] by the "
        "action space) to their DBA barycenter (`cot_gym/trajectory_variance.py`); higher "
        "means more varied behaviour. A share from n episodes has a standard error of at most "
        "sqrt(0.25 / n) (each part states its n).",
        "",
        "## PointMaze Medium: two routes",
        "",
        f"Budget: {maze['demos_collected']} expert demos collected (seeds 0-"
        f"{maze['demos_collected'] - 1}, the {maze['demos']['n']} successful kept), "
        f"`{network}`, {maze['steps']} steps of batch {a['batch_size']}, lr "
        f"{a['learning_rate']:g}, training seed {maze['seed']}, identical for every method; "
        f"{n} held-out seeds {maze['eval_seeds'][0]}-{maze['eval_seeds'][1]} (a share's "
        f"standard error: at most {math.sqrt(0.25 / n):.2f}). A route is west "
        "if the ball visited cell (5, 1) or (6, 1) and none of (4, 4), (5, 4), east the other "
        "way round, else neither (it reached neither route's cells, or both).",
        "",
        f"Demos' routes: {_shares_text(maze['demos']['shares'])}.",
        "",
        *_tv_line(maze["rows"], "on the maze"),
        *_share_table(
            maze["rows"],
            ROUTES,
            dict.fromkeys(maze["rows"], maze["demos"]["shares"]),
            coverage=False,
        ),
        "",
        f"![ball paths at Euler NFE 1]({stem}.png)",
        "",
        "## push-T: two rotation directions",
        "",
    ]
    if "skipped" in pusht:
        lines += [f"Not run: {pusht['skipped']}.", ""]
    else:
        lines += _pusht_lines(pusht)
    write_atomic(path, "\n".join(lines) + "\n" + NOTES_MARKER + kept_notes(path, NOTES_MARKER))


def _pusht_lines(pusht: dict[str, Any]) -> list[str]:
    seeds = pusht["eval_seeds"]
    lines = [
        f"Models: those `benchmarks/pusht_recipe.py run` wrote under `{pusht['runs']}` (not "
        "trained here):",
        "",
        "| method | model | steps (planned) | obs | demos | network | batch | lr |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, m in pusht["models"].items():
        network = m["policy"] + ("" if m["policy_kwargs"] == "{}" else f" {m['policy_kwargs']}")
        partial = "" if m["step"] >= m["planned_steps"] else " **(a checkpoint)**"
        if len(m["steps_evaluated"]) > 1:
            partial += f" **(changed while evaluated: steps {m['steps_evaluated']}; rerun)**"
        lines.append(
            f"| {name} | `{m['model']}` | {m['step']} ({m['planned_steps']}){partial} "
            f"| {m['obs']} | {m['demos']} | `{network}` | {m['batch_size']} | "
            f"{m['lr']:g} |"
        )
    if pusht["waiting"]:
        lines += ["", f"No model yet in {', '.join(pusht['waiting'])}."]
    lines += [
        "",
        f"Evaluation seeds: the first {len(seeds)} reset seeds from {EVAL_SEED} whose start "
        f"block angle is more than {LARGE_ERROR_DEG:g} deg from the goal angle ({seeds[0]}-"
        f"{seeds[-1]}; a share's standard error: at most {math.sqrt(0.25 / len(seeds)):.2f}). "
        "Direction: the sign of the block's net rotation from the reset to the "
        f"episode's end, `ccw` if its angle grew by more than {NEITHER_DEG:g} deg (clockwise on "
        "screen, where y points down), `cw` if it shrank by more, else `neither`. Success: "
        "coverage > 0.95 at some step; coverage: mean over episodes of each one's max.",
        "",
    ]
    for demo_set, d in pusht["demos"].items():
        how = "collected by this run, then read" if d["collected_here"] else "read"
        lines.append(
            f"Demos' directions on large-error starts ({demo_set}: {d['large_error']} of "
            f"{d['demos']} demos): {_shares_text(d['shares'])}; {how} from the stored "
            f"observations in {d['read_s']:.1f} s (replaying `PushTExpert` costs about 0.3 s "
            "CPU a demo, `docs/results/pusht_expert.md`)."
        )
    demos = {
        label: pusht["demos"][pusht["models"][r["method"]]["demo_set"]]["shares"]
        for label, r in pusht["rows"].items()
    }
    return [
        *lines,
        "",
        *_tv_line(pusht["rows"], "on push-T"),
        *_share_table(pusht["rows"], DIRECTIONS, demos, coverage=True),
        "",
    ]


def plot_paths(
    rows: dict[str, dict[str, Any]], paths: dict[str, list[np.ndarray]], path: Path
) -> None:
    """The maze walls and every Euler NFE 1 ball path, one panel per method, coloured by
    route; PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    env = get_task(MAZE).make_env("state")
    maze = env.unwrapped.maze
    size = maze.maze_size_scaling
    walls = [
        maze.cell_rowcol_to_xy(np.array(rc)) for rc in np.argwhere(np.array(maze.maze_map) == 1)
    ]
    env.close()
    colours = {"west": "tab:blue", "east": "tab:orange", "neither": "0.5"}
    fig, axes = plt.subplots(1, len(paths), figsize=(4 * len(paths), 4.3), sharex=True, sharey=True)
    for ax, (method, xys) in zip(np.atleast_1d(axes), paths.items(), strict=True):
        row = rows[f"{method} euler-1"]
        for x, y in walls:
            ax.add_patch(Rectangle((x - size / 2, y - size / 2), size, size, color="0.85"))
        for xy, route in zip(xys, row["episode_label"], strict=True):
            ax.plot(xy[:, 0], xy[:, 1], lw=0.8, alpha=0.6, color=colours[route])
        s = row["shares"]
        ax.set_title(
            f"{method}, Euler NFE 1: success {row['success']:.2f}\n"
            f"west {s['west']:.2f}, east {s['east']:.2f}, neither {s['neither']:.2f}",
            fontsize=9,
        )
        ax.set_aspect("equal")
    fig.tight_layout()
    save_figure(fig, path)
