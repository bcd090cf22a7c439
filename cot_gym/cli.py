"""The ``cot-gym`` command line: ``cot-gym collect ...`` (more subcommands plug in alike).

Each subcommand is one ``_add_<name>(subparsers)`` function that declares its arguments
and sets ``func`` to the function that runs it, ``(args) -> exit status``; listing it in
:data:`SUBCOMMANDS` is all it takes to add one.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["SUBCOMMANDS", "build_parser", "main"]


def _task_pieces(task: str, obs_mode: str | None) -> tuple[Any, Callable[[], Any], Any]:
    """The task's spec, a factory of its env in ``obs_mode`` and its expert factory."""
    from cot_gym.tasks import get_task

    spec = get_task(task)
    spec.make_env(obs_mode).close()  # fail now, with the task's message, on a bad obs mode
    return spec, spec.env_factory(obs_mode), spec.make_expert


def _add_collect(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "collect",
        help="roll a task's scripted expert out and save the episodes as a Minari dataset",
        description=(
            "Run the task's scripted expert for --episodes seeded episodes (seeds "
            "--seed .. --seed + episodes - 1) and write them as a Minari dataset. Only "
            "successful episodes are kept unless --keep-failed; the dataset appears under "
            "its final name only once complete."
        ),
    )
    parser.add_argument("--task", required=True, help="task name, e.g. pusht (see cot_gym.tasks)")
    parser.add_argument("--episodes", type=int, required=True, help="episodes to run")
    parser.add_argument(
        "--obs",
        default=None,
        help="observation mode, e.g. state | keypoints | pixels | pixels_agent_pos for pusht "
        "(default: the task's first mode)",
    )
    parser.add_argument(
        "--out",
        default=None,
        help="datasets folder (default: $MINARI_DATASETS_PATH, else ~/.minari/datasets)",
    )
    parser.add_argument(
        "--dataset-id", default=None, help="Minari id (default: cot_gym/<task>-<obs>-v0)"
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the first episode (default: 0)"
    )
    parser.add_argument("--keep-failed", action="store_true", help="keep failed episodes too")
    parser.add_argument(
        "--info-keys", nargs="*", default=[], help="info entries to store, e.g. coverage"
    )
    parser.add_argument(
        "--jpeg",
        action="store_true",
        help="JPEG-encode image observations (much smaller, lossy; default: exact arrays)",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=_collect)


def _collect(args: argparse.Namespace) -> int:
    from cot_gym.collect import collect_dataset

    if args.episodes < 1:
        raise SystemExit(f"cot-gym collect: --episodes must be >= 1, got {args.episodes}")
    try:
        spec, env_factory, expert_factory = _task_pieces(args.task, args.obs)
    except (KeyError, ValueError) as err:  # unknown task or obs mode: the message says which
        raise SystemExit(f"cot-gym collect: error: {err}") from None
    obs_mode = args.obs or spec.default_obs_mode
    dataset_id = args.dataset_id or f"cot_gym/{spec.name}-{obs_mode}-v0"
    try:
        result = collect_dataset(
            env_factory,
            expert_factory,
            args.episodes,
            dataset_id,
            seeds=range(args.seed, args.seed + args.episodes),
            keep_failed=args.keep_failed,
            is_success=spec.is_success,
            info_keys=args.info_keys,
            root=args.out,
            overwrite=args.overwrite,
            progress=not args.no_progress,
            jpeg_encoding=args.jpeg,
            description=f"{spec.description}; obs mode {obs_mode}",
        )
    except FileExistsError as err:
        raise SystemExit(
            f"cot-gym collect: error: {err} (pass --overwrite to replace it)"
        ) from None
    n_kept = len(result.kept_seeds)
    print(
        f"{dataset_id}: kept {n_kept} of {args.episodes} episodes "
        f"({len(result.success_seeds)} successful, {result.n_dropped} failed and dropped) "
        f"-> {result.path}"
    )
    return 0


#: The subcommands, each ``(subparsers) -> None``; the CLI adds them in this order.
SUBCOMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [_add_collect]


def build_parser() -> argparse.ArgumentParser:
    """The ``cot-gym`` argument parser with every subcommand in :data:`SUBCOMMANDS`."""
    parser = argparse.ArgumentParser(
        prog="cot-gym",
        description="Fast flow-matching robot policies with conditional optimal transport: "
        "demo collection, training, evaluation and benchmarks.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in SUBCOMMANDS:
        add(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``cot-gym`` console script; returns the exit status."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
