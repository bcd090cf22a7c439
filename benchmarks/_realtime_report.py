"""`realtime.py`'s report: the latency table (and the delay it is at the task's control
rate), score / success against d per sampler and joining, each joining at its own delay, the
"does COT keep its d = 0 success" verdicts, whether a prefix-trained model keeps its plain
model's synchronous result, the jerk table and the figure.

A result row holds ``success`` and, on a task with a score (push-T's coverage), ``coverage``,
for one training seed (``seed``, 0 where a row has none); the tables and the figure show each
cell's mean over the seeds evaluated, with its standard error over seeds (`over_seeds`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from _common import save_figure, write_atomic
from _stats import mean_se

from cot_gym.wrappers.runtimes import steps_for

#: (label, model folder, solver, NFE); DDIM has no solver.
SAMPLERS = [
    ("COT euler-1", "cot", "euler", 1),
    ("COT midpoint-2", "cot", "midpoint", 2),
    ("CFM midpoint-4", "cfm", "midpoint", 4),
    ("DP ddim-20", "dp", None, 20),
    ("DP ddim-100", "dp", None, 100),
    # COT trained with prefix_rows (agents.prefix): the executing rows are a condition.
    ("COT-prefix euler-1", "cotp", "euler", 1),
    ("COT-prefix midpoint-2", "cotp", "midpoint", 2),
    # The same with prefix_weighting="balanced" (benchmarks/run_realtime_prefix.sh balanced).
    ("COT-prefix-balanced midpoint-2", "cotpb", "midpoint", 2),
    # Diffusion Policy trained with prefix_rows, its plain training's "DP ddim-20" beside it.
    ("DP-prefix ddim-20", "dpp", None, 20),
]
ALL_JOINS = ("switch", "ensemble", "rtc", "best_of_n", "bid", "prefix")
KEEP_UP_TO = 4  # the delay up to which a joining should keep the d = 0 success
KEEP_TOLERANCE = 0.05
#: A prefix-trained model "keeps" its plain model's synchronous cell at d when it reaches
#: this share of it, within two standard errors.
KEEP_SHARE = 0.9


def metric(data: dict[str, Any]) -> str:
    """The main number of a cell: the task's score where it has one, else success."""
    return "coverage" if data.get("score_name", "coverage") else "success"


#: The numbers of a cell that are averaged over training seeds.
POOLED = ("coverage", "success", "jerk_mean", "jerk_max")


def over_seeds(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (sampler, join, d): the mean of its training seeds' rows, with ``seeds``
    (how many) and, where there are two or more, ``<key>_se``: the standard error of the
    mean over seeds (sample standard deviation / sqrt(seeds))."""
    groups: dict[tuple[str, str, int], list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault((row["sampler"], row["join"], row["delay"]), []).append(row)
    pooled = []
    for group in groups.values():
        row = {**group[0], "seeds": len(group)}
        row.pop("seed", None)
        for key in POOLED:
            values = [r[key] for r in group if r.get(key) is not None]
            if len(values) < len(group):
                continue  # a task without this number (PointMaze has no coverage)
            pooled_value = mean_se(values)
            row[key] = pooled_value["mean"]
            if pooled_value["se"] is not None:
                row[f"{key}_se"] = pooled_value["se"]
        pooled.append(row)
    return pooled


def cell(row: dict[str, Any]) -> str:
    """A cell's text; a mean over training seeds carries its SE and ``(seeds)``."""

    def value(key: str, digits: int) -> str:
        se = row.get(f"{key}_se")
        return f"{row[key]:.{digits}f}" + ("" if se is None else f" ± {se:.{digits}f}")

    seeds = f" ({row['seeds']})" if row.get("seeds", 1) > 1 else ""
    if row.get("coverage") is None:
        return value("success", 2) + seeds
    return f"{value('coverage', 3)} / {value('success', 2)}{seeds}"


def number(x: float) -> str:
    """Three significant figures at most, without exponents for the jerks push-T has."""
    return f"{x:.0f}" if abs(x) >= 100 else f"{x:.1f}" if abs(x) >= 1 else f"{x:.2g}"


def keeps(points: dict[int, dict[str, Any]], key: str, up_to: int) -> str:
    """Whether ``key`` stays within `KEEP_TOLERANCE` of its d = 0 value for d in 1..up_to."""
    base = points.get(0)
    later = [points[d] for d in sorted(points) if 0 < d <= up_to]
    if base is None or not later:
        return "not measured"
    values = ", ".join(f"d={d}: {points[d][key]:.2f}" for d in sorted(points) if d <= up_to)
    if base[key] == 0:
        return f"is 0 already at d = 0, nothing to keep ({values})"
    worst = min(p[key] for p in later)
    verdict = "keeps" if worst >= base[key] - KEEP_TOLERANCE else "does not keep"
    return f"{verdict} it ({values})"


def _rows_of(rows: list[dict[str, Any]], label: str, join: str) -> dict[int, dict[str, Any]]:
    return {r["delay"]: r for r in rows if r["sampler"] == label and r["join"] == join}


def _per_delay_table(rows: list[dict[str, Any]], text: Any) -> list[str]:
    """A table of every (sampler, join) that ran against every d any ran at: ``text(row, d)``
    gives a cell, a dash stands where that d was not run."""
    delays = sorted({r["delay"] for r in rows})
    lines = [
        "| sampler | join | " + " | ".join(f"d={d}" for d in delays) + " |",
        "|---|---|" + "---|" * len(delays),
    ]
    for label, *_ in SAMPLERS:
        for join in ALL_JOINS:
            points = _rows_of(rows, label, join)
            if points:
                cells = [text(points[d], d) if d in points else "—" for d in delays]
                lines.append(f"| {label} | {join} | " + " | ".join(cells) + " |")
    return lines


def _header(data: dict[str, Any]) -> list[str]:
    task, hz, executed = data["title"], data["control_hz"], data["executed"]
    supply = data.get("supply", executed)
    score = data.get("score_name", "coverage")
    seeds = f"{data['eval_seed']}-{data['eval_seed'] + data['episodes'] - 1}"
    measure = (
        f"*{score}* = mean over episodes of each episode's max {score}; *success* = share of "
        "successful episodes (push-T: coverage > 0.95)"
        if score
        else "*success* = share of episodes that reach the goal"
    )
    models = (
        "Models: tiny agents trained for a few steps on random actions (a pipeline check: the "
        "numbers mean nothing):"
        if data["quick"]
        else f"Models (trained with `{data['trained_with']}`, same demos, network and budget "
        "for every method, the budget as below"
        + ("; where success is low at every d, the score is the informative number):"
           if score else "):")
    )  # fmt: skip
    trained = sorted({r.get("seed", 0) for r in data["results"]})
    pooled = (
        f" Training seeds {', '.join(map(str, trained))}: a cell with ± is the mean over the "
        "seeds in brackets (model folders `<model>-s<seed>`) ± its standard error over seeds; "
        "one without is seed 0 alone."
        if len(trained) > 1 else ""
    )  # fmt: skip
    sources = "".join(
        f" Cells imported from `{source['report']}`, written by `{source['command']}`."
        for source in data.get("imported_from", [])
    )
    return [
        f"# Real-time control on {task}: success against inference delay",
        "",
        f"Written by `{data['command']}`.{sources} Machine: {data['machine']}. Evaluation: "
        f"{data['episodes']} held-out seeds ({seeds}), fresh seeded noise per chunk, the "
        f"simulated runtime at fixed d (deterministic), each chunk supplying max({supply}, "
        f"d) actions (the task executes {executed} per chunk synchronously), the last action "
        f"held when none remains, the first chunk of an episode awaited. {measure}. Delays d "
        f"are control steps at {data.get('rate_title', task)}'s {hz:g} Hz ({1e3 / hz:g} ms)."
        + pooled,
        "",
        models,
        "",
        "| model | steps | train CPU min | demos | network | batch | lr |",
        "|---|---|---|---|---|---|---|",
        *(
            f"| {name} | {b['steps']} | {b['train_cpu_min']} | {b['demos']} | {b['network']} | "
            f"{b['batch']} | {b['lr']} |"
            for name, b in _evaluated_budgets(data).items()
        ),
    ]


def _evaluated_budgets(data: dict[str, Any]) -> dict[str, Any]:
    """The budgets of the models whose samplers this report evaluates (the script loads
    every model it finds, ``<name>`` or ``<name>-s<seed>``)."""
    evaluated = {row["sampler"] for row in data["results"]}
    models = {folder for label, folder, *_ in SAMPLERS if label in evaluated}
    return {k: b for k, b in data["budgets"].items() if k.rsplit("-s", 1)[0] in models}


def _evaluated_latencies(data: dict[str, Any]) -> dict[str, Any]:
    """The measured latencies of the samplers this report evaluates: a cache or an import
    keeps those of samplers other calls asked for."""
    evaluated = {row["sampler"] for row in data["results"]}
    return {k: v for k, v in data["latency_ms"].items() if k in evaluated}


def _latency_tables(data: dict[str, Any]) -> list[str]:
    hz, latencies = data["control_hz"], _evaluated_latencies(data)
    with_bid = any("bid" in lat for lat in latencies.values())  # not in reports before bid
    if "latency_load" in data:
        before, after = data["latency_load"]
        load = (
            f"at a 1-minute load average of {before:.1f} before and {after:.1f} after (this "
            "script counts 1; more: other jobs shared the cores, upper bounds)"
        )
    else:
        load = "while other jobs shared the 2 cores: treat them as upper bounds"
    lines = [
        "",
        "## The delay each method really has here",
        "",
        "Median wall time of one chunk request at batch 1 (default `predict` path, one torch "
        f"thread, {load}; `rtc` "
        f"always runs eagerly, it needs gradients), and the delay at {hz:g} Hz, "
        f"`d = ceil(latency * {hz:g} Hz)`. On a shared machine they vary several-fold between "
        "calls of this script (the rtc and best_of_n rows most); the fixed-d cells below do "
        "not depend on them:",
        "",
        "| sampler | path | switch / ensemble ms | rtc ms | best_of_n (8) ms | "
        + ("bid (8 + 8) ms | " if with_bid else "")
        + "d (switch) | d (rtc) |",
        "|---|---|---|---|---|---|---|" + ("---|" if with_bid else ""),
    ]
    for label, lat in latencies.items():
        bid = (f"{lat['bid']:.1f} | " if "bid" in lat else "— | ") if with_bid else ""
        lines.append(
            f"| {label} | {lat['path']} | {lat['switch']:.1f} | {lat['rtc']:.1f} | "
            f"{lat['best_of_n']:.1f} | {bid}{steps_for(lat['switch'] / 1e3, hz)} | "
            f"{steps_for(lat['rtc'] / 1e3, hz)} |"
        )
    if not data.get("sizes"):
        return lines
    lines += [
        "",
        "Chunk latency (ms, batch 1) of the U-Net sizes users train, untrained weights "
        "(latency does not depend on them): the flows on the default path, DDIM eagerly "
        "(graphs of its 10-100 unrolled calls take minutes to build for the 63.5M U-Net); "
        f"in brackets the delay at {hz:g} Hz:",
        "",
        "| preset | parameters | euler-1 | midpoint-2 | midpoint-4 | ddim-10 | ddim-20 | "
        "ddim-100 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    keys = ("euler-1", "midpoint-2", "midpoint-4", "ddim-10", "ddim-20", "ddim-100")
    for preset, row in data["sizes"].items():
        cells = [f"{row[k]:.0f} ({steps_for(row[k] / 1e3, hz)})" for k in keys]
        lines.append(f"| {preset} | {row['parameters'] / 1e6:.1f}M | " + " | ".join(cells) + " |")
    return lines


def _delay_tables(data: dict[str, Any]) -> list[str]:
    rows, measured, hz = data["results"], data["measured_delay"], data["control_hz"]
    name = "coverage / success" if metric(data) == "coverage" else "success"
    lines = [
        "",
        f"## {name.capitalize()} against d",
        "",
        f"Each cell: {name}. **Bold**: the method's measured d (switch's latency). A dash: not "
        "run.",
        "",
        *_per_delay_table(
            rows,
            lambda r, d: f"**{cell(r)}**" if d == measured[r["sampler"]] else cell(r),
        ),
    ]
    bid = [r for r in rows if r["join"] == "bid"]
    if bid:
        steps = sorted({r["weak_steps"] for r in bid if r.get("weak_steps") is not None})
        weak = (
            f"each model's earliest checkpoint as the weak policy (at step "
            f"{', '.join(map(str, steps))})" if steps else "no weak policy (no checkpoints)"
        )  # fmt: skip
        if steps and any(r.get("weak_steps") is None for r in bid):
            weak += "; cells of models without checkpoints leave the negative term out"
        lines += ["", f"`bid` (Bidirectional Decoding) ran with {weak}."]
    lines += [
        "",
        "## At each method's own delay",
        "",
        "Each joining at the delay its own request costs here (`rtc`'s backward pass and "
        "`best_of_n`'s batch make a request slower than `switch`'s):",
        "",
        f"| sampler | join | own d | {name} there |",
        "|---|---|---|---|",
    ]
    for label, lat in _evaluated_latencies(data).items():
        for join in ALL_JOINS:
            points = _rows_of(rows, label, join)
            if points and join in lat:
                own = steps_for(lat[join] / 1e3, hz)
                there = cell(points[own]) if own in points else "not run"
                lines.append(f"| {label} | {join} | {own} | {there} |")
    return lines


def _keep_verdicts(data: dict[str, Any]) -> list[str]:
    rows = data["results"]
    lines = ["", f"## Does COT keep its d = 0 success up to d = {KEEP_UP_TO}?", ""]
    for label in ("COT midpoint-2", "COT euler-1"):
        switch = _rows_of(rows, label, "switch")
        for join in ("rtc", "best_of_n", "bid"):
            points = _rows_of(rows, label, join)
            if not points:
                continue  # not in this sweep
            if 0 in switch:
                points.setdefault(0, switch[0])  # at d = 0 nothing is in flight to join
            verdict = f"- {label} with `{join}`: success {keeps(points, 'success', KEEP_UP_TO)}"
            if metric(data) == "coverage":
                verdict += f"; coverage {keeps(points, 'coverage', KEEP_UP_TO)}"
            lines.append(verdict + ".")
    lines += [
        "",
        f"(*keeps* = no d in 1..{KEEP_UP_TO} more than {KEEP_TOLERANCE} below d = 0; with "
        f"{data['episodes']} episodes one episode is {1 / data['episodes']:.2f} of success.)",
    ]
    return lines


def standard_error(row: dict[str, Any], key: str) -> float:
    """A cell's standard error: over training seeds where it has two or more, else over its
    one seed's episodes."""
    if f"{key}_se" in row:
        return row[f"{key}_se"]
    episodes = np.asarray(row[f"episode_{key}"], dtype=float)
    return float(episodes.std(ddof=1) / np.sqrt(len(episodes))) if len(episodes) > 1 else 0.0


def share_kept(late: dict[str, Any], base: dict[str, Any], key: str) -> str:
    """``late``'s ``key`` as a share of ``base``'s, and whether it is `KEEP_SHARE` of it
    within two standard errors of the difference."""
    if base[key] == 0:
        return f"{key} {late[key]:.2f} (0 at the reference)"
    gap = late[key] - KEEP_SHARE * base[key]
    two_se = 2 * np.hypot(standard_error(late, key), KEEP_SHARE * standard_error(base, key))
    verdict = "kept" if gap >= -two_se else "not kept"
    return f"{key} {late[key]:.3f} ({100 * late[key] / base[key]:.0f} %, {verdict})"


def _prefix_verdicts(data: dict[str, Any]) -> list[str]:
    """Each prefix-trained model under the `prefix` joining at d = 1..`KEEP_UP_TO` against
    its plain model's synchronous cell (same sampler, `switch` at d = 0)."""
    rows, lines = data["results"], []
    for label, *_ in SAMPLERS:
        method, sampler = label.split(" ")
        points = _rows_of(rows, label, "prefix")
        base = _rows_of(rows, f"{method.split('-')[0]} {sampler}", "switch").get(0)
        late = [d for d in sorted(points) if 0 < d <= KEEP_UP_TO]
        if not late or base is None:
            continue
        keys = ("coverage", "success") if metric(data) == "coverage" else ("success",)
        reference = " / ".join(f"{base[k]:.3f}" for k in keys)
        checks = "; ".join(
            f"d={d}: " + ", ".join(share_kept(points[d], base, k) for k in keys) for d in late
        )
        lines.append(f"- {label} with `prefix` against {base['sampler']} at d = 0 "
                     f"({reference}): {checks}.")  # fmt: skip
    if not lines:
        return []
    return [
        "",
        "## Does training with the prefix keep the plain model's synchronous result?",
        "",
        *lines,
        "",
        f"(*kept* = at least {100 * KEEP_SHARE:.0f} % of the plain model's d = 0 value within two "
        "standard errors of the difference: over training seeds where a cell has two or "
        "more, else over its episodes.)",
    ]


def _jerk_table(data: dict[str, Any]) -> list[str]:
    return [
        "",
        "## Smoothness",
        "",
        "Jerk of the executed actions (third difference, action units / step^3): mean over "
        "all steps / mean of each episode's max.",
        "",
        *_per_delay_table(
            data["results"], lambda r, d: f"{number(r['jerk_mean'])} / {number(r['jerk_max'])}"
        ),
    ]


def report(data: dict[str, Any], out: Path, stem: str) -> None:
    """Write ``out/<stem>.md``, ``.json`` and ``.png`` from ``data`` (``results`` filled, one
    row per cell and training seed; the JSON keeps them so)."""
    cells = {**data, "results": over_seeds(data["results"])}
    lines = [
        *_header(data),
        *_latency_tables(cells),
        *_delay_tables(cells),
        *_keep_verdicts(cells),
        *_prefix_verdicts(cells),
        *_jerk_table(cells),
        "",
        f"![{metric(data)} against delay]({stem}.png)",
        "",
    ]
    write_atomic(out / f"{stem}.md", "\n".join(lines))
    write_atomic(out / f"{stem}.json", json.dumps(data, indent=1) + "\n")
    plot(cells, out / f"{stem}.png")


def plot(data: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, measured, key = data["results"], data["measured_delay"], metric(data)
    joins = {label: [j for j in ALL_JOINS if _rows_of(rows, label, j)] for label, *_ in SAMPLERS}
    joins = {label: js for label, js in joins.items() if js}
    # Each method's `switch`, or the one joining it was evaluated with (a run of `prefix`
    # alone); the second panel every joining of COT midpoint-2, else of the most-joined one.
    main = {label: "switch" if "switch" in js else js[0] for label, js in joins.items()}
    focus = max(joins, key=lambda label: len(joins[label]), default=None)
    focus = "COT midpoint-2" if "COT midpoint-2" in joins else focus
    only_switch = all(join == "switch" for join in main.values())
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    panels = (
        (axes[0], lambda label, join: join == main[label],
         "every method, switch" + ("" if only_switch else " (else its one joining)")),
        (axes[1], lambda label, join: label == focus, f"{focus}, each joining"),
    )  # fmt: skip
    for ax, keep, title in panels:
        for label, evaluated in joins.items():
            for join in evaluated:
                if not keep(label, join):
                    continue
                points = sorted((d, r[key]) for d, r in _rows_of(rows, label, join).items())
                d, value = zip(*points, strict=True)
                (line,) = ax.plot(d, value, marker="o", label=f"{label} {join}")
                if measured[label] in d:
                    ax.plot([measured[label]], [value[d.index(measured[label])]], marker="*",
                            markersize=16, color=line.get_color())  # fmt: skip
        ax.set_title(title)
        ax.set_xlabel(f"delay d [control steps at {data['control_hz']:g} Hz]  (star: measured d)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0].set_ylabel(f"{data['title']} " + ("mean max coverage" if key == "coverage" else key))
    fig.tight_layout()
    save_figure(fig, path)
