"""The ``cot-gym`` command line: ``collect``, ``train``, ``reflow``, ``eval``, ``export``,
``serve``, ``bench``, ``quickstart``.

Each subcommand is one ``_add_<name>(subparsers)`` function that declares its arguments
and sets ``func`` to the function that runs it, ``(args) -> exit status``; listing it in
:data:`SUBCOMMANDS` is all it takes to add one.

A user error (a bad argument, path, archive or dataset: the :data:`USER_ERRORS` a
subcommand raises) prints one line, ``cot-gym <verb>: error: <message>``, and exits with
status 2, as argparse does for a bad option; ``-v`` shows its traceback too. Anything else
is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import logging
import subprocess
import sys
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from agents.config import POLICY_NAMES, PRECISIONS, PREFIX_WEIGHTINGS, UNET_PRESETS
from cot_gym.cli_options import (
    HelpFormatter,
    _add_eval_options,
    _add_sampler_options,
    _label,
    _non_negative,
    _positive,
    _print_eval,
    _sampler_overrides,
    _task_help,
    _task_pieces,
    add_optimiser_options,
    fields_from_args,
)
from cot_gym.dataset_bridge import (
    add_dataset_options,
    add_frame_options,
    dataset_options_given,
    is_other_format,
    selection_options,
)
from cot_gym.export_dataset import add_export_dataset_command
from cot_gym.quickstart import add_quickstart_command
from cot_gym.reflow_command import add_reflow_command
from cot_gym.train import METHOD_ALIASES, METHODS, TrainSettings
from cot_gym.wrappers.async_chunk import JOINS, AsyncExecution

__all__ = ["SUBCOMMANDS", "USER_ERRORS", "build_parser", "main"]

#: What a subcommand raises for bad input: reported in one line with exit status 2.
#: `cot-gym eval --backend` choices: the fast path's backends
#: (`agents.common.prediction.PREDICT_BACKENDS`, not imported: it would load torch for --help)
#: or the step-by-step path.
BACKENDS = ("auto", "torchscript", "onnxruntime", "eager")
#: `cot-gym serve --port`'s default: `cot_gym.serving.DEFAULT_PORT` (not imported, as above).
SERVE_PORT = 8765
USER_ERRORS = (ValueError, KeyError, FileNotFoundError, FileExistsError, NotADirectoryError,
               IsADirectoryError, PermissionError, ImportError)  # fmt: skip


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line, ``<prog>: error: <message>``."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _user_error(verb: str, err: BaseException) -> SystemExit:
    """Print ``cot-gym <verb>: error: <message>`` to stderr; a SystemExit of status 2 whose
    text is the message."""
    # str(KeyError) quotes its message; its first argument is the message itself.
    text = str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)
    line = f"cot-gym {verb}: error: {text}"
    print(line, file=sys.stderr)
    exit_ = SystemExit(line)
    exit_.code = 2
    return exit_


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
    parser.add_argument("--episodes", type=_positive, required=True, help="episodes to run")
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
    parser.add_argument(
        "--jobs",
        type=_positive,
        default=1,
        help="processes running episodes (the dataset is the same for any number)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=_collect)


def _collect(args: argparse.Namespace) -> int:
    from cot_gym.collect import collect_dataset

    spec, env_factory, expert_factory = _task_pieces(args.task, args.obs)
    obs_mode = args.obs or spec.default_obs_mode
    dataset_id = args.dataset_id or spec.dataset_id(obs_mode)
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
            jobs=args.jobs,
        )
    except FileExistsError as err:
        raise FileExistsError(f"{err} (pass --overwrite to replace it)") from None
    n_kept = len(result.kept_seeds)
    print(
        f"{dataset_id}: kept {n_kept} of {args.episodes} episodes "
        f"({len(result.success_seeds)} successful, {result.n_dropped} failed and dropped) "
        f"-> {result.path}"
    )
    return 0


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
    d = TrainSettings()
    parser.add_argument(
        "--method",
        choices=list(METHODS),
        default=d.method,
        help="cot: conditional OT (COT Policy); ot: OT-CFM; cfm: plain conditional flow "
        "matching (independent coupling); dp: Diffusion Policy (DDPM, DDIM sampling)",
    )
    parser.add_argument(
        "--coupling",
        dest="method",
        choices=[*METHODS, *METHOD_ALIASES],
        help="deprecated alias of --method (independent is cfm; default: --method's)",
        default=argparse.SUPPRESS,
    )
    parser.add_argument("--steps", type=_positive, default=d.steps, help="gradient steps")
    parser.add_argument(
        "--policy",
        choices=POLICY_NAMES,
        default=None,
        help="network (default: the task's, UnetPolicy for state and CnnUnetPolicy for pixels)",
    )
    parser.add_argument(
        "--preset",
        choices=list(UNET_PRESETS),
        default=d.preset,
        help="U-Net size preset (UnetPolicy / CnnUnetPolicy only; default: the task's "
        "recipe, else cpu)",
    )
    _add_sampler_options(parser, saved=False)
    add_optimiser_options(parser, d)
    parser.add_argument(
        "--n-clusters", type=_positive, default=d.n_clusters, help="K-means K of COT conditions"
    )
    parser.add_argument(
        "--prefix-rows", type=_non_negative, default=d.prefix_rows,
        help="train chunks to continue a known prefix of up to this many rows, for "
        "`eval --join prefix` (n_obs_steps - 1 + the largest delay expected; 0: off)",
    )  # fmt: skip
    parser.add_argument(
        "--prefix-weighting", choices=PREFIX_WEIGHTINGS, default=d.prefix_weighting,
        help="how the prefix loss weighs the free rows: balanced (every row weighs the same "
        "over the draws of the known rows, as without a prefix), or uniform (each free row "
        "weighs 1: the first rows are trained least)",
    )  # fmt: skip
    parser.add_argument(
        "--precision",
        choices=PRECISIONS,
        default=d.precision,
        help="the training step's forward pass: float32, or bfloat16 autocast (faster on CPUs "
        "with bf16 instructions: docs/results/pusht_pixels.md; predict stays float32)",
    )
    parser.add_argument("--seed", type=int, default=d.seed, help="seed of weights, batches, noise")
    parser.add_argument("--device", default=d.device, help="torch device: auto, cpu, cuda, ...")
    parser.add_argument(
        "--num-workers",
        type=_non_negative,
        default=d.num_workers,
        help="DataLoader workers building batches (and couplings) beside training",
    )
    parser.add_argument(
        "--dataset",
        default=None,
        help="Minari dataset id, or the path of a LeRobot folder, robomimic HDF5 file or "
        "Diffusion Policy zarr (default: cot_gym/<task>-<obs>-v0)",
    )
    add_dataset_options(parser)
    add_frame_options(parser)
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
    parser.add_argument(
        "--resume",
        default=None,
        metavar="CHECKPOINT",
        help="continue the run that saved CHECKPOINT (OUT/checkpoints/model_<step>_steps.zip) "
        "to its planned end, with the settings and dataset recorded in OUT/train.json (give "
        "no training options); the result equals an uninterrupted run",
    )
    parser.set_defaults(func=_train)


def _train(args: argparse.Namespace) -> int:
    from cot_gym.tasks import get_task
    from cot_gym.train import ensure_dataset, evaluate_agent, make_agent, train_agent

    if args.resume is not None:
        return _resume(args)
    spec = get_task(args.task)
    spec.make_env(args.obs).close()
    settings = fields_from_args(TrainSettings, args, task=spec.name, obs_mode=args.obs)
    make_agent(settings)  # a bad setting (e.g. --lr -1) fails now, before any collection
    main_rank = _join_process_group()
    obs_mode = args.obs or spec.default_obs_mode
    out = Path(args.out or f"runs/{spec.name}-{obs_mode}-{settings.method}")
    progress = not args.no_progress and main_rank
    if is_other_format(args.dataset):  # users' own demos: checked against the env, not collected
        dataset = _own_dataset(args, spec, obs_mode)
    elif dataset_options_given(args) or args.frame_store is not False:
        raise ValueError("--obs-keys, --action-key, --filter, --dataset-episodes, --split, "
                         "--val-ratio and --frame-store apply to a LeRobot, robomimic or zarr "
                         f"--dataset path; {args.dataset!r} is none")  # fmt: skip
    else:
        if main_rank:  # one rank collects a missing dataset; the others wait and read it
            ensure_dataset(spec.name, obs_mode, args.dataset, args.episodes,
                           args.datasets_dir, progress=progress)  # fmt: skip
        _wait_for_every_rank()
        dataset = ensure_dataset(
            spec.name, obs_mode, args.dataset, args.episodes, args.datasets_dir, progress=False
        )
    agent = train_agent(
        settings, dataset, out, checkpoint_every=args.checkpoint_every, progress=progress,
        verbose=int(args.verbose) if main_rank else 0,
    )  # fmt: skip
    if not main_rank:
        return 0
    print(f"saved {out / 'model.zip'}")
    if args.eval_episodes > 0:
        result = evaluate_agent(
            agent, spec.name, args.obs, args.eval_episodes, args.eval_envs, args.eval_seed,
            gif=args.gif, deterministic=args.deterministic,
        )  # fmt: skip
        _print_eval(result, _label(agent), out / "eval.json")
    return 0


def _own_dataset(args: argparse.Namespace, spec: Any, obs_mode: str) -> Any:
    """``--dataset``'s LeRobot / robomimic / zarr demos, keys mapped onto the task's env."""
    from cot_gym.dataset_bridge import open_for_task

    env = spec.make_env(obs_mode)
    try:
        return open_for_task(
            args.dataset, spec.name, obs_mode, env.observation_space, env.action_space,
            args.obs_keys, args.action_key, args.filter_key, env.metadata.get("render_fps"),
            selection_options(args), args.image_size,
        )  # fmt: skip
    finally:
        env.close()


def _join_process_group() -> bool:
    """Join ``torchrun``'s process group if launched by it; True on the main rank."""
    from agents.common.distributed import init_from_environment, is_main_process

    init_from_environment()
    return is_main_process()


def _wait_for_every_rank() -> None:
    from agents.common.distributed import barrier

    barrier()


#: `cot-gym train` options that do not define the run, so `--resume` accepts them.
_RESUME_OPTIONS = {"resume", "no_progress", "eval_episodes", "eval_envs", "eval_seed", "gif",
                   "deterministic", "verbose", "command", "func"}  # fmt: skip


def _resume(args: argparse.Namespace) -> int:
    from cot_gym.train import evaluate_agent, resume_training

    defaults = build_parser().parse_args(["train"])
    given = sorted(
        f"--{name.replace('_', '-')}"
        for name, value in vars(args).items()
        if name not in _RESUME_OPTIONS and value != getattr(defaults, name, value)
    )
    if given:
        raise ValueError(
            f"--resume continues the recorded run with its own settings; drop {given} (only "
            "--no-progress and the evaluation options apply)"
        )
    main_rank = _join_process_group()
    agent, settings, out = resume_training(args.resume, progress=not args.no_progress and main_rank)
    if not main_rank:
        return 0
    print(f"saved {out / 'model.zip'} (step {agent.num_timesteps} of {settings.steps})")
    if args.eval_episodes > 0:
        result = evaluate_agent(
            agent, settings.task, settings.obs_mode, args.eval_episodes, args.eval_envs,
            args.eval_seed, gif=args.gif, deterministic=args.deterministic,
        )  # fmt: skip
        _print_eval(result, _label(agent), out / "eval.json")
    return 0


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
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        default="auto",
        help="how predict runs the sampler: auto (ONNX Runtime on the CPU where it matches the "
        "eager sampler, else TorchScript), the traced TorchScript graph (bit-equal to eager), "
        "ONNX Runtime (CPU; equal within 1e-5) or step by step",
    )
    parser.add_argument(
        "--weights",
        choices=("ema", "raw"),
        default="ema",
        help="which saved weights predict: the exponential moving average (what every "
        "evaluation uses) or the last optimiser step's (a diagnostic: what the EMA adds)",
    )
    parser.add_argument("--gif", default=None, help="write a GIF of 3 rollouts to this path")
    parser.add_argument(
        "--delay",
        type=_delay_arg,
        default=None,
        help="evaluate asynchronously: the env keeps stepping while a chunk is computed, which "
        "arrives DELAY control steps later (an int), or each call's measured wall time at the "
        "task's control rate ('measured'); 0 reproduces the synchronous run (default: none)",
    )
    parser.add_argument(
        "--join",
        choices=JOINS,
        default="switch",
        help="with --delay: how a new chunk joins the executing one: switch, ensemble "
        "(temporal ensembling), rtc (Real-Time Chunking's guided inpainting), best_of_n (8 "
        "drawn, the closest to the executing one kept), bid (Bidirectional Decoding: of the 8, "
        "the half closest to the executing one, then the one nearest the others and farthest "
        "from --weak-model's), prefix (a model trained with --prefix-rows continues the "
        "executing rows)",
    )
    parser.add_argument(
        "--weak-model",
        default=None,
        help="with --join bid: Bidirectional Decoding's weak policy, whose chunks a good one "
        "should not resemble: an early checkpoint of the same run (e.g. <run>/checkpoints/"
        "model_10000_steps.zip), sampled as --model is (default: none, that term left out)",
    )
    _add_async_options(parser)
    parser.add_argument(
        "--json", default=None, help="results JSON path (default: <model>.eval.json beside it)"
    )
    parser.set_defaults(func=_eval)


#: ``--delay``'s execution options: (flag, type, help); each sets the `AsyncExecution` field
#: of its name, whose default it shows.
_ASYNC_OPTIONS = (
    ("--threshold", int, "request the next chunk when this many actions remain (default: the "
     "expected delay, so that it arrives as the last action runs out)"),
    ("--n-action-steps", int, "actions a chunk supplies from its arrival (default: the "
     "agent's); give at least the delay, or the robot holds still part of every chunk"),
    ("--max-guidance", float, "with --join rtc: the cap on the guidance weight (Real-Time "
     "Chunking's beta)"),
    ("--delay-quantile", float, "with --delay measured: the quantile of recent delays that "
     "sets the expected one (1: their maximum, as LeRobot's RTC; 0.5: the median)"),
    ("--delay-window", int, "with --delay measured: how many recent delays the estimate "
     "looks back over"),
)  # fmt: skip


def _async_field(flag: str) -> str:
    return flag.removeprefix("--").replace("-", "_")


def _add_async_options(parser: argparse.ArgumentParser) -> None:
    """How chunks are requested and joined with ``--delay`` (`AsyncExecution`'s fields)."""
    group = parser.add_argument_group("asynchronous execution (with --delay)")
    defaults = AsyncExecution()
    for flag, kind, text in _ASYNC_OPTIONS:
        default = getattr(defaults, _async_field(flag))
        group.add_argument(flag, type=kind, default=default, help=text)


def _delay_arg(text: str) -> int | str:
    """``--delay``: ``"measured"`` or a whole number of control steps (checked by evaluate)."""
    if text == "measured":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--delay must be an int >= 0 (control steps) or 'measured', got {text!r}"
        ) from None


def _eval(args: argparse.Namespace) -> int:
    from cot_gym.tasks import get_task
    from cot_gym.train import evaluate_agent, load_agent

    overrides = _sampler_overrides(args)
    spec = get_task(args.task)
    spec.make_env(args.obs).close()
    agent = load_agent(args.model, device=args.device, **overrides)
    if args.weights == "raw":
        if agent.ema is None:
            raise ValueError(f"{args.model!r} was trained without EMA: its weights are raw")
        agent.ema = None  # predict then runs the trained network itself
    agent.fast_predict = args.backend != "eager"
    if agent.fast_predict:
        agent.predict_backend = args.backend
    fields = {_async_field(flag): getattr(args, _async_field(flag)) for flag, *_ in _ASYNC_OPTIONS}
    execution = AsyncExecution(join=args.join, **fields)
    if args.delay is None and execution != AsyncExecution():
        raise ValueError(
            "--join, --threshold, --n-action-steps, --max-guidance and --delay-* apply to "
            "asynchronous runs: give --delay too"
        )
    asynchronous = {} if args.delay is None else {"delay": args.delay, "execution": execution}
    if args.weak_model is not None:
        if args.join != "bid":
            raise ValueError(f"--weak-model is for --join bid (got --join {args.join})")
        weak = load_agent(args.weak_model, device=args.device, **overrides)
        weak.fast_predict, weak.predict_backend = agent.fast_predict, agent.predict_backend
        asynchronous["weak_policy"] = weak
    result = evaluate_agent(
        agent, spec.name, args.obs, args.episodes, args.eval_envs, args.eval_seed, gif=args.gif,
        deterministic=args.deterministic, **asynchronous,
    )  # fmt: skip
    model = Path(args.model)
    label = _label(agent) + (" (raw weights)" if args.weights == "raw" else "")
    _print_eval(result, label, Path(args.json or model.with_suffix(".eval.json")))
    return 0


def _add_export(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "export",
        help="write a saved agent's policy as a standalone .onnx or TorchScript file",
        description=(
            "Load an agent and write its policy at its (or the given) solver and NFE as a file "
            "that runs without cot-gym: --out ending in .onnx gives an ONNX model for "
            "onnxruntime (inputs obs.<key> and noise, output chunks), .pt (or .pth, "
            ".torchscript) a TorchScript file for torch.jit.load; any other suffix is refused. "
            "Normalisation is inside both."
        ),
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--model", required=True, help="path of the saved agent (.zip)")
    parser.add_argument("--out", required=True, help="file to write: policy.onnx or policy.pt")
    parser.add_argument(
        "--prefixed",
        action="store_true",
        help="the policy that continues a known prefix (a model trained with --prefix-rows): "
        "it also takes prefix (B, horizon, A) and n_known (B,) int64",
    )
    _add_sampler_options(parser, saved=True)
    parser.set_defaults(func=_export)


def _export(args: argparse.Namespace) -> int:
    from cot_gym.train import load_agent

    overrides = _sampler_overrides(args)
    agent = load_agent(args.model, device="cpu", **overrides)
    path = agent.export(args.out, prefixed=args.prefixed)
    kind = f", continues up to {agent.prefix_rows} known rows" if args.prefixed else ""
    print(f"wrote {path} ({_label(agent)}{kind}, horizon {agent.horizon}, obs {agent.obs_shapes})")
    return 0


def _add_serve(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "serve",
        help="serve a saved agent's action chunks to other processes and machines",
        description=(
            "Load an agent saved by `cot-gym train` (or agent.save) and answer chunk requests "
            "of cot_gym.serving.PolicyClient on ws://HOST:PORT until stopped (Ctrl-C or "
            "SIGTERM). The client is a ChunkSource: ThreadedRuntime, SimulatedRuntime and "
            "evaluate(..., delay=...) use it as they use the agent. The first line printed "
            "names the URL (with the port picked for --port 0)."
        ),
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--model", required=True, help="path of the saved agent (.zip)")
    parser.add_argument(
        "--host",
        default="127.0.0.1",
        help="interface to listen on: 127.0.0.1 is this machine only; there is no "
        "authentication, so listen on others only in a network you trust",
    )
    parser.add_argument(
        "--port", type=_non_negative, default=SERVE_PORT, help="TCP port; 0 picks a free one"
    )
    _add_sampler_options(parser, saved=True)
    parser.add_argument("--device", default="cpu", help="torch device to load the agent on")
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        default="auto",
        help="how the agent runs its sampler, as for `cot-gym eval --backend`",
    )
    parser.set_defaults(func=_serve)


def _serve(args: argparse.Namespace) -> int:
    import signal

    from cot_gym.serving import PolicyServer
    from cot_gym.train import load_agent

    agent = load_agent(args.model, device=args.device, **_sampler_overrides(args))
    agent.fast_predict = args.backend != "eager"
    if agent.fast_predict:
        agent.predict_backend = args.backend
    try:
        server = PolicyServer(agent, args.host, args.port, label=_label(agent))
    except OSError as err:
        raise ValueError(f"cannot listen on {args.host}:{args.port}: {err}") from None
    # SIGTERM (a supervisor's stop) closes the connections as Ctrl-C does.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    try:
        server.warm_up()
        spec = server.spec
        print(f"serving {spec.label} (horizon {spec.horizon}, {spec.n_obs_steps} observed steps, "
              f"obs {sorted(spec.observations)}) on {server.url}", flush=True)  # fmt: skip
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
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
        raise ValueError(
            f"unknown benchmark {args.name!r}; available: "
            f"{', '.join(names) or f'none (no {benchmarks_dir()}, which needs a source checkout)'}"
        )
    script = benchmarks_dir() / f"{args.name}.py"
    # A child process, so the script runs exactly as `python benchmarks/NAME.py` documents.
    return subprocess.call([sys.executable, str(script), *args.script_args], cwd=script.parents[1])


#: The subcommands, each ``(subparsers) -> None``; the CLI adds them in this order.
SUBCOMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [
    _add_collect,
    _add_train,
    add_reflow_command,
    _add_eval,
    _add_export,
    add_export_dataset_command,
    _add_serve,
    _add_bench,
    add_quickstart_command,
]


def build_parser() -> argparse.ArgumentParser:
    """The ``cot-gym`` argument parser with every subcommand in :data:`SUBCOMMANDS`."""
    parser = _Parser(
        prog="cot-gym",
        description="Fast flow-matching robot policies with conditional optimal transport: "
        "demo collection, training, evaluation and benchmarks.",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in SUBCOMMANDS:
        add(subparsers)
    for command in subparsers.choices.values():
        # Every subcommand takes it, so scripts can pass it to any; most have no bar to hide.
        if "--no-progress" not in command._option_string_actions:
            command.add_argument(
                "--no-progress", action="store_true", help="no progress bars (this one shows none)"
            )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``cot-gym`` console script; returns the exit status."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)
    try:
        return args.func(args)
    except USER_ERRORS as err:
        if args.verbose:
            traceback.print_exc()
        raise _user_error(args.command, err) from None


if __name__ == "__main__":
    sys.exit(main())
