"""`success_vs_nfe.py`'s report as it is read: the markdown (headline verdicts in words,
then per task its tables) and the success and score vs NFE plot of each task, from the
summaries `success_vs_nfe.summarise` computes."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from _common import save_figure, write_atomic
from _runs import METHODS, label_of, samplers_of

from cot_gym.train import EVAL_SEED

#: Table columns: a heading and, per kind of method, the sampler shown there.
COLUMNS = (
    ("NFE 1 Euler", {"flow": "euler-1"}),
    ("NFE 2 Euler", {"flow": "euler-2"}),
    ("NFE 2 midpoint / DDIM", {"flow": "midpoint-2", "dp": "ddim-2"}),
    ("NFE 4 midpoint / DDIM", {"flow": "midpoint-4", "dp": "ddim-4"}),
    ("NFE 10 midpoint / DDIM", {"flow": "midpoint-10", "dp": "ddim-10"}),
    ("DDIM 20", {"dp": "ddim-20"}),
    ("DDIM 100", {"dp": "ddim-100"}),
)
#: Tasks whose headline comparisons the report states in words.
VERDICT_TASKS = ("pusht", "pointmaze-medium")
#: The key under which the report's JSON keeps the run records it was built from.
RECORDS_KEY = "runs"
#: The report's files: ``<STEM>.md``, ``.json`` and ``<STEM>_<task>.png``.
STEM = "success_vs_nfe"
#: The two methods each headline comparison of `task_verdicts` needs.
VERDICT_METHODS = {
    "cot_nfe2_vs_dp_ddim20": ("cot", "dp"),
    "cot_nfe2_vs_cfm_nfe4": ("cot", "cfm"),
    "ot_vs_cot": ("ot", "cot"),
}


def _fmt(c: dict[str, Any] | None, digits: int) -> str:
    if c is None:
        return "-"
    text = f"{c['mean']:.{digits}f}"
    return text + (f" ± {c['std']:.{digits}f}" if c["n"] > 1 else "")


def _comparison(name: str, rows: dict[str, Any], score_name: str) -> str:
    parts = []
    for metric, r in rows.items():
        what = "success" if metric == "success" else score_name
        parts.append(
            f"{what} {r['a']:.3f} vs {r['b']:.3f} (difference {r['diff']:+.3f}, "
            f"2 SE {r['two_se']:.3f}: {r['verdict']})"
        )
    verdicts = {r["verdict"] for r in rows.values()}
    answer = "no" if "below" in verdicts else "yes, above" if "above" in verdicts else "yes"
    return f"- {name}: **{answer}** — " + "; ".join(parts) + "."


def verdict_lines(task: str, t: dict[str, Any] | None) -> list[str]:
    """The plain-words answers for one of :data:`VERDICT_TASKS`."""
    if t is None:
        return [f"### {task}", "", "Not run.", ""]
    v, score = t["verdicts"], t["score_name"]
    lines = [f"### {task}", ""]
    if t["notes"]:
        lines += ["Caveat: " + "; ".join(t["notes"]) + ".", ""]
    carried = t.get("carried_methods", {})

    def why_not(pair: tuple[str, str]) -> str:
        if set(pair) <= set(t["methods"]) and set(pair) & set(carried):
            names = " and ".join(METHODS[m] for m in pair if m in carried)
            return f"{names} carried over from an earlier report without its episodes"
        return "a run is missing"

    for key, name in (
        ("cot_nfe2_vs_dp_ddim20", "COT at NFE 2 (midpoint) matches DP at DDIM 20"),
        ("cot_nfe2_vs_cfm_nfe4", "COT at NFE 2 (midpoint) matches CFM at NFE 4 (midpoint)"),
    ):
        lines.append(
            _comparison(name, v[key], score)
            if v[key]
            else f"- {name}: not computed ({why_not(VERDICT_METHODS[key])})."
        )
    if not v["ot_vs_cot"]:
        lines.append(f"- OT-CFM below COT: not computed ({why_not(VERDICT_METHODS['ot_vs_cot'])}).")
    else:
        for metric in ("success", "score"):
            below = [lab for lab, r in v["ot_vs_cot"].items() if r[metric]["verdict"] == "below"]
            above = [lab for lab, r in v["ot_vs_cot"].items() if r[metric]["verdict"] == "above"]
            what = "success" if metric == "success" else score
            lines.append(
                f"- OT-CFM below COT on {what}: **{'yes' if below else 'no'}** — below at "
                f"{len(below)} of {len(v['ot_vs_cot'])} samplers ({', '.join(below) or 'none'}),"
                f" above at {len(above)} ({', '.join(above) or 'none'}), level elsewhere."
            )
    return [*lines, ""]


def by_date(carried: dict[str, str]) -> dict[str, list[str]]:
    """``{method: report date}`` -> ``{report date: [method, ...]}``, in order."""
    out: dict[str, list[str]] = {}
    for method, date in carried.items():
        out.setdefault(date, []).append(method)
    return out


def write_markdown(results: dict[str, Any], path: Path, planned: Sequence[str]) -> None:
    """The report: machine and budgets, the verdicts, and per task the tables and plot;
    ``planned`` tasks missing from ``results`` are named as not run."""
    c = results["config"]
    lines = [
        "# Success vs NFE: CFM, OT-CFM, COT and Diffusion Policy",
        "",
        f"Written by `python benchmarks/success_vs_nfe.py report` on {c['date']} from the runs "
        f"cached under `{c['out']}` and the run records kept in this report's JSON twin (key "
        f"`{RECORDS_KEY}`; trained {c['trained'][0]} to {c['trained'][1]}). "
        f"Machine: {'; '.join(c['machines'])}. Each run: one "
        "process, one torch thread, batches built in-process. Every method of a task trains "
        "on the same demos with the same network, batch, learning rate and steps (the task's "
        "`agent_settings`, via `cot_gym.train.make_agent`); CFM = coupling `independent`, "
        "OT-CFM = `ot`, COT = `cot`, DP = `DiffusionAgent`. Evaluation: held-out reset seeds "
        f"from {EVAL_SEED}, fresh seeded noise per chunk, EMA weights; flows at Euler NFE 1 "
        "and 2 and midpoint NFE 2, 4, 10, DP at DDIM 2, 4, 10, 20, 100. Cells: mean over "
        "training seeds (± their standard deviation when there are several). Score: push-T "
        "mean max coverage, otherwise mean max reward. Trajectory variance: of the executed "
        "actions normalised to [-1, 1]; episode length in env steps.",
        "",
    ]
    not_run = [task for task in planned if task not in results["tasks"]]
    gaps = [f"not run: {', '.join(not_run)}"] if not_run else []
    gaps += [
        f"{task}: {', '.join(t['notes'])}" for task, t in results["tasks"].items() if t["notes"]
    ]
    if gaps:
        lines += ["**Not the full benchmark:** " + "; ".join(gaps) + ".", ""]
    lines += [
        "## Headline comparisons",
        "",
        "Computed from the numbers below, episodes of all training seeds pooled: *matches* = "
        "the means differ by at most two standard errors of the difference, *above* / "
        "*below* = by more. COT matches a reference (*yes*) unless it is below it on success "
        "or on the score; OT-CFM is below COT at a sampler where it is *below* on that metric.",
        "",
    ]
    for task in VERDICT_TASKS:
        lines += verdict_lines(task, results["tasks"].get(task))
    for task, t in results["tasks"].items():
        a = t["agent"]
        network = a["policy"] + (f" {a['policy_kwargs']}" if a["policy_kwargs"] else "")
        all_seeds = sorted({s for seeds in t["seeds"].values() for s in seeds})
        lines += [
            f"## {task} ({t['obs_mode']} observations)",
            "",
            f"{t['demos']} demos (expert seeds 0-{t['demos_collected'] - 1}, successful ones "
            f"kept), {t['steps']} steps"
            + (
                f" (of a {a['lr_schedule_steps']:,}-step learning-rate schedule)"
                if a.get("lr_schedule_steps")
                else ""
            )
            + f" of batch {a['batch_size']}, `{network}`, lr "
            f"{a['learning_rate']:g}, chunks of {a['horizon']} actions from "
            f"{a['n_obs_steps']} observations ({a['n_action_steps']} executed); training "
            f"seeds {all_seeds}; "
            f"{', '.join(map(str, t['eval_episodes']))} evaluation episodes per sampler."
            + (
                " Trained as a learning curve's runs and taken over with `import-recipe`"
                " (the same settings; evaluated here): "
                + ", ".join(f"{run} from `{src}`" for run, src in t["imported"].items())
                + "."
                if t["imported"]
                else ""
            )
            + (
                f" **Carried over from the report of {t['carried_from']}**: its run records"
                " were not kept, so these are that report's numbers, not recomputed."
                if "carried_from" in t
                else ""
            )
            + "".join(
                f" **{', '.join(METHODS[m] for m in ms)} carried over from the report of "
                f"{date}**: those run records were not kept, so their rows are that report's "
                "numbers (same demos, steps and settings), not recomputed."
                for date, ms in by_date(t.get("carried_methods", {})).items()
            ),
            "",
            f"![{task}]({STEM}_{task}.png)",
            "",
        ]
        for title, key, digits in (
            ("Success rate", "success", 2),
            (t["score_name"].capitalize(), "score", 3),
            ("Trajectory variance", "trajectory_variance", 1),
            ("Mean episode length [env steps]", "mean_length", 0),
        ):
            extra = " train CPU min |" if key == "success" else ""
            lines += [
                f"{title}:",
                "",
                "| method |" + extra + "".join(f" {h} |" for h, _ in COLUMNS),
                "|---|" + ("---|" if extra else "") + "---|" * len(COLUMNS),
            ]
            for m, row in t["methods"].items():
                kind = "dp" if m == "dp" else "flow"
                cells = [
                    _fmt(row["samplers"][by[kind]][key], digits) if kind in by else ""
                    for _, by in COLUMNS
                ]
                first = f" {_fmt(row['train_cpu_min'], 1)} |" if extra else ""
                lines.append(f"| {METHODS[m]} |{first}" + "".join(f" {x} |" for x in cells))
            lines.append("")
    write_atomic(path, "\n".join(lines))


def plot_task(task: str, t: dict[str, Any], path: Path) -> None:
    """Success and score vs NFE (log x) for one task, one line per method; PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for i, (m, row) in enumerate(t["methods"].items()):
        color = f"C{i}"
        # The line follows each method's main schedule; flows' Euler NFE 2 is a lone marker.
        line = [label_of(*s) for s in samplers_of(m) if s != ("euler", 2)]
        for ax, key in zip(axes, ("success", "score"), strict=True):
            points = [(row["samplers"][lab][key], int(lab.rsplit("-", 1)[1])) for lab in line]
            points = [(c["mean"], nfe) for c, nfe in points if c is not None]
            if points:
                ax.plot(
                    [n for _, n in points],
                    [v for v, _ in points],
                    "o:" if m == "dp" else "o-",
                    color=color,
                    label=METHODS[m],
                )
            euler2 = row["samplers"].get("euler-2", {}).get(key)
            if euler2 is not None:
                ax.plot(
                    [2],
                    [euler2["mean"]],
                    "s",
                    mfc="none",
                    color=color,
                    label=f"{METHODS[m]} Euler 2",
                )
    for ax, name in zip(axes, ("success rate", t["score_name"]), strict=True):
        ax.set_xscale("log")
        ax.set_xticks([1, 2, 4, 10, 20, 100], ["1", "2", "4", "10", "20", "100"])
        ax.set_xlabel("network evaluations per chunk (NFE)")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0].set_ylim(-0.03, 1.03)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"{task}: {t['demos']} demos, {t['steps']} steps{plot_caveat(t['notes'])}")
    fig.tight_layout()
    save_figure(fig, path)


def plot_caveat(notes: list[str]) -> str:
    """A plot title's short form of `task_notes`: what kind of caveat the report states."""
    if any(n.startswith("quick mode") for n in notes):
        return " (quick mode)"
    if any(n.startswith("partial") for n in notes):
        return " (partial: see the report)"
    return " (caveats: see the report)" if notes else ""
