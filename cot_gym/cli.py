"""The ``cot-gym`` command line: ``collect``, ``train``, ``eval``, ``bench``, ``quickstart``.

Each subcommand is one ``_add_<name>(subparsers)`` function that declares its arguments
and sets ``func`` to the function that runs it, ``(args) -> exit status``; listing it in
:data:`SUBCOMMANDS` is all it takes to add one.
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from cot_gym.train import COUPLINGS, DEFAULT_DP_NFE, DEFAULT_FLOW_NFE, DEFAULT_SOLVER, EVAL_SEED

__all__ = ["SUBCOMMANDS", "build_parser", "main"]


class HelpFormatter(argparse.HelpFormatter):
    """States every option's default: as the help text words it, else appended."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        required_positional = not action.option_strings and action.nargs is None
        if "default:" in text or action.default is argparse.SUPPRESS:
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
        formatter_class=HelpFormatter,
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


def _positive(value: str) -> int:
    """An ``int >= 1`` argument (argparse reports the option's name on failure)."""
    number = int(value)
    if number < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return number


def _non_negative(value: str) -> int:
    number = int(value)
    if number < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {value}")
    return number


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
        + (default or f"{DEFAULT_FLOW_NFE} for flows, {DEFAULT_DP_NFE} DDIM steps for dp")
        + ")",
    )
    parser.add_argument(
        "--solver",
        choices=("euler", "midpoint", "rk4", "dopri5"),
        default=None,
        help="ODE solver of flow agents; midpoint uses 2 NFE per step (default: "
        + (default or DEFAULT_SOLVER)
        + "; not for dp)",
    )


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


def _add_train(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "train",
        help="train a COT / OT / CFM flow policy or Diffusion Policy on a task's expert demos",
        description=(
            "Train an agent on a task's expert demonstrations and save it. The dataset "
            "(--dataset, default cot_gym/<task>-<obs>-v0) is collected with the task's "
            "expert first if it is missing (--episodes episodes, as `cot-gym collect`). "
            "Writes OUT/model.zip, OUT/train.json, OUT/checkpoints/ (with "
            "--checkpoint-every) and, unless --eval-episodes 0, evaluates the trained agent "
            "and writes OUT/eval.json."
        ),
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--task", default="pusht", help=_task_help())
    parser.add_argument(
        "--obs", default=None, help="observation mode (default: the task's first, e.g. state)"
    )
    parser.add_argument(
        "--coupling",
        choices=COUPLINGS,
        default="cot",
        help="cot: conditional OT (COT Policy); ot: OT-CFM; independent: plain CFM; "
        "dp: Diffusion Policy (DDPM, DDIM sampling)",
    )
    parser.add_argument("--steps", type=_positive, default=5000, help="gradient steps")
    parser.add_argument(
        "--policy",
        choices=("MlpPolicy", "UnetPolicy", "CnnUnetPolicy"),
        default=None,
        help="network (default: the task's, UnetPolicy for state and CnnUnetPolicy for pixels)",
    )
    parser.add_argument(
        "--preset",
        choices=("dp", "dp-image", "cpu", "tiny"),
        default="cpu",
        help="U-Net size preset (UnetPolicy / CnnUnetPolicy only)",
    )
    parser.add_argument(
        "--policy-kwargs",
        type=_json_object,
        default=None,
        help="network keyword arguments as JSON, e.g. '{\"hidden_dim\": 512}' for MlpPolicy",
    )
    _add_sampler_options(parser, saved=False)
    parser.add_argument("--batch-size", type=_positive, default=256, help="minibatch size")
    parser.add_argument("--lr", type=float, default=1e-4, help="AdamW peak learning rate")
    parser.add_argument(
        "--n-clusters", type=_positive, default=64, help="K-means clusters of the COT conditions"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of weights, batches and noise")
    parser.add_argument("--device", default="auto", help="torch device: auto, cpu, cuda, ...")
    parser.add_argument(
        "--num-workers",
        type=_non_negative,
        default=0,
        help="DataLoader workers building batches (and couplings) beside training",
    )
    parser.add_argument(
        "--dataset", default=None, help="Minari dataset id (default: cot_gym/<task>-<obs>-v0)"
    )
    parser.add_argument(
        "--datasets-dir",
        default=None,
        help="datasets folder (default: $MINARI_DATASETS_PATH, else ~/.minari/datasets)",
    )
    parser.add_argument(
        "--episodes",
        type=_positive,
        default=200,
        help="expert episodes to collect when the dataset is missing (seeds 0 .. N-1)",
    )
    parser.add_argument(
        "--out", default=None, help="output folder (default: runs/<task>-<obs>-<coupling>)"
    )
    parser.add_argument(
        "--checkpoint-every",
        type=_non_negative,
        default=1000,
        help="save OUT/checkpoints/model_<step>_steps.zip every N steps (0: never)",
    )
    _add_eval_options(parser, "--eval-episodes")
    parser.add_argument("--gif", default=None, help="write a GIF of 3 evaluation rollouts here")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.set_defaults(func=_train)


def _train(args: argparse.Namespace) -> int:
    from cot_gym.tasks import get_task
    from cot_gym.train import TrainSettings, ensure_dataset, evaluate_agent, train_agent

    try:
        spec = get_task(args.task)
        spec.make_env(args.obs).close()
        settings = TrainSettings(
            task=spec.name,
            obs_mode=args.obs,
            coupling=args.coupling,
            steps=args.steps,
            policy=args.policy,
            preset=args.preset,
            policy_kwargs=args.policy_kwargs,
            nfe=args.nfe,
            solver=args.solver,
            batch_size=args.batch_size,
            learning_rate=args.lr,
            n_clusters=args.n_clusters,
            seed=args.seed,
            device=args.device,
            num_workers=args.num_workers,
        )
    except (KeyError, ValueError) as err:  # unknown task / obs mode, bad combination
        raise SystemExit(f"cot-gym train: error: {err}") from None
    obs_mode = args.obs or spec.default_obs_mode
    out = Path(args.out or f"runs/{spec.name}-{obs_mode}-{args.coupling}")
    progress = not args.no_progress
    dataset = ensure_dataset(
        spec.name, obs_mode, args.dataset, args.episodes, args.datasets_dir, progress=progress
    )
    agent = train_agent(
        settings, dataset, out, checkpoint_every=args.checkpoint_every, progress=progress,
        verbose=int(args.verbose),
    )  # fmt: skip
    print(f"saved {out / 'model.zip'}")
    if args.eval_episodes > 0:
        result = evaluate_agent(
            agent, spec.name, args.obs, args.eval_episodes, args.eval_envs, args.eval_seed,
            gif=args.gif, deterministic=args.deterministic,
        )  # fmt: skip
        _print_eval(result, _label(agent), out / "eval.json")
    return 0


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


def _add_eval(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "eval",
        help="evaluate a saved agent on seeded episodes: success, score, TV, latency",
        description=(
            "Load an agent saved by `cot-gym train` (or agent.save) and run it for "
            "--episodes seeded episodes (seeds --eval-seed ..), seeded initial noise, "
            "in --eval-envs parallel environments. Prints a table (success rate, mean max "
            "reward, mean max coverage for push-T, episode length, trajectory variance, "
            "predict latency) and writes it as JSON."
        ),
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--model", required=True, help="path of the saved agent (.zip)")
    parser.add_argument("--task", default="pusht", help=_task_help())
    parser.add_argument(
        "--obs", default=None, help="observation mode (default: the task's first, e.g. state)"
    )
    _add_eval_options(parser, "--episodes")
    _add_sampler_options(parser, saved=True)
    parser.add_argument("--device", default="cpu", help="torch device to load the agent on")
    parser.add_argument("--gif", default=None, help="write a GIF of 3 rollouts to this path")
    parser.add_argument(
        "--json", default=None, help="results JSON path (default: <model>.eval.json beside it)"
    )
    parser.set_defaults(func=_eval)


def _eval(args: argparse.Namespace) -> int:
    from cot_gym.tasks import get_task
    from cot_gym.train import evaluate_agent, load_agent

    overrides = {k: v for k, v in (("nfe", args.nfe), ("solver", args.solver)) if v is not None}
    try:
        spec = get_task(args.task)
        spec.make_env(args.obs).close()
        agent = load_agent(args.model, device=args.device, **overrides)
    except (KeyError, ValueError, FileNotFoundError) as err:
        raise SystemExit(f"cot-gym eval: error: {err}") from None
    result = evaluate_agent(
        agent, spec.name, args.obs, args.episodes, args.eval_envs, args.eval_seed, gif=args.gif,
        deterministic=args.deterministic,
    )  # fmt: skip
    model = Path(args.model)
    _print_eval(result, _label(agent), Path(args.json or model.with_suffix(".eval.json")))
    return 0


def benchmarks_dir() -> Path:
    """The repository's ``benchmarks/`` folder (present in a source checkout)."""
    return Path(__file__).resolve().parent.parent / "benchmarks"


def _benchmark_names() -> list[str]:
    return sorted(p.stem for p in benchmarks_dir().glob("*.py") if not p.stem.startswith("_"))


def _add_bench(subparsers: argparse._SubParsersAction) -> None:
    names = _benchmark_names()
    parser = subparsers.add_parser(
        "bench",
        help="run a benchmark script of benchmarks/ (writes its table under docs/results/)",
        description=(
            "Run benchmarks/NAME.py from the repository root with the remaining arguments "
            "passed through (e.g. `cot-gym bench toy --quick`; `cot-gym bench toy --help` "
            "shows the script's own options). Available: "
            + (", ".join(names) or f"none found (no {benchmarks_dir()})")
            + "."
        ),
        formatter_class=HelpFormatter,
    )
    parser.add_argument("name", help="benchmark name: " + (" | ".join(names) or "none found"))
    parser.add_argument(
        "script_args",
        nargs=argparse.REMAINDER,
        help="arguments for the script (default: none, the script's defaults)",
    )
    parser.set_defaults(func=_bench)


def _bench(args: argparse.Namespace) -> int:
    names = _benchmark_names()
    if args.name not in names:
        raise SystemExit(
            f"cot-gym bench: error: unknown benchmark {args.name!r}; available: "
            f"{', '.join(names) or f'none (no {benchmarks_dir()}, which needs a source checkout)'}"
        )
    script = benchmarks_dir() / f"{args.name}.py"
    # A child process, so the script runs exactly as `python benchmarks/NAME.py` documents.
    return subprocess.call([sys.executable, str(script), *args.script_args], cwd=script.parents[1])


def _add_quickstart(subparsers: argparse._SubParsersAction) -> None:
    from cot_gym.quickstart import QuickstartConfig

    d = QuickstartConfig()
    parser = subparsers.add_parser(
        "quickstart",
        help="the README's main job: push-T demos, COT vs CFM trained and evaluated on CPU",
        description=(
            "Collect push-T (state) expert demos, train COT and plain CFM (coupling "
            "'independent') with the same network, data, seed and steps (in parallel, one "
            "core each), evaluate both on the same held-out seeds at the same NFE, print the "
            "table and save both agents, a GIF of COT rollouts and OUT/quickstart.json. All "
            "seeds are fixed. The defaults take about 10-15 minutes on 2 CPU cores."
        ),
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--out", default=str(d.out), help="output folder")
    parser.add_argument(
        "--episodes", type=_positive, default=d.episodes, help="expert demos to collect"
    )
    parser.add_argument(
        "--steps", type=_positive, default=d.steps, help="training steps of each method"
    )
    parser.add_argument(
        "--policy",
        choices=("MlpPolicy", "UnetPolicy"),
        default=d.policy,
        help="network of both methods",
    )
    parser.add_argument(
        "--preset",
        choices=("dp", "cpu", "tiny"),
        default=d.preset,
        help="U-Net size preset (with --policy UnetPolicy)",
    )
    parser.add_argument(
        "--policy-kwargs",
        type=_json_object,
        default=None,
        help="network keyword arguments as JSON (default: the network's own)",
    )
    parser.add_argument("--batch-size", type=_positive, default=d.batch_size, help="minibatch")
    parser.add_argument("--lr", type=float, default=d.learning_rate, help="peak learning rate")
    parser.add_argument(
        "--eval-episodes", type=_positive, default=d.eval_episodes, help="evaluation episodes"
    )
    parser.add_argument("--nfe", type=_positive, default=d.nfe, help="NFE of both methods")
    parser.add_argument(
        "--solver",
        choices=("euler", "midpoint", "rk4"),
        default=d.solver,
        help="ODE solver of both methods (midpoint: 2 NFE per step)",
    )
    parser.add_argument("--seed", type=int, default=d.seed, help="training seed of both")
    parser.add_argument(
        "--jobs", type=_positive, default=d.jobs, help="methods trained at the same time"
    )
    parser.add_argument("--device", default=d.device, help="torch device")
    parser.add_argument(
        "--no-nfe1", action="store_true", help="skip the extra columns of both at Euler NFE 1"
    )
    parser.add_argument("--no-gif", action="store_true", help="skip the rollout GIF")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.set_defaults(func=_quickstart)


def _quickstart(args: argparse.Namespace) -> int:
    from cot_gym.quickstart import QuickstartConfig, run_quickstart

    run_quickstart(
        QuickstartConfig(
            out=Path(args.out),
            episodes=args.episodes,
            steps=args.steps,
            policy=args.policy,
            preset=args.preset,
            policy_kwargs=args.policy_kwargs,
            batch_size=args.batch_size,
            learning_rate=args.lr,
            eval_episodes=args.eval_episodes,
            nfe=args.nfe,
            solver=args.solver,
            seed=args.seed,
            jobs=args.jobs,
            device=args.device,
            nfe1_columns=not args.no_nfe1,
            gif=not args.no_gif,
            progress=not args.no_progress,
        )
    )
    return 0


#: The subcommands, each ``(subparsers) -> None``; the CLI adds them in this order.
SUBCOMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [
    _add_collect,
    _add_train,
    _add_eval,
    _add_bench,
    _add_quickstart,
]


def build_parser() -> argparse.ArgumentParser:
    """The ``cot-gym`` argument parser with every subcommand in :data:`SUBCOMMANDS`."""
    parser = argparse.ArgumentParser(
        prog="cot-gym",
        description="Fast flow-matching robot policies with conditional optimal transport: "
        "demo collection, training, evaluation and benchmarks.",
        formatter_class=HelpFormatter,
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
