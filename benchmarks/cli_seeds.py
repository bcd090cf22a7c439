"""Headline cells through the command line, three training seeds each: what a user reruns.

Every run is one ``cot-gym train`` (resumed from its last checkpoint if stopped) and every
cell one ``cot-gym eval`` of the saved model at one sampler, on the 50 held-out reset seeds
from 100000; a ``reflow`` method is ``cot-gym reflow`` of the same seed's COT run. A
configuration (:data:`CONFIGS`) names the task, observations, dataset, steps and, per
method, its seeds and samplers. The report gives each cell's mean over training seeds with
its standard error (over seeds where there are two or more, else over that seed's
episodes, and says which), the training CPU minutes, and the commands.

Units run one at a time in this process (one core: start one process per core with
different ``--methods`` / ``--seeds``); each run's files are cached under
``runs/cli_seeds/<config>/<method>-s<seed>/`` and its record kept in the report's JSON, so a
stopped run continues and a fresh clone skips what the committed JSON records.

    python benchmarks/cli_seeds.py run --config pusht-pixels --methods cot --seeds 0
    python benchmarks/cli_seeds.py run --config pusht-keypoints --methods cfm
    python benchmarks/cli_seeds.py report --config pusht-pixels
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from _common import describe_machine, kept_notes, repo_relative, write_atomic, write_json

RUNS = Path("runs/cli_seeds")
RESULTS = Path("docs/results")
#: The records key of a report's JSON: one record per (method, seed) run.
RECORDS = "runs"
#: Notes written by hand below this heading survive a rewrite of the report.
NOTES = "## Notes"
FLOW_SAMPLERS = (("euler", 1), ("midpoint", 2), ("midpoint", 4))
#: ``--along``: the methods whose checkpoints are evaluated, and at which samplers.
ALONG, ALONG_SAMPLERS = ("cot", "cfm", "ot"), (("euler", 1), ("midpoint", 2))
#: Methods that are another method's training with options added: ``cotp``, COT trained to
#: continue a known prefix of up to 9 rows (``n_obs_steps - 1`` + delays up to 8), what
#: ``benchmarks/realtime.py`` evaluates as "COT-prefix" (its ``cotp-s0`` model), under the
#: uniform loss weighting its committed seeds were trained with; ``cotpb``, the same under
#: the balanced weighting (the library's default), "COT-prefix-balanced" there.
PREFIX_9 = ("--prefix-rows", "9", "--prefix-weighting")
VARIANTS = {"cotp": ("cot", (*PREFIX_9, "uniform")), "cotpb": ("cot", (*PREFIX_9, "balanced"))}
#: ``--straightness``: the flows measured, and the file each run keeps it in.
FLOWS, STRAIGHTNESS = ("cot", "cfm", "ot", "reflow"), "straightness.json"


@dataclass(frozen=True)
class Config:
    """One headline row's runs: ``cot-gym train`` options shared by every method, the
    methods' seeds and samplers (``(solver, nfe)``; DDIM steps for ``dp``) and the reflow
    stage's ``cot-gym reflow`` options; ``title`` heads the report. ``{runs}`` in an
    option is the runs folder. A method of `VARIANTS` is another's ``cot-gym train`` with
    options added."""

    task: str
    obs: str
    steps: int
    train_args: tuple[str, ...]
    seeds: dict[str, int]
    samplers: dict[str, tuple[tuple[str, int], ...]]
    reflow_args: tuple[str, ...] = ()
    title: str = ""
    eval_episodes: int = 50
    #: ``--straightness``: held-out expert demos (on the evaluation seeds) and windows drawn.
    straightness_episodes: int = 50
    straightness_windows: int = 256


CONFIGS: dict[str, Config] = {
    "pusht-pixels": Config(
        task="pusht", obs="pixels_agent_pos", steps=50_000,
        # The pool of 1000 demos (seeds 0-999) that benchmarks/pusht_pixels.py collects; the
        # CLI collects it under this id where it is missing.
        train_args=("--dataset", "cot_gym/pusht-pixels_agent_pos-pool1000-v0",
                    "--datasets-dir", "runs/pusht_pixels/datasets", "--episodes", "1000",
                    "--checkpoint-every", "10000"),
        seeds={"cot": 3, "cfm": 3, "reflow": 3, "dp": 1, "ot": 1, "cotp": 1, "cotpb": 3},
        samplers={"cot": FLOW_SAMPLERS, "cfm": FLOW_SAMPLERS, "ot": FLOW_SAMPLERS,
                  "reflow": (("euler", 1), ("midpoint", 2)), "dp": (("ddim", 20), ("ddim", 100)),
                  "cotp": (("midpoint", 2),), "cotpb": (("midpoint", 2),)},
        reflow_args=("--steps", "10000", "--teacher-solver", "midpoint", "--teacher-nfe", "2"),
        title="push-T from pixels (CPU image recipe, 1000 demos)",
    ),
    # The README's keypoint row: the task's own recipe (cot_gym.tasks.PUSHT_RECIPE: the
    # "small" U-Net, batch 64, 2 of 16 actions executed), 1000 demos the CLI collects.
    "pusht-keypoints": Config(
        task="pusht", obs="keypoints", steps=30_000,
        train_args=("--datasets-dir", "{runs}/datasets", "--episodes", "1000",
                    "--checkpoint-every", "10000"),
        seeds={"cot": 3, "cfm": 3}, samplers={"cot": FLOW_SAMPLERS, "cfm": FLOW_SAMPLERS},
        title="push-T keypoints (\"small\" U-Net, 1000 demos)",
    ),
    # Seconds, for the tests: tiny networks on two collected demos.
    "quick": Config(
        task="pusht", obs="keypoints", steps=4,
        train_args=("--episodes", "2", "--datasets-dir", "{runs}/datasets", "--preset", "tiny",
                    "--batch-size", "16", "--checkpoint-every", "2"),
        seeds={"cot": 2, "cfm": 1, "reflow": 1, "cotp": 1},
        samplers={"cot": (("euler", 1),), "cfm": (("euler", 1),), "reflow": (("euler", 1),),
                  "cotp": (("euler", 1),)},
        reflow_args=("--steps", "2", "--teacher-nfe", "2"), title="quick", eval_episodes=2,
        straightness_episodes=2, straightness_windows=8,
    ),
}  # fmt: skip


def label(solver: str, nfe: int) -> str:
    return f"{solver}-{nfe}"


def train_command(config: Config, method: str, seed: int, out: Path) -> list[str]:
    if method == "reflow":
        teacher = out.with_name(f"cot-s{seed}") / "model.zip"
        return ["cot-gym", "reflow", "--model", str(teacher), *config.reflow_args,
                "--eval-episodes", "0", "--no-progress", "--out", str(out)]  # fmt: skip
    options = [a.format(runs=out.parent.parent) for a in config.train_args]
    method, added = VARIANTS.get(method, (method, ()))
    return ["cot-gym", "train", "--task", config.task, "--obs", config.obs, "--method", method,
            "--steps", str(config.steps), "--seed", str(seed), *options, *added,
            "--eval-episodes", "0", "--no-progress", "--out", str(out)]  # fmt: skip


def eval_command(
    config: Config, method: str, model: Path, sampler: tuple[str, int | str]
) -> list[str]:
    solver, nfe = sampler
    pick = ["--nfe", str(nfe)] if method == "dp" else ["--solver", solver, "--nfe", str(nfe)]
    return ["cot-gym", "eval", "--model", str(model), "--task", config.task, "--obs", config.obs,
            *pick, "--episodes", str(config.eval_episodes), "--eval-envs", "1",
            "--json", str(model.parent / f"eval-{label(solver, nfe)}.json")]  # fmt: skip


def shown(command: list[str], folder: Path) -> str:
    """``command`` as the report prints it, its paths repo-relative."""
    return shlex.join(c.replace(str(folder), repo_relative(folder)) for c in command)


def run(cmd: list[str]) -> None:
    """``cmd`` (a ``cot-gym`` command) on one thread, from this Python's environment."""
    print("$", shlex.join(cmd), flush=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    installed = Path(sys.executable).with_name("cot-gym")
    program = [str(installed)] if installed.exists() else [cmd[0]]
    subprocess.run(program + cmd[1:], check=True, env=env)


def train(config: Config, method: str, seed: int, out: Path) -> None:
    if (out / "model.zip").exists():
        return
    checkpoints = sorted((out / "checkpoints").glob("model_*_steps.zip"),
                         key=lambda p: int(p.stem.split("_")[1]))  # fmt: skip
    if method != "reflow" and checkpoints:
        run(["cot-gym", "train", "--resume", str(checkpoints[-1]), "--no-progress",
             "--eval-episodes", "0"])  # fmt: skip
    else:
        run(train_command(config, method, seed, out))


def record_of(config: Config, method: str, seed: int, out: Path) -> dict[str, Any]:
    """What the report keeps of a run: its stage's record and every cell's per-episode data."""
    stage = json.loads((out / ("reflow.json" if method == "reflow" else "train.json")).read_text())
    cpu = stage.get("cpu_s" if method == "reflow" else "train_cpu_s")
    evals = {}
    for solver, nfe in config.samplers[method]:
        path = out / f"eval-{label(solver, nfe)}.json"
        if path.exists():
            result = json.loads(path.read_text())
            evals[label(solver, nfe)] = {
                "coverage": [e["score"] for e in result["episodes"]],
                "success": [float(e["success"]) for e in result["episodes"]],
                "first_seed": result["episodes"][0]["seed"],
            }
    return {
        "method": method, "seed": seed, "steps": stage.get("steps", config.steps),
        "along": diagnostics(out),
        "straightness": _read_json(out / STRAIGHTNESS),
        "cpu_s": cpu, "cpu_source": stage.get("train_cpu_s_source", "process CPU time"),
        "wall_s": stage.get("wall_s", stage.get("train_wall_s")), "evals": evals,
        "train": shown(train_command(config, method, seed, out), out.parent.parent),
        "eval": shown(
            eval_command(config, method, out / "model.zip", ("SOLVER", "NFE")), out.parent.parent
        ),
        "machine": describe_machine(),
    }  # fmt: skip


def _read_json(path: Path) -> dict[str, Any] | None:
    return json.loads(path.read_text()) if path.exists() else None


def measure_straightness(config: Config, out: Path) -> None:
    """The run's final model: its Euler NFE 1 and midpoint NFE 2 chunks against dopri5's
    from the same noise, on held-out windows (``pusht_recipe.py straightness``'s measure),
    into ``straightness.json``; skipped where measured at the model's step."""
    import pusht_recipe
    import torch

    import agents

    torch.set_num_threads(1)
    agent = agents.load(out / "model.zip", device="cpu")
    done = _read_json(out / STRAIGHTNESS)
    if done is not None and done["step"] == agent.num_timesteps:
        return
    layout = (agent.horizon, agent.n_obs_steps, agent.n_action_steps)
    windows = pusht_recipe.held_out_windows(
        config.obs, config.straightness_episodes, config.straightness_windows,
        out.parent / "datasets", layout,
    )  # fmt: skip
    record = pusht_recipe.straightness_record(agent, windows, config.straightness_episodes, 0)
    write_atomic(out / STRAIGHTNESS, json.dumps(record, indent=2) + "\n")


def diagnostics(out: Path) -> dict[str, dict[str, float]]:
    """The run's checkpoint and raw-weight cells, where evaluated (`evaluate_along`):
    ``{"<step>" or "raw": {"<sampler>": [coverage, success]}}``."""
    found: dict[str, dict[str, list[float]]] = {}
    for path in sorted(out.glob("ckpt-*.json")) + sorted(out.glob("raw-*.json")):
        parts = path.stem.split("-")
        where, key = ("raw", "-".join(parts[1:])) if parts[0] == "raw" else (
            parts[1], "-".join(parts[2:])
        )  # fmt: skip
        result = json.loads(path.read_text())
        found.setdefault(where, {})[key] = [result["mean_score"], result["success_rate"]]
    return found


def evaluate_along(config: Config, out: Path, samplers: tuple[tuple[str, int], ...]) -> None:
    """Each checkpoint and the final model's raw (non-EMA) weights at ``samplers``: how the
    cells move along the schedule, and what the EMA adds."""
    checkpoints = sorted((out / "checkpoints").glob("model_*_steps.zip"),
                         key=lambda p: int(p.stem.split("_")[1]))  # fmt: skip
    for sampler in samplers:
        for ckpt in checkpoints:
            path = out / f"ckpt-{ckpt.stem.split('_')[1]}-{label(*sampler)}.json"
            if not path.exists():
                run([*eval_command(config, "cot", ckpt, sampler)[:-1], str(path)])
        raw = out / f"raw-{label(*sampler)}.json"
        if not raw.exists():
            run([*eval_command(config, "cot", out / "model.zip", sampler)[:-1], str(raw),
                 "--weights", "raw"])  # fmt: skip


def cell(records: list[dict[str, Any]], key: str, metric: str) -> dict[str, Any] | None:
    """Mean over training seeds of ``metric`` at sampler ``key``, and its standard error."""
    per_seed = [np.asarray(r["evals"][key][metric]) for r in records if key in r["evals"]]
    if not per_seed:
        return None
    means = np.array([v.mean() for v in per_seed])
    if len(means) >= 2:
        se, over = float(means.std(ddof=1) / np.sqrt(len(means))), "seeds"
    else:
        se, over = float(per_seed[0].std(ddof=1) / np.sqrt(len(per_seed[0]))), "episodes"
    return {"mean": float(means.mean()), "se": se, "se_over": over, "seeds": len(means),
            "per_seed": means.tolist()}  # fmt: skip


def report(name: str, runs: Path, results: Path) -> dict[str, Any]:
    config = CONFIGS[name]
    json_path = results / f"cli_seeds_{name}.json"
    kept = json.loads(json_path.read_text())[RECORDS] if json_path.exists() else {}
    records = dict(kept)
    for folder in sorted((runs / name).glob("*-s*")):
        method, seed = folder.name.rsplit("-s", 1)
        stage = "reflow.json" if method == "reflow" else "train.json"
        if method in config.seeds and (folder / "model.zip").exists() and (folder / stage).exists():
            records[folder.name] = record_of(config, method, int(seed), folder)
    cells = {
        m: {label(*s): {metric: cell([r for r in records.values() if r["method"] == m],
                                     label(*s), metric) for metric in ("coverage", "success")}
            for s in config.samplers[m]}
        for m in config.seeds
    }  # fmt: skip
    summary = {"config": name, "cells": cells, "verdicts": verdicts(cells)}
    write_json(json_path, {"summary": summary, RECORDS: records})
    md_path = results / f"cli_seeds_{name}.md"
    write_atomic(md_path, markdown(config, name, cells, records, summary, md_path))
    return summary


#: The verdicts' comparisons, (method, sampler) against (method, sampler): one Euler step
#: against CFM's, and few flow calls against Diffusion Policy's many.
COMPARISONS = (
    (("cot", "euler-1"), ("cfm", "euler-1")),
    (("reflow", "euler-1"), ("cfm", "euler-1")),
    (("cot", "euler-1"), ("dp", "ddim-100")),
    (("cot", "midpoint-2"), ("dp", "ddim-100")),
    (("cot", "midpoint-2"), ("dp", "ddim-20")),
)


def verdicts(cells: dict[str, Any]) -> dict[str, Any]:
    """Each of `COMPARISONS` whose two coverage cells exist: the difference of their means,
    two standard errors of it (each cell's own, over seeds or, for one seed, episodes),
    ``ahead`` (difference above two SE) and ``level`` (within two SE either way)."""
    out = {}
    for (method, key), (other, other_key) in COMPARISONS:
        ours = cells.get(method, {}).get(key, {}).get("coverage")
        base = cells.get(other, {}).get(other_key, {}).get("coverage")
        if ours and base:
            diff, two_se = ours["mean"] - base["mean"], 2 * float(np.hypot(ours["se"], base["se"]))
            out[f"{method} {key} vs {other} {other_key}"] = {
                "diff": diff, "two_se": two_se, "ahead": diff > two_se,
                "level": abs(diff) <= two_se, "seeds": [ours["seeds"], base["seeds"]],
            }  # fmt: skip
    return out


def markdown(
    config: Config, name: str, cells: dict, records: dict, summary: dict, path: Path
) -> str:
    """The report at ``path``: the cells, the verdicts, the runs and their commands."""
    me = repo_relative(Path(__file__))
    lines = [
        f"# {config.title}: command-line runs, seeds a cell",
        "",
        f"Written by `python {me} report --config {name}` from the runs of "
        f"`python {me} run --config {name}` (each a `cot-gym train` and one `cot-gym eval` per "
        f"sampler, {config.eval_episodes} held-out reset seeds from 100000). Cells: mean over "
        "training seeds, +- its standard error: over the seeds where two or more are done, "
        "else over the one seed's episodes (marked *ep*). CPU minutes: the training process's "
        "CPU time (reflow: the reflow stage's, on top of its teacher's).",
        "",
        "| method | seeds done | sampler | coverage | success | train CPU min per seed |",
        "|---|---|---|---|---|---|",
    ]
    for method, by_sampler in cells.items():
        runs = [r for r in records.values() if r["method"] == method]
        cpu = [r["cpu_s"] / 60 for r in runs if r["cpu_s"] is not None]
        cpu_text = ", ".join(f"{c:.0f}" for c in cpu) or "-"
        for key, metrics in by_sampler.items():
            cov, suc = metrics["coverage"], metrics["success"]
            lines.append(f"| {method} | {len(runs)} of {config.seeds[method]} | {key} | "
                         f"{_fmt(cov)} | {_fmt(suc, percent=True)} | {cpu_text} |")  # fmt: skip
    how = ("Coverage, the first cell's mean less the second's; 2 SE from each cell's standard "
           "error (a one-seed cell's over its episodes).")  # fmt: skip
    lines += ["", "## Verdicts", "", how, ""]
    for what, v in summary["verdicts"].items():
        state = "level within 2 SE" if v["level"] else "below by more than 2 SE"
        state = "ahead by more than 2 SE" if v["ahead"] else state
        lines.append(f"- {what}: {v['diff']:+.3f} (2 SE {v['two_se']:.3f}; seeds "
                     f"{v['seeds'][0]} and {v['seeds'][1]}): {state}.")  # fmt: skip
    along = {k: r["along"] for k, r in sorted(records.items()) if r.get("along")}
    if along:
        lines += ["", "## Along the schedule, and without the EMA", "",
                  "Each checkpoint of a run (EMA weights) and its final model's raw weights "
                  "(`cot-gym eval --weights raw`), coverage / success, the same 50 seeds "
                  f"(`python {me} run --config {name} --along`).", ""]  # fmt: skip
        for key, cells_of in along.items():
            wheres = sorted((w for w in cells_of if w != "raw"), key=int)
            steps = records[key]["steps"]
            samplers = sorted({s for w in cells_of.values() for s in w})
            lines += [f"{key}:", "",
                      "| sampler | " + " | ".join(f"step {w}" for w in wheres)
                      + f" | step {steps} (final) | raw weights, final |",
                      "|---|" + "---|" * (len(wheres) + 2)]  # fmt: skip
            for sampler in samplers:
                final = records[key]["evals"].get(sampler)
                final_text = (
                    f"{np.mean(final['coverage']):.3f} / {100 * np.mean(final['success']):.0f} %"
                    if final
                    else "-"
                )
                row = [_pair(cells_of.get(w, {}).get(sampler)) for w in wheres]
                row += [final_text, _pair(cells_of.get("raw", {}).get(sampler))]
                lines.append(f"| {sampler} | " + " | ".join(row) + " |")
            lines.append("")
    lines += straightness_lines(records, me, name)
    lines += [
        "",
        "## Runs",
        "",
        "| run | steps | CPU min | CPU from | machine |",
        "|---|---|---|---|---|",
    ]
    for key, r in sorted(records.items()):
        cpu = f"{r['cpu_s'] / 60:.1f}" if r["cpu_s"] is not None else "-"
        lines.append(f"| {key} | {r['steps']} | {cpu} | {r['cpu_source']} | {r['machine']} |")
    lines += ["", "Commands (SOLVER / NFE per cell; `--solver` is left out for `dp`):", ""]
    lines += [f"- `{r['train']}`, then `{r['eval']}`" for _, r in sorted(records.items())]
    notes = kept_notes(path, NOTES)
    return "\n".join([*lines, "", NOTES]) + notes


def straightness_lines(records: dict[str, Any], me: str, name: str) -> list[str]:
    """Each measured run's few-step chunks against dopri5's, beside its coverage."""
    measured = {k: r for k, r in sorted(records.items()) if r.get("straightness")}
    if not measured:
        return []
    first = next(iter(measured.values()))["straightness"]
    lines = ["", "## Straightness", "",
             f"`python {me} run --config {name} --straightness`: on {first['windows']} "
             f"observation windows of {first['episodes']} expert demos on the evaluation seeds "
             "(100000 on; no run trains on them), each run's final EMA model integrates one "
             "noise draw per window with Euler NFE 1 (midpoint NFE 2) and with dopri5 "
             "(rtol = atol = 1e-5); *distance*: the mean over windows of the root-mean-square "
             "difference per chunk entry, in normalised actions. 0 is a straight flow, where "
             "one Euler step is exact.", "",
             "| run | step | euler-1 distance | midpoint-2 distance | dopri5 NFE per batch | "
             "euler-1 coverage |", "|---|---|---|---|---|---|"]  # fmt: skip
    for key, r in measured.items():
        m, cov = r["straightness"], r["evals"].get("euler-1", {}).get("coverage")
        cov_text = f"{np.mean(cov):.3f}" if cov else "-"
        lines.append(f"| {key} | {m['step']} | {m['euler-1']['distance']:.3f} | "
                     f"{m['midpoint-2']['distance']:.3f} | {m['euler-1']['reference_nfe']:.0f} | "
                     f"{cov_text} |")  # fmt: skip
    return lines


def _pair(pair: list[float] | None) -> str:
    return "-" if pair is None else f"{pair[0]:.3f} / {100 * pair[1]:.0f} %"


def _fmt(c: dict[str, Any] | None, percent: bool = False) -> str:
    if c is None:
        return "-"
    scale, digits = (100, 0) if percent else (1, 3)
    mark = " *ep*" if c["se_over"] == "episodes" else ""
    return f"{c['mean'] * scale:.{digits}f} +- {c['se'] * scale:.{digits}f}{mark}"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("command", choices=["run", "report"])
    parser.add_argument("--config", choices=list(CONFIGS), required=True)
    parser.add_argument("--methods", nargs="+", default=None, help="default: the config's")
    parser.add_argument("--seeds", nargs="+", type=int, default=None, help="default: each's")
    parser.add_argument(
        "--along", action="store_true",
        help="also evaluate each run's checkpoints and raw final weights (flows: Euler 1, "
        "midpoint 2)",
    )  # fmt: skip
    parser.add_argument(
        "--straightness", action="store_true",
        help="also measure each flow run's final model: Euler 1 and midpoint 2 chunks against "
        "dopri5's from the same noise, on held-out windows",
    )  # fmt: skip
    parser.add_argument("--runs", type=Path, default=RUNS)
    parser.add_argument("--results", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    config = CONFIGS[args.config]
    methods = args.methods or list(config.seeds)
    unknown = set(methods) - set(config.seeds)
    if unknown:
        parser.error(f"--methods of {args.config} are {list(config.seeds)}; got {sorted(unknown)}")
    if args.command == "run":
        json_path = args.results / f"cli_seeds_{args.config}.json"
        for method in methods:
            for seed in args.seeds if args.seeds is not None else range(config.seeds[method]):
                kept = json.loads(json_path.read_text())[RECORDS] if json_path.exists() else {}
                out = args.runs / args.config / f"{method}-s{seed}"
                wanted = {label(*s) for s in config.samplers[method]}
                if not (out / "model.zip").exists() and wanted <= set(
                    kept.get(out.name, {}).get("evals", {})
                ):
                    print(f"kept {out.name}: recorded in {json_path}", flush=True)
                    continue
                train(config, method, seed, out)
                for sampler in config.samplers[method]:
                    if not (out / f"eval-{label(*sampler)}.json").exists():
                        run(eval_command(config, method, out / "model.zip", sampler))
                if args.along and method in ALONG:
                    evaluate_along(config, out, ALONG_SAMPLERS)
                if args.straightness and method in FLOWS:
                    measure_straightness(config, out)
                report(args.config, args.runs, args.results)
    print(json.dumps(report(args.config, args.runs, args.results)["verdicts"], indent=2))


if __name__ == "__main__":
    sys.exit(main())
