"""`clusters.py`'s report: the markdown (per task, every run's coupling statistics and its
success and score per sampler against CFM and OT-CFM) and the plot of score and success vs K."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from _common import kept_notes, save_figure, write_atomic
from _runs import label_of

from cot_gym.train import EVAL_SEED

NOTES_MARKER = "<!-- notes: kept by `report` -->"


def _k_label(row: dict[str, Any]) -> str:
    if row["method"] != "cot":
        return ""
    asked = "\\|D\\|" if row["n_clusters_is_windows"] else str(row["n_clusters"])
    realised = row["n_clusters_realised"]
    return asked if str(realised) == asked else f"{asked} ({realised})"


def _gamma_label(row: dict[str, Any]) -> str:
    if row["method"] != "cot":
        return ""
    if row["gamma"] == "adaptive":
        g = row["gamma_used"]
        return f"adaptive ({g['mean']:.3g})" if g else "adaptive"
    return f"{row['gamma']:g} ({row['gamma_factor']:g}x)"


def _verdict(cell: dict[str, Any], ref: str) -> str:
    v = cell.get(f"vs_{ref}")
    if v is None:
        return ""
    return {"matches": "=", "above": "+", "below": "-"}[v["score"]["verdict"]]


def write_markdown(
    results: dict[str, Any], path: Path, samplers: Sequence[tuple[str, int]]
) -> None:
    """The report: budgets, machine and times, then per task the table (success, score and
    verdicts per sampler of ``samplers``) and the plot."""
    notes = kept_notes(path, NOTES_MARKER)
    c = results["config"]
    lines = [
        "# COT success vs the number of condition clusters K, and fixed vs adaptive gamma",
        "",
        f"Written by `python benchmarks/clusters.py report` on {c['date']} from the runs "
        f"cached under `{c['out']}`. Machine: {'; '.join(c['machines'])}; each run one "
        "process with one torch thread, batches built in-process, one run at a time. "
        "Within a task every run trains on the same demos with the same network, batch, "
        "learning rate, steps and training seed (the task's `agent_settings` via "
        "`cot_gym.train.make_agent`); CFM = coupling `independent`, OT-CFM = `ot`, COT = "
        "`cot` with `n_clusters` K and the adaptive gamma unless a fixed one is given. "
        "K = |D|: `n_clusters` = the number of training windows, so the discretiser makes "
        "each window's own features its centroid (no K-means); the realised number of "
        "distinct conditions is in brackets where it differs. Evaluation: held-out reset "
        f"seeds from {EVAL_SEED}, fresh seeded noise per chunk, EMA weights, at Euler NFE 1 "
        "and midpoint NFE 2.",
        "",
        "Columns: *pair cost* = mean `||x0 - x1||^2` of the pairs the coupling builds on "
        f"{c['batches']} training batches, relative to independent pairing on the same "
        "batches (no network involved, as `pusht_recipe.py couplings`); *= OT* = share of "
        "targets given the noise OT gives them; *own c* = share of targets paired with the "
        "noise that drew their own condition (1 = a random permutation, i.e. CFM's pairing); "
        "*vs CFM / OT* = the score compared with CFM's / OT-CFM's at the same sampler over "
        "the episodes: `=` within two standard errors of the difference, `+` above, `-` "
        "below (`·`: the run itself).",
        "",
        "![score vs K](clusters.png)",
        "",
    ]
    for task, t in results["tasks"].items():
        a = t["agent"]
        network = a["policy"] + (f" {a['policy_kwargs']}" if a["policy_kwargs"] else "")
        lines += [
            f"## {task} ({t['obs_mode']} observations)",
            "",
            f"{t['demos']} demos (expert seeds 0-{t['demos_collected'] - 1}, successful ones "
            f"kept; {t['n_windows']} training windows = |D|), {t['steps']} steps of batch "
            f"{a['batch_size']}, `{network}`, lr {a['learning_rate']:g}, chunks of "
            f"{a['horizon']} actions from {a['n_obs_steps']} observations "
            f"({a['n_action_steps']} executed), training seed {t['seed']}; "
            f"{', '.join(map(str, t['eval_episodes']))} evaluation episodes per sampler. "
            f"Time: training {t['train_cpu_min']:.1f} CPU min ({t['train_wall_min']:.1f} wall "
            f"min), evaluation {t['eval_cpu_min']:.1f} CPU min ({t['eval_wall_min']:.1f} wall "
            f"min); trained {t['trained'][0]} to {t['trained'][1]}.",
            "",
        ]
        if t["notes"]:
            lines += ["**Caveat:** " + "; ".join(t["notes"]) + ".", ""]
        lines += [
            f"| run | K | gamma | pair cost | = OT | own c | train CPU min | "
            f"Euler 1 success | Euler 1 {t['score_name']} | vs CFM / OT | "
            f"midpoint 2 success | midpoint 2 {t['score_name']} | vs CFM / OT |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for name, row in t["runs"].items():
            own = row["own_condition_share"]
            cells = [
                name,
                _k_label(row),
                _gamma_label(row),
                f"{row['pair_cost_ratio']:.3f}",
                f"{row['ot_agreement']:.2f}",
                "" if own is None else f"{own:.2f}",
                "-" if row["train_cpu_s"] is None else f"{row['train_cpu_s'] / 60:.1f}",
            ]
            for s in samplers:
                cell = row["samplers"].get(label_of(*s))
                if cell is None:
                    cells += ["-", "-", ""]
                    continue
                cells += [
                    f"{cell['success']:.2f}",
                    f"{cell['score']:.3f}",
                    f"{_verdict(cell, 'cfm') or '·'} / {_verdict(cell, 'ot') or '·'}",
                ]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["## Notes", "", NOTES_MARKER]
    write_atomic(path, "\n".join(lines) + notes)


def plot(results: dict[str, Any], path: Path, samplers: Sequence[tuple[str, int]]) -> None:
    """Score and success vs K (log x) per task: one line per sampler, CFM and OT-CFM as
    horizontal lines in the sampler's colour, the fixed gammas as markers at K = 64."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = results["tasks"]
    fig, axes = plt.subplots(2, len(tasks), figsize=(6.5 * len(tasks), 8), squeeze=False)
    for col, (task, t) in enumerate(tasks.items()):
        rows = t["runs"]
        sweep = [r for r in rows.values() if r["method"] == "cot" and r["gamma"] == "adaptive"]
        fixed = [r for r in rows.values() if r["method"] == "cot" and r["gamma"] != "adaptive"]
        for ax, key, name in zip(
            axes[:, col], ("score", "success"), (t["score_name"], "success rate"), strict=True
        ):
            for i, s in enumerate(samplers):
                label, color = label_of(*s), f"C{i}"
                points = sorted(
                    (r["n_clusters_realised"], r["samplers"][label][key])
                    for r in sweep
                    if label in r["samplers"]
                )
                if points:
                    ax.plot(*zip(*points, strict=True), "o-", color=color, label=f"COT {label}")
                for ref, style in (("cfm", "--"), ("ot", ":")):
                    cell = rows.get(ref, {}).get("samplers", {}).get(label)
                    if cell is not None:
                        ax.axhline(
                            cell[key],
                            ls=style,
                            color=color,
                            label=f"{'CFM' if ref == 'cfm' else 'OT-CFM'} {label}",
                        )
                for r in fixed:
                    if label in r["samplers"]:
                        ax.plot(
                            [r["n_clusters_realised"]],
                            [r["samplers"][label][key]],
                            "^",
                            mfc="none",
                            color=color,
                        )
                        ax.annotate(
                            f"γ {r['gamma_factor']:g}x",
                            (r["n_clusters_realised"], r["samplers"][label][key]),
                            fontsize=6,
                            color=color,
                            xytext=(4, 2),
                            textcoords="offset points",
                        )
            ax.set_xscale("log")
            ax.set_xlabel("K (distinct conditions; the last point is |D|)")
            ax.set_ylabel(name)
            ax.grid(alpha=0.3)
        axes[1, col].set_ylim(-0.03, 1.03)
        partial = any(n.startswith(("quick", "missing")) for n in t["notes"])
        note = " (quick / partial)" if partial else ""
        axes[0, col].set_title(f"{task}: {t['demos']} demos, {t['steps']} steps{note}")
        axes[0, col].legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)
