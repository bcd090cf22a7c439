"""Diffusion Policy against its own DDIM grid on the Meta-World protocol's cached models:
whether DDIM 100 falling below DDIM 10 comes from where the grid starts (``"leading"``
spacing starts 10 steps of 100 at 90, ``"trailing"`` at 99), from the number of steps, or
from the clamp of each step's predicted clean chunk (``clip_sample``)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from _common import describe_machine, repo_relative, write_json

from cot_gym.train import EVAL_SEED, evaluate_agent

#: The results file `ddim_grid` writes beside the protocol's report.
DDIM_FILE = "metaworld_ddim.json"
#: (DDIM steps, clamp the predicted clean chunk, spacing) per evaluation.
DDIM_GRID = (
    (10, True, "leading"), (10, True, "trailing"), (20, True, "leading"),
    (50, True, "leading"), (100, True, "leading"), (100, False, "leading"),
    (10, False, "leading"),
)  # fmt: skip


def ddim_grid(tasks: list[str], out: Path, results: Path, episodes: int) -> None:
    """Evaluate each task's cached ``dp-s0`` model on every `DDIM_GRID` setting."""
    from agents import DiffusionAgent

    rows = []
    for task in tasks:
        model = out / task / "dp-s0" / "model.zip"
        if not model.exists():
            raise SystemExit(f"no Diffusion Policy model at {model}: run the protocol first")
        agent = DiffusionAgent.load(model, device="cpu")
        agent.fast_predict = False  # the grid changes between calls; no traced graph
        for nfe, clip, spacing in DDIM_GRID:
            agent.nfe = nfe
            agent.noise_scheduler.clip_sample, agent.noise_scheduler.spacing = clip, spacing
            result = evaluate_agent(agent, task, "state", episodes, 1, EVAL_SEED,
                                    vectorization="sync")  # fmt: skip
            rows.append({"task": task, "nfe": nfe, "clip_sample": clip, "spacing": spacing,
                         "success": result.success_rate, "episodes": episodes})  # fmt: skip
            print(rows[-1], flush=True)
    date = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    record = {
        "machine": describe_machine(),
        "date": date,
        "models": repo_relative(out),
        "rows": rows,
    }
    write_json(results / DDIM_FILE, record)


def ddim_lines(path: Path) -> list[str]:
    """The report's section on `ddim_grid`'s record at ``path`` (none where it is missing)."""
    if not path.exists():
        return []
    import json

    record: dict[str, Any] = json.loads(path.read_text())
    tasks = list(dict.fromkeys(r["task"] for r in record["rows"]))
    columns = [(n, c, s) for n, c, s in DDIM_GRID]
    header = [f"DDIM {n}{'' if c else ' no clip'}{', trailing' if s == 'trailing' else ''}"
              for n, c, s in columns]  # fmt: skip
    episodes = record["rows"][0]["episodes"]
    lines = [
        "",
        "## Diffusion Policy against its DDIM grid",
        "",
        f"`python benchmarks/metaworld_suite.py ddim --tasks {' '.join(tasks)} --eval-episodes "
        f"{episodes}`, {record['machine']}, {record['date']}: the seed-0 Diffusion Policy model "
        f"of each task, {episodes} episodes from seed {EVAL_SEED} per cell, success. *trailing*: "
        "the grid starts at step 99 (the protocol's *leading* DDIM 10 starts at 90); *no clip*: "
        "each step's predicted clean chunk is not clamped to the actions' range.",
        "",
        "| task | " + " | ".join(header) + " |",
        "|---|" + "---|" * len(header),
    ]
    for task in tasks:
        by = {(r["nfe"], r["clip_sample"], r["spacing"]): r["success"]
              for r in record["rows"] if r["task"] == task}  # fmt: skip
        lines.append(f"| {task} | " + " | ".join(f"{100 * by[c]:.0f} %" for c in columns) + " |")
    means = [
        sum(r["success"] for r in record["rows"] if (r["nfe"], r["clip_sample"], r["spacing"]) == c)
        / len(tasks)
        for c in columns
    ]
    lines.append("| mean | " + " | ".join(f"{100 * m:.0f} %" for m in means) + " |")
    return [*lines, ""]
