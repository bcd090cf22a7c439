"""``cot-gym reflow``: straighten a trained flow agent on its own (noise, chunk) pairs.

    cot-gym train --task pusht --obs keypoints --steps 5000 --out runs/kp-cot
    cot-gym reflow --model runs/kp-cot/model.zip --steps 2000 --out runs/kp-cot-reflow
    cot-gym eval --model runs/kp-cot-reflow/model.zip --task pusht --obs keypoints

The student (`agents.flow.reflow`) is saved sampling with ``--solver`` / ``--nfe`` (Euler 1
by default: what the stage is for) and evaluated like a trained agent.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cot_gym.cli_options import (
    HelpFormatter,
    _add_eval_options,
    _label,
    _positive,
    _print_eval,
)


def add_reflow_command(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "reflow",
        help="retrain a flow agent on its own ODE's (noise, chunk) pairs: straighter, "
        "better at Euler NFE 1",
        description=(
            "Rectified Flow's reflow of an agent saved by `cot-gym train` (--method cot, ot "
            "or cfm): a student starting from the teacher's EMA weights trains --steps "
            "steps on the teacher run's dataset, each row's target being the teacher's "
            "chunk (--teacher-solver / --teacher-nfe) from that row's fresh noise. Writes "
            "OUT/model.zip (sampling with --solver / --nfe), OUT/reflow.json (the teacher, "
            "settings, CPU seconds) and, unless --eval-episodes 0, OUT/eval.json."
        ),
        formatter_class=HelpFormatter,
    )
    parser.add_argument(
        "--model", required=True, help="the teacher: a cot-gym train run's model.zip or checkpoint"
    )
    parser.add_argument("--steps", type=_positive, default=2000, help="student gradient steps")
    parser.add_argument(
        "--teacher-solver",
        choices=("euler", "midpoint", "rk4", "dopri5"),
        default="midpoint",
        help="the ODE solver drawing the teacher's chunks",
    )
    parser.add_argument(
        "--teacher-nfe", type=_positive, default=4, help="its network evaluations per chunk"
    )
    parser.add_argument(
        "--lr", type=float, default=None, help="student peak learning rate (default: teacher's)"
    )
    parser.add_argument(
        "--solver",
        choices=("euler", "midpoint", "rk4"),
        default="euler",
        help="the student's saved solver",
    )
    parser.add_argument("--nfe", type=_positive, default=1, help="the student's saved NFE")
    parser.add_argument(
        "--out", type=Path, default=None, help="output folder (default: <teacher run>-reflow)"
    )
    _add_eval_options(parser, "--eval-episodes")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=_reflow)


def _reflow(args: argparse.Namespace) -> int:
    from cot_gym.train import evaluate_agent, reflow_run, run_folder

    model = Path(args.model)
    teacher_folder = run_folder(model, "reflow retrains")
    out = args.out or teacher_folder.with_name(teacher_folder.name + "-reflow")
    nfe = None if args.teacher_solver == "dopri5" else args.teacher_nfe
    student, record = reflow_run(
        model, out, args.steps, args.teacher_solver, nfe, args.lr, args.solver, args.nfe,
        progress=not args.no_progress,
    )  # fmt: skip
    print(
        f"saved {out / 'model.zip'}: {args.steps} steps on the pairs of {model} "
        f"({args.teacher_solver} {nfe or ''}), {record['cpu_s'] / 60:.1f} CPU min"
    )
    if args.eval_episodes > 0:
        result = evaluate_agent(
            student, record["task"], record["obs_mode"], args.eval_episodes, args.eval_envs,
            args.eval_seed, deterministic=args.deterministic,
        )  # fmt: skip
        _print_eval(result, _label(student), out / "eval.json")
    return 0
