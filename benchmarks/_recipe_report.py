"""The pieces of the push-T learning-curve report (`pusht_recipe.py report`, and
`pusht_pixels.py`'s, which reads the same run folders): the runs under a folder and those an
earlier report's JSON kept, their table cells, the sampler and executed-actions tables, and
the coverage curves against steps and CPU minutes."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


def load_runs(root: Path) -> list[dict[str, Any]]:
    runs = []
    for config_path in sorted(root.glob("*/*/config.json")):
        curve_path = config_path.parent / "curve.jsonl"
        if not curve_path.exists():
            continue
        points = [json.loads(line) for line in curve_path.read_text().splitlines() if line]
        if points:
            run = {"config": json.loads(config_path.read_text()), "points": points}
            for key in ("samplers", "execution", "straightness"):
                extra = config_path.parent / f"{key}.json"
                if extra.exists():
                    run[key] = json.loads(extra.read_text())
            runs.append(run)
    return runs


def _name(record: dict[str, Any], name: str | None = None) -> str:
    """A run's name in a table, marked when its episodes were cut short."""
    cut = record.get("episode_steps")
    name = name or record["name"]
    return name if cut is None else f"{name} (episodes cut at {cut} steps)"


def _headline(point: dict[str, Any]) -> tuple[str, str]:
    return ("midpoint-2", "euler-1") if "midpoint-2" in point else ("ddim-20", "ddim-100")


def _cell(point: dict[str, Any], label: str) -> str:
    """``coverage / success`` of one sampler at a curve point; a dash where the point
    did not evaluate it (``FINAL_ONLY``)."""
    if label not in point:
        return "—"
    return f"{point[label]['coverage']:.3f} / {point[label]['success']:.2f}"


NOTES_MARKER = "<!-- notes: kept by `report` -->"


def _run_key(run: dict[str, Any]) -> tuple[str, str, int]:
    c = run["config"]
    return c["name"], c["method"], c["seed"]


#: ``run`` arguments that do not change what a run trains (where its output goes, when a
#: call stops, how it is evaluated); the others must match to call two runs the same run.
UNTRAINED_ARGS = {
    "command", "resume", "stop_at", "out", "threads", "eval_episodes", "final_samplers",
}  # fmt: skip
#: Config entries a run records about itself rather than about what it trains.
RUN_FACTS = {"machine", "date", "resumed"}


def _trained_settings(config: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in config.items() if k not in UNTRAINED_ARGS | RUN_FACTS}


def _reproduces(local: dict[str, Any], committed: dict[str, Any]) -> bool:
    """Whether ``local`` and ``committed`` are one run trained twice, or one run reported
    at two times: the same settings, the steps of one among the other's, and at every
    step both evaluated the same per-episode coverage at every sampler both ran."""
    if _trained_settings(local["config"]) != _trained_settings(committed["config"]):
        return False
    mine = {p["step"]: p for p in local["points"]}
    earlier = {p["step"]: p for p in committed["points"]}
    if not (mine.keys() <= earlier.keys() or earlier.keys() <= mine.keys()):
        return False
    for step in mine.keys() & earlier.keys():
        p, q = mine[step], earlier[step]
        labels = [k for k in p if isinstance(p[k], dict) and k in q]
        if not labels or any(p[k]["episode_coverage"] != q[k]["episode_coverage"] for k in labels):
            return False
    return True


def merge_committed(runs: list[dict[str, Any]], committed: Path) -> list[dict[str, Any]]:
    """``runs`` plus the runs of ``committed`` (an earlier report's JSON) not among them.

    ``runs/`` does not travel between machines, so a report keeps the committed runs whose
    folders are gone; a run present locally replaces its committed record. Where the local
    run is the committed one trained again (`_reproduces`: training is deterministic at a
    fixed thread count) and stopped sooner, the committed points beyond its last step are
    kept too, and the run says to which step it was reproduced (``reproduced_to``). A
    committed run of the same settings that the local one does not reproduce (another
    machine's numbers) stays beside it as an earlier run (`earlier_run`); one of other
    settings is replaced (the name now means the new settings).
    """
    if not committed.exists():
        return runs
    earlier = {_run_key(r): r for r in json.loads(committed.read_text())["runs"]}
    merged = []
    for run in runs:
        old = earlier.pop(_run_key(run), None)
        if old is not None and _reproduces(run, old):
            last = run["points"][-1]["step"]
            beyond = [p for p in old["points"] if p["step"] > last]
            if beyond:
                run = {**run, "points": run["points"] + beyond, "reproduced_to": last}
        elif old is not None and _trained_settings(old["config"]) == _trained_settings(
            run["config"]
        ):
            merged.append(earlier_run(old))
        merged.append(run)
    return sorted([*earlier.values(), *merged], key=_run_key)


def earlier_run(run: dict[str, Any]) -> dict[str, Any]:
    """``run`` renamed as the earlier run of its settings (its training date in the name),
    so a later run of the same name, method and seed does not replace it."""
    config = run["config"]
    date = config.get("date", "")[:10]
    name = f"{config['name']}, earlier run" + (f" ({date})" if date else "")
    return {**run, "config": {**config, "name": name}, "earlier_run": True}


def _sampler_table(
    runs: list[dict[str, Any]], grids: Sequence[Sequence[tuple[str, int]]]
) -> list[str]:
    """Rows of coverage / success on each sampler grid of ``grids`` (one table a grid) for
    the runs `pusht_recipe.sampler_grid` evaluated."""
    graded = [r for r in runs if "samplers" in r]
    if not graded:
        return []
    lines = ["", "## Latest models on every sampler", "",
             "From `python benchmarks/pusht_recipe.py samplers`: each run's latest saved "
             "EMA model on the same 50 seeds, coverage / success.", ""]  # fmt: skip
    for grid in grids:
        labels = [f"{solver}-{nfe}" for solver, nfe in grid]
        rows = [r for r in graded if set(labels) <= set(r["samplers"]["scores"])]
        if not rows:
            continue
        lines += ["| run | method | step | " + " | ".join(labels) + " |",
                  "|---|---|---|" + "---|" * len(labels)]  # fmt: skip
        for r in rows:
            cells = [r["samplers"]["scores"][label] for label in labels]
            lines.append(
                f"| {_name(r['samplers'], r['config']['name'])} | {r['config']['method']} | "
                f"{r['samplers']['step']} | "
                + " | ".join(f"{c['coverage']:.3f} / {c['success']:.2f}" for c in cells)
                + " |"
            )
        lines.append("")
    return lines


def _execution_table(
    runs: list[dict[str, Any]],
    sampler_sets: Sequence[Sequence[tuple[str, int]]],
    executed: Sequence[int],
) -> list[str]:
    """Coverage / success per executed-actions count (of ``executed``) of
    `pusht_recipe.execution_grid`'s runs: one table a sampler set of ``sampler_sets`` (the
    flows', Diffusion Policy's: their samplers differ)."""
    graded = [r for r in runs if "execution" in r]
    if not graded:
        return []
    lines = ["", "## Actions executed per chunk", "",
             "From `python benchmarks/pusht_recipe.py execution`: each run's latest saved EMA "
             "model executing 8, 4 or 2 rows of every predicted chunk before predicting again "
             "(*trained* is the count the run trained and drew its curve with); same 50 seeds, "
             "coverage / success."]  # fmt: skip
    for samplers in sampler_sets:
        labels = [f"{solver}-{nfe}" for solver, nfe in samplers]
        rows = [r for r in graded if labels[0] in r["execution"]["scores"][str(executed[0])]]
        if not rows:
            continue
        header = [f"{label}, {n} executed" for label in labels for n in executed]
        lines += ["", "| run | method | seed | trained | step | " + " | ".join(header) + " |",
                  "|---|---|---|---|---|" + "---|" * len(header)]  # fmt: skip
        for r in rows:
            scores = r["execution"]["scores"]
            cells = [scores[str(n)][label] for label in labels for n in executed]
            lines.append(
                f"| {_name(r['execution'], r['config']['name'])} | {r['config']['method']} | "
                f"{r['config']['seed']} | "
                f"{r['execution']['trained_n_action_steps']} | {r['execution']['step']} | "
                + " | ".join(f"{c['coverage']:.3f} / {c['success']:.2f}" for c in cells)
                + " |"
            )
    return [*lines, ""]


def _plot(runs: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(13, 9), sharey=True)
    # One colour per run: the default 10-colour cycle repeats once there are more runs.
    colours = plt.get_cmap("tab20")(np.linspace(0, 1, max(len(runs), 1)))
    for r, colour in zip(runs, colours, strict=False):
        c, points = r["config"], r["points"]
        label = f"{c['name']} {c['method']} s{c['seed']}"
        first, second = _headline(points[0])
        for col, key in enumerate((first, second)):
            scored = [p for p in points if key in p]
            steps = [p["step"] for p in scored]
            cpu = [p["train_cpu_s"] / 60 for p in scored]
            cov = [p[key]["coverage"] for p in scored]
            style = "--" if c["method"] == "cfm" else (":" if c["method"] == "dp" else "-")
            axes[col, 0].plot(steps, cov, style, color=colour, marker="o", ms=3, label=label)
            axes[col, 1].plot(cpu, cov, style, color=colour, marker="o", ms=3, label=label)
    for col, name in enumerate(("NFE 2 (midpoint; DP: DDIM 20)", "NFE 1 (Euler; DP: DDIM 100)")):
        axes[col, 0].set_ylabel(f"mean max coverage, {name}")
        axes[col, 0].set_xlabel("training steps")
        axes[col, 1].set_xlabel("training CPU minutes (one core)")
    for ax in axes.flat:
        ax.axhline(0.85, color="grey", lw=0.8)
        ax.grid(alpha=0.3)
    axes[0, 1].legend(fontsize=7, loc="lower right")
    fig.suptitle("push-T: mean max coverage on 50 held-out seeds during training")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
