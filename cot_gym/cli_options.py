"""Pieces the ``cot-gym`` subcommands share: help formatting, argument types, option groups."""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from agents.config import SOLVERS, CotConfig
from cot_gym.train import DEFAULT_DP_NFE, EVAL_SEED


class HelpFormatter(argparse.HelpFormatter):
    """States every option's default: as the help text words it, else appended."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        required_positional = not action.option_strings and action.nargs is None
        # A subcommand's line in the command list is an argparse pseudo-action, not an input.
        subcommand = isinstance(action, argparse._SubParsersAction._ChoicesPseudoAction)
        if "default:" in text or action.default is argparse.SUPPRESS or subcommand:
            return text
        if action.required or required_positional:
            return f"{text} (required)"
        if action.nargs == 0:  # a flag
            return f"{text} (default: off)"
        if action.default is None:
            return f"{text} (default: none)"
        return f"{text} (default: %(default)s)"


def _task_help() -> str:
    from cot_gym.tasks import list_tasks

    return f"task name: {', '.join(list_tasks())}, or mw-<name> for any Meta-World V3 env"


def _task_pieces(task: str, obs_mode: str | None) -> tuple[Any, Callable[[], Any], Any]:
    """The task's spec, a factory of its env in ``obs_mode`` and its expert factory."""
    from cot_gym.tasks import get_task

    spec = get_task(task)
    spec.make_env(obs_mode).close()  # fail now, with the task's message, on a bad obs mode
    return spec, spec.env_factory(obs_mode), spec.make_expert


def _integer_at_least(value: str, low: int) -> int:
    # argparse names a failed type by its function's __name__ unless the function raises
    # ArgumentTypeError itself; the message must name the expected value, not this helper.
    try:
        number = int(value)
    except ValueError:
        number = None
    if number is None or number < low:
        raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {value!r}")
    return number


def _positive(value: str) -> int:
    """An ``int >= 1`` argument (argparse reports the option's name on failure)."""
    return _integer_at_least(value, 1)


def _non_negative(value: str) -> int:
    """An ``int >= 0`` argument."""
    return _integer_at_least(value, 0)


def _json_object(value: str) -> dict[str, Any]:
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError as err:
        raise argparse.ArgumentTypeError(f"not valid JSON ({err}): {value}") from None
    if not isinstance(parsed, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {value}")
    return parsed


def _add_sampler_options(parser: argparse.ArgumentParser, saved: bool) -> None:
    default = "the saved agent's" if saved else None
    parser.add_argument(
        "--nfe",
        type=_positive,
        default=None,
        help="network evaluations per action chunk (default: "
        + (default or f"{CotConfig.nfe} for flows, {DEFAULT_DP_NFE} DDIM steps for dp")
        + ")",
    )
    parser.add_argument(
        "--solver",
        choices=SOLVERS,
        default=None,
        help="ODE solver of flow agents; midpoint uses 2 NFE per step (default: "
        + (default or CotConfig.solver)
        + "; not for dp)",
    )


def _sampler_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The ``--nfe`` / ``--solver`` given (by `_add_sampler_options`), as load overrides."""
    return {k: v for k, v in (("nfe", args.nfe), ("solver", args.solver)) if v is not None}


def _add_eval_options(parser: argparse.ArgumentParser, episodes_flag: str) -> None:
    """``episodes_flag`` (``--episodes`` of eval; ``--eval-episodes`` of train, where 0 skips)."""
    skippable = episodes_flag == "--eval-episodes"
    parser.add_argument(
        episodes_flag,
        type=_non_negative if skippable else _positive,
        default=50,
        help="evaluation episodes, seeds --eval-seed .. --eval-seed + N - 1"
        + ("; 0 skips the evaluation" if skippable else ""),
    )
    parser.add_argument(
        "--eval-seed",
        type=int,
        default=EVAL_SEED,
        help="reset seed of the first evaluation episode, away from the demo seeds 0, 1, ...",
    )
    parser.add_argument(
        "--eval-envs",
        type=_positive,
        default=2,
        help="environments stepped in parallel subprocesses during evaluation",
    )
    parser.add_argument(
        "--deterministic",
        action="store_true",
        help="reuse one fixed initial noise for every chunk (default: fresh seeded noise per "
        "chunk, as Diffusion Policy evaluates)",
    )


def _label(agent: Any) -> str:
    """A column header such as ``cot midpoint NFE 2`` or ``dp DDIM NFE 10``."""
    name = getattr(agent, "coupling_name", "dp")
    sampler = getattr(agent, "solver", "DDIM")
    return f"{name} {sampler} NFE {agent.nfe}"


def _print_eval(result: Any, label: str, json_path: Path) -> None:
    from cot_gym.evaluate import results_table

    print(results_table([result], [label]))
    if result.score_name is not None:
        print(
            f"mean max {result.score_name}: the mean over episodes of each episode's best "
            f"{result.score_name} (Diffusion Policy's score); success rate: the share of "
            "episodes that reach the task's success rule."
        )
    result.save_json(json_path)
    print(f"wrote {json_path}" + (f" and {result.video_path}" if result.video_path else ""))


def add_optimiser_options(parser: argparse.ArgumentParser, defaults: Any) -> None:
    """``--policy-kwargs``, ``--batch-size`` and ``--lr``, defaults from ``defaults``' fields."""
    parser.add_argument(
        "--policy-kwargs",
        type=_json_object,
        default=None,
        help="network keyword arguments as JSON, e.g. '{\"hidden_dim\": 512}' for MlpPolicy",
    )
    parser.add_argument(
        "--batch-size",
        type=_positive,
        default=defaults.batch_size,
        help="minibatch size (None: the task's recipe, else 256)",
    )
    parser.add_argument(
        "--lr",
        dest="learning_rate",
        metavar="LR",
        type=float,
        default=defaults.learning_rate,
        help="peak AdamW learning rate (None: the task's recipe, else the agents' 1e-4)",
    )


def fields_from_args(cls: type, args: argparse.Namespace, **given: Any) -> Any:
    """``cls(**given)`` with every other field of the dataclass ``cls`` that ``args`` holds."""
    names = {f.name for f in dataclasses.fields(cls)} - set(given)
    return cls(**{k: getattr(args, k) for k in names if hasattr(args, k)}, **given)
