"""Meta-World's ten-demonstration protocol: the 50 V3 tasks in four difficulty groups, few
network calls (COT, CFM, OT-CFM) against Diffusion Policy.

A configuration of the success-vs-NFE machinery (`success_vs_nfe.run_one`: cached runs,
a training that continues from its last checkpoint, one evaluation record per sampler;
`_stats.compare`: the two-standard-error verdicts), with

- the tasks: every Meta-World V3 task as ``mw-<name>`` (state observations, the task's
  ``MlpPolicy`` recipe), grouped easy 28 / medium 11 / hard 6 / very hard 5 as 3D Diffusion
  Policy groups them (:data:`GROUPS`);
- the demos: 10 successful expert demos per task (``--demos 50`` on the hard and very hard
  groups, into its own runs folder and report); the expert check (run first where its
  record is missing, kept in ``metaworld_experts.json``) decides from how many expert
  episodes, and leaves a task whose expert has fewer than ``demos`` successes in
  ``4 x demos`` tries out of its group (`_metaworld_experts.py`);
- one budget per task for every method (:data:`STEPS` gradient steps of the task's recipe,
  batch and learning rate: `cot_gym.tasks.TaskSpec.agent_settings`);
- the samplers (:data:`SAMPLERS`): COT and CFM at Euler NFE 1 and midpoint NFE 2 and 4,
  Diffusion Policy at DDIM 10 and 100, OT-CFM at midpoint NFE 2;
- training seeds (:data:`SEEDS`): 3 on the medium, hard and very hard groups, 1 on easy;
- ``--obs pixels_agent_pos``: the hard and very hard groups from the suite's camera (84x84
  frames and the hand's position, `cot_gym.tasks.METAWORLD_PIXEL_CPU_RECIPE`) at one seed
  (:data:`PIXEL_SEEDS`), into its own runs folder and report, to show whether the state
  results carry over;
- ``--eval-episodes`` (default 50) held-out reset seeds from 100000 per cell.

Runs are cached under ``--out`` (default ``runs/metaworld/d<demos>``) as
``<task>/<method>-s<seed>/``; units run seed by seed, then group by group in ``--groups``
order (default hard, very-hard, medium, easy: the groups that separate methods first), so
a stopped run leaves whole tasks done and the same command continues it. The report is
rewritten after every task, and keeps the run records in its JSON twin: a deleted cache
keeps its tables, and a fresh clone skips every unit the committed JSON records (same
budget, samplers and evaluation episodes) instead of training it again.

    python benchmarks/metaworld_suite.py                # the whole protocol, resumable
    python benchmarks/metaworld_suite.py --groups hard --eval-episodes 20
    python benchmarks/metaworld_suite.py report         # expert check and tables only
    python benchmarks/metaworld_suite.py --demos 50     # the hard groups on 50 demos
    python benchmarks/metaworld_suite.py --obs pixels_agent_pos --eval-episodes 20
    python benchmarks/metaworld_suite.py ddim --tasks mw-push --eval-episodes 20
    python benchmarks/metaworld_suite.py --quick --tasks mw-push --out /tmp/q   # a minute
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import torch
from _metaworld_ddim import ddim_grid
from _metaworld_experts import TRIES_PER_DEMO, check_experts, episodes_for
from _metaworld_report import write_report
from _nfe_records import kept_record_covers, kept_runs, merged_runs
from _runs import Budget, demo_dataset
from success_vs_nfe import load_runs, run_one

#: Meta-World V3 tasks by difficulty, as 3D Diffusion Policy groups them.
GROUPS: dict[str, tuple[str, ...]] = {
    "easy": (
        "button-press", "button-press-topdown", "button-press-topdown-wall",
        "button-press-wall", "coffee-button", "dial-turn", "door-close", "door-lock",
        "door-open", "door-unlock", "drawer-close", "drawer-open", "faucet-close",
        "faucet-open", "handle-press", "handle-press-side", "handle-pull",
        "handle-pull-side", "lever-pull", "peg-unplug-side", "plate-slide",
        "plate-slide-back", "plate-slide-back-side", "plate-slide-side", "reach",
        "reach-wall", "window-close", "window-open",
    ),
    "medium": (
        "basketball", "bin-picking", "box-close", "coffee-pull", "coffee-push", "hammer",
        "peg-insert-side", "push-wall", "soccer", "sweep", "sweep-into",
    ),
    "hard": ("assembly", "hand-insert", "pick-out-of-hole", "pick-place", "push", "push-back"),
    "very-hard": ("disassemble", "pick-place-wall", "shelf-place", "stick-pull", "stick-push"),
}  # fmt: skip
#: The order a full run takes the groups in: those that separate methods first.
RUN_ORDER = ("hard", "very-hard", "medium", "easy")
#: Training seeds per group.
SEEDS = {"easy": 1, "medium": 3, "hard": 3, "very-hard": 3}
#: The (solver, NFE) cells each method is evaluated at.
SAMPLERS: dict[str, tuple[tuple[str, int], ...]] = {
    "cot": (("euler", 1), ("midpoint", 2), ("midpoint", 4)),
    "cfm": (("euler", 1), ("midpoint", 2), ("midpoint", 4)),
    "ot": (("midpoint", 2),),
    "dp": (("ddim", 10), ("ddim", 100)),
}
#: Successful demos per task; 50 is offered on the groups where data may buy success.
DEMOS = 10
DEMO_OPTIONS = {10: tuple(GROUPS), 50: ("hard", "very-hard")}
#: Observations: Meta-World's 39-D state, or its camera on the groups where it is measured.
OBS_GROUPS = {"state": tuple(GROUPS), "pixels_agent_pos": ("hard", "very-hard")}
#: Training seeds per group from the camera.
PIXEL_SEEDS = 1
#: Gradient steps per run, every method and task (batch and lr: the task's recipe).
STEPS = 5000
EVAL_EPISODES = 50
QUICK_BUDGET = {"steps": 20, "eval_episodes": 2}
EXPERTS_FILE = "metaworld_experts.json"


def task_name(name: str) -> str:
    """The registry task of Meta-World env ``name`` (``"push"`` -> ``"mw-push"``)."""
    return f"mw-{name}"


def stem(demos: int, obs_mode: str = "state") -> str:
    """The report's file stem: ``metaworld`` for the protocol's 10 demos of state."""
    name = "metaworld" if demos == DEMOS else f"metaworld_d{demos}"
    return name if obs_mode == "state" else f"{name}_pixels"


def included(
    groups: list[str], demos: int, experts: dict[str, dict[str, Any]]
) -> tuple[dict[str, list[str]], dict[str, int], dict[str, str]]:
    """Per group the tasks whose expert gives ``demos`` demos, each one's expert episodes to
    collect them from, and why each task (or group: key ``"group <name>"``) is left out.
    Tasks ``experts`` holds no record of enough tries for are not checked yet: neither in
    nor out."""
    kept: dict[str, list[str]] = {}
    episodes: dict[str, int] = {}
    left_out: dict[str, str] = {}
    tries = TRIES_PER_DEMO * demos
    for group in groups:
        kept[group] = []
        checked = 0
        for task in map(task_name, GROUPS[group]):
            record = experts.get(task)
            if record is None or record["episodes"] < tries:
                continue
            checked += 1
            n = episodes_for(record, demos)
            if n is None:
                successes = sum(s < tries for s in record["success_seeds"])
                left_out[task] = (
                    f"{task} ({group}) left out: its expert succeeded {successes} times in "
                    f"{tries} tries, fewer than the {demos} demos"
                )
            else:
                kept[group].append(task)
                episodes[task] = n
        if checked and not kept[group]:
            left_out[f"group {group}"] = (
                f"the {group} group left out: no task's expert gives {demos} demos"
            )
    return kept, episodes, left_out


def reproduce_command(args: argparse.Namespace) -> str:
    """The command that runs (or continues) the whole table at ``args``' budget."""
    flags = [
        f"--{name.replace('_', '-')} {value}"
        for name in ("demos", "obs", "steps", "seeds", "eval_episodes")
        if (value := getattr(args, name)) is not None
        and (name, value) not in (("demos", DEMOS), ("obs", "state"))
    ]
    return " ".join(["python benchmarks/metaworld_suite.py", *flags, *(["--quick"] * args.quick)])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument(
        "command",
        nargs="?",
        choices=["run", "report", "ddim"],
        default="run",
        help="run: the expert check, then train, evaluate and report (default); report: the "
        "expert check where its record is missing, then the tables from the cached runs; "
        "ddim: Diffusion Policy's cached seed-0 models of --tasks on a grid of DDIM steps, "
        "spacings and clamping, then the report",
    )
    parser.add_argument("--groups", nargs="+", choices=list(GROUPS), default=None)
    parser.add_argument("--tasks", nargs="+", default=None, help="only these (e.g. mw-push)")
    parser.add_argument("--methods", nargs="+", choices=list(SAMPLERS), default=list(SAMPLERS))
    parser.add_argument("--demos", type=int, choices=sorted(DEMO_OPTIONS), default=DEMOS)
    parser.add_argument("--obs", choices=list(OBS_GROUPS), default="state")
    parser.add_argument("--steps", type=int, default=None, help=f"default {STEPS}")
    parser.add_argument("--seeds", type=int, default=None, help="override SEEDS (all groups)")
    parser.add_argument("--eval-episodes", type=int, default=None, help=f"default {EVAL_EPISODES}")
    parser.add_argument("--quick", action="store_true", help="tiny budgets (tests)")
    parser.add_argument("--out", default=None, help="runs folder")
    parser.add_argument("--results", default=None, help="where the md, JSON and PNG go")
    args = parser.parse_args(argv)
    offered = [g for g in DEMO_OPTIONS[args.demos] if g in OBS_GROUPS[args.obs]]
    groups = [g for g in (args.groups or RUN_ORDER) if g in offered]
    if not groups:
        parser.error(f"--demos {args.demos} --obs {args.obs} runs on the groups {offered}")
    if args.command == "ddim" and args.obs != "state":
        parser.error("ddim evaluates the state runs' Diffusion Policy only; drop --obs")
    names = [task_name(n) for g in groups for n in GROUPS[g]]
    if args.tasks and not set(args.tasks) <= set(names):
        parser.error(f"--tasks must be of the groups {groups}: {names}")
    names = args.tasks or names
    pixels = "" if args.obs == "state" else "-pixels"
    default_out = f"runs/metaworld{'_quick' if args.quick else ''}/d{args.demos}{pixels}"
    out = Path(args.out or default_out).resolve()  # train.json records the dataset path
    results = Path(args.results) if args.results else (
        out / "results" if args.quick else Path("docs/results")
    )  # fmt: skip
    torch.set_num_threads(1)
    check_experts(dict.fromkeys(names, TRIES_PER_DEMO * args.demos), results / EXPERTS_FILE)
    experts = json.loads((results / EXPERTS_FILE).read_text())["tasks"]
    # --groups, --tasks and --methods choose what runs; the report always covers the whole
    # protocol, so a filtered run does not rewrite it for its subset only.
    protocol = [g for g in RUN_ORDER if g in offered]
    kept, episodes, left_out = included(protocol, args.demos, experts)
    for message in left_out.values():
        print(message, flush=True)
    steps = args.steps or (QUICK_BUDGET["steps"] if args.quick else STEPS)
    eval_episodes = args.eval_episodes or (
        QUICK_BUDGET["eval_episodes"] if args.quick else EVAL_EPISODES
    )
    seeds_of = SEEDS if args.obs == "state" else dict.fromkeys(GROUPS, PIXEL_SEEDS)
    config = {
        "demos": args.demos,
        "obs_mode": args.obs,
        "steps": steps,
        "groups": {g: list(GROUPS[g]) for g in protocol},
        "included": kept,
        "left_out": left_out,
        "expert_episodes": episodes,
        "seeds": {g: args.seeds or seeds_of[g] for g in protocol},
        "samplers": {m: [list(s) for s in ss] for m, ss in SAMPLERS.items()},
        "quick": args.quick,
    }

    json_path = results / f"{stem(args.demos, args.obs)}.json"

    def recorded() -> dict[str, Any]:
        """The run records the committed report keeps (they outlive a deleted cache)."""
        return kept_runs(json.loads(json_path.read_text())) if json_path.exists() else {}

    def report() -> None:
        runs = merged_runs(load_runs(out), recorded())
        write_report(
            runs, experts, config, out, results, stem(args.demos, args.obs),
            reproduce_command(args),
        )  # fmt: skip

    if args.command == "ddim":
        ddim_grid(args.tasks or names, out, results, eval_episodes)
    if args.command == "run":
        for seed in range(max(config["seeds"][g] for g in groups)):
            for group in groups:
                if seed >= config["seeds"][group]:
                    continue
                for task in [t for t in kept[group] if t in names]:
                    budget = Budget(demos=episodes[task], steps=steps, obs_mode=args.obs)
                    units = [
                        (task, method, seed, budget, eval_episodes, out, args.quick,
                         SAMPLERS[method])
                        for method in args.methods
                    ]  # fmt: skip
                    previous = recorded()
                    todo = [u for u in units if not kept_record_covers(previous, u)]
                    if not todo:
                        print(f"kept {task} s{seed}: recorded in {json_path}", flush=True)
                        continue
                    demo_dataset(task, args.obs, budget.demos, out / "datasets")
                    for unit in todo:
                        run_one(*unit)
                    report()
    report()


if __name__ == "__main__":
    main()
