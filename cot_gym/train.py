"""From a task name to a trained, saved agent: the pipeline behind ``cot-gym train``.

>>> from cot_gym.train import TrainSettings, ensure_dataset, train_agent
>>> settings = TrainSettings(task="pusht", method="cot", steps=5000)
>>> dataset = ensure_dataset("pusht", episodes=200)           # collects once, then reuses
>>> agent = train_agent(settings, dataset, "runs/pusht-cot")  # runs/pusht-cot/model.zip

The agents come from ``agents``' public face only (`CotAgent`, `DiffusionAgent`); the
dataset is collected with the same code as ``cot-gym collect``.
"""

from __future__ import annotations

import json
import os
import re
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the CLI imports this module; torch loads only when an agent is built
    from agents.common.base_agent import BaseAgent
    from cot_gym.evaluate import EvalResult
    from cot_gym.tasks import TaskSpec

from agents.config import CotConfig, TrainConfig

__all__ = [
    "METHODS",
    "TrainSettings",
    "ensure_dataset",
    "evaluate_agent",
    "load_agent",
    "make_agent",
    "resume_training",
    "train_agent",
]

#: ``--method`` choices -> the `CotAgent` coupling they train with (None: Diffusion Policy).
METHODS = {"cot": "cot", "ot": "ot", "cfm": "independent", "dp": None}
#: The old ``--coupling`` names of the methods that differ.
METHOD_ALIASES = {"independent": "cfm"}
#: DDIM steps of a Diffusion Policy training run when none is given (the agent's own default,
#: `agents.config.DiffusionConfig.nfe`, is Diffusion Policy's full schedule).
DEFAULT_DP_NFE = 10
#: The run's record in its folder: settings, dataset, checkpoint cadence, resumptions.
RUN_RECORD = "train.json"
#: What `reflow_run` writes beside the student it saves.
REFLOW_RECORD = "reflow.json"
#: Reset seeds of evaluation episodes start here, far from the demo seeds (0, 1, ...).
EVAL_SEED = 100_000
_UNET_POLICIES = ("UnetPolicy", "CnnUnetPolicy")
#: The U-Net preset of a run that names none and whose task's recipe sets none.
DEFAULT_PRESET = "cpu"


@dataclass(frozen=True)
class TrainSettings:
    """What defines a training run; saved as ``train.json`` beside the model.

    A setting left None is the task's recipe (`cot_gym.tasks.TaskSpec.agent_settings`) when
    the run uses the task's network, else the agents' default (`agents.config`).

    Args:
        task: A task name (`cot_gym.tasks`).
        obs_mode: The task's observation mode (None: its first).
        method: One of :data:`METHODS` (``"coupling"`` names like ``"independent"`` work too).
        steps: Gradient steps.
        policy: The network (None: the task's, `TaskSpec.agent_settings`).
        preset: The U-Net size preset (ignored by ``MlpPolicy``; None: the recipe's, else
            :data:`DEFAULT_PRESET`).
        policy_kwargs: More network keyword arguments.
        nfe: Network evaluations per chunk (None: `CotConfig.nfe` for flows,
            :data:`DEFAULT_DP_NFE` for Diffusion Policy).
        solver: The flows' ODE solver (None: `CotConfig.solver`); not for ``"dp"``.
        batch_size: Minibatch size (None: the recipe's, else `TrainConfig.batch_size`).
        learning_rate: Peak learning rate (None: the task's, `TaskSpec.agent_settings`).
        n_clusters: K-means clusters of the COT conditions.
        seed: Seed of weights, batches and noise.
        device: Torch device.
        num_workers: DataLoader workers building batches beside training.
        prefix_rows: Train to continue a known prefix of up to this many rows
            (`agents.prefix`), for ``join="prefix"`` at run time; 0: off.
        prefix_weighting: How the prefix loss weighs the free rows (`TrainConfig`'s
            ``prefix_weighting``).
        image_size: Resize camera frames to ``(H, W)`` as they are read (`TrainConfig`'s
            ``image_size``); None: as stored.
        frame_store: Camera frames from a frame store on disk (`TrainConfig`'s
            ``frame_store``: True in the default folder, or a folder path); False: in memory.
        precision: The training step's forward pass in ``"float32"`` or ``"bfloat16"``
            autocast (`TrainConfig`'s ``precision``).
    """

    task: str = "pusht"
    obs_mode: str | None = None
    method: str = "cot"
    steps: int = 5000
    policy: str | None = None
    preset: str | None = None
    policy_kwargs: dict[str, Any] | None = None
    nfe: int | None = None
    solver: str | None = None
    batch_size: int | None = None
    learning_rate: float | None = None
    n_clusters: int = CotConfig.n_clusters
    seed: int = 0
    device: str = "auto"
    num_workers: int = TrainConfig.num_workers
    prefix_rows: int = TrainConfig.prefix_rows
    prefix_weighting: str = TrainConfig.prefix_weighting
    image_size: tuple[int, int] | None = None
    frame_store: bool | str = False
    precision: str = TrainConfig.precision

    def __post_init__(self) -> None:
        object.__setattr__(self, "method", METHOD_ALIASES.get(self.method, self.method))
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {list(METHODS)}, got {self.method!r}")
        if self.method == "dp" and self.solver is not None:
            raise ValueError("Diffusion Policy samples with DDIM: solver applies to flows only")
        for name in ("steps", "batch_size", "n_clusters"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


def ensure_dataset(
    task: str,
    obs_mode: str | None = None,
    dataset_id: str | None = None,
    episodes: int = 200,
    root: str | Path | None = None,
    seed: int = 0,
    progress: bool = True,
    jobs: int = 1,
) -> Path:
    """The folder of ``dataset_id`` under ``root``, collected first if it is missing.

    Collection runs the task's expert on seeds ``seed .. seed + episodes - 1`` and keeps the
    successful episodes (as ``cot-gym collect``), in ``jobs`` processes (the same dataset
    for any number). An existing dataset is reused as it is, whatever its size: delete it
    (or pick another id) to collect anew.
    """
    from minari.storage import get_dataset_path

    from cot_gym.collect import collect_dataset
    from cot_gym.tasks import get_task

    spec = get_task(task)
    obs_mode = obs_mode or spec.default_obs_mode
    dataset_id = dataset_id or spec.dataset_id(obs_mode)
    folder = (Path(root) if root is not None else get_dataset_path()) / dataset_id
    if folder.is_dir():
        return folder
    _refuse_hub_id(dataset_id, folder)
    spec.make_env(obs_mode).close()  # fail now, with the task's message, on a bad obs mode
    info_keys = [spec.score_key] if spec.score_key else []
    result = collect_dataset(
        spec.env_factory(obs_mode),
        spec.make_expert,
        episodes,
        dataset_id,
        seeds=range(seed, seed + episodes),
        is_success=spec.is_success,
        info_keys=info_keys,
        root=root,
        progress=progress,
        description=f"{spec.description}; obs mode {obs_mode}",
        jobs=jobs,
    )
    if progress:
        print(f"{dataset_id}: kept {len(result.kept_seeds)} of {episodes} episodes -> {folder}")
    return result.path


def _refuse_hub_id(dataset_id: str, folder: Path) -> None:
    """A Hub repo id (``lerobot/pusht``) that is on this machine nowhere is an error, not a
    Minari id to collect under: those end in ``-v<N>``.

    Raises:
        FileNotFoundError: Naming the places looked (`agents.datasets.hub`).
    """
    from agents.datasets import hub

    if hub.is_repo_id(dataset_id) and re.search(r"-v\d+$", dataset_id) is None:
        raise FileNotFoundError(
            f"dataset {dataset_id!r} is not in the Minari datasets ({folder} does not exist; "
            f"an id to collect one under ends in -v<N>), {hub.not_found(dataset_id)}"
        )


def make_agent(settings: TrainSettings, verbose: int = 0) -> BaseAgent:
    """A fresh `CotAgent` (or `DiffusionAgent` for ``method="dp"``) for the task."""
    from agents import CotAgent, DiffusionAgent
    from agents.common.persistence import resolve_device
    from cot_gym.tasks import RECIPE_KEYS, get_task

    # An image run on a CPU gets the task's CPU image recipe (a ResNet-18 step costs seconds).
    cpu = resolve_device(settings.device).type == "cpu"
    task_kwargs = get_task(settings.task).agent_settings(settings.obs_mode, cpu=cpu)
    task_policy = task_kwargs.pop("policy")
    policy = settings.policy or task_policy
    if policy != task_policy:
        # The recipe's learning rate, batch and sizes were tuned for the task's network.
        for key in RECIPE_KEYS:
            task_kwargs.pop(key, None)
    recipe = {
        "learning_rate": task_kwargs.pop("learning_rate", TrainConfig.learning_rate),
        "batch_size": task_kwargs.pop("batch_size", TrainConfig.batch_size),
    }
    given = {"learning_rate": settings.learning_rate, "batch_size": settings.batch_size}
    recipe.update({k: v for k, v in given.items() if v is not None})
    policy_kwargs = {**task_kwargs.pop("policy_kwargs", {}), **(settings.policy_kwargs or {})}
    if policy in _UNET_POLICIES:
        if settings.preset is not None and "preset" not in (settings.policy_kwargs or {}):
            policy_kwargs["preset"] = settings.preset
        policy_kwargs.setdefault("preset", DEFAULT_PRESET)
    common: dict[str, Any] = dict(
        **task_kwargs,
        **recipe,
        policy_kwargs=policy_kwargs,
        device=settings.device,
        seed=settings.seed,
        verbose=verbose,
        num_workers=settings.num_workers,
        prefix_rows=settings.prefix_rows,
        prefix_weighting=settings.prefix_weighting,
        image_size=settings.image_size,
        frame_store=settings.frame_store,
        precision=settings.precision,
    )
    if settings.method == "dp":
        return DiffusionAgent(policy, nfe=settings.nfe or DEFAULT_DP_NFE, **common)
    return CotAgent(
        policy,
        coupling=METHODS[settings.method],
        n_clusters=settings.n_clusters,
        solver=settings.solver or CotConfig.solver,
        nfe=settings.nfe or CotConfig.nfe,
        **common,
    )


def train_agent(
    settings: TrainSettings,
    dataset: str | Path | Any,
    out_dir: str | Path,
    checkpoint_every: int = 0,
    progress: bool = True,
    callbacks: list[Any] | None = None,
    verbose: int = 0,
) -> BaseAgent:
    """Train per ``settings`` on ``dataset`` and save ``out_dir/model.zip`` and ``train.json``.

    ``train.json`` (the settings, the dataset, the checkpoint cadence) is written before
    training starts, so a run killed at any step can be continued from its last checkpoint
    by `resume_training` to the same weights an uninterrupted run ends with.

    Args:
        settings: The run.
        dataset: A Minari dataset, its folder or its id (what ``agent.learn`` takes).
        out_dir: Where the model, ``train.json`` and checkpoints go.
        checkpoint_every: Also save ``out_dir/checkpoints/model_<step>_steps.zip`` every
            this many steps (SB3's ``CheckpointCallback``); 0 saves none.
        progress: Show a progress bar.
        callbacks: More SB3 callbacks for ``learn``.
        verbose: The agent's verbosity.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    record = {"settings": asdict(settings), "dataset": str(dataset),
              "checkpoint_every": checkpoint_every, "resumed_from": []}  # fmt: skip
    if hasattr(dataset, "options"):  # an `agents.datasets.DatasetSource`: its keys, to resume
        record["dataset_options"] = dataset.options
    _write_json(out_dir / RUN_RECORD, record)
    agent = make_agent(settings, verbose=verbose)
    return _train(agent, settings.steps, dataset, out_dir, record, progress, callbacks)


def resume_training(
    checkpoint: str | Path,
    progress: bool = True,
    callbacks: list[Any] | None = None,
    device: str | None = None,
) -> tuple[BaseAgent, TrainSettings, Path]:
    """Continue the `train_agent` run that saved ``checkpoint`` to its planned end.

    The run's folder is the one holding ``train.json``: ``checkpoint``'s own folder or, for
    ``<run>/checkpoints/model_<step>_steps.zip``, the one above. Training continues on the
    recorded dataset with the batch stream, learning-rate schedule, EMA and optimiser state
    where the checkpoint left them (``learn(..., reset_num_timesteps=False)``), saving
    checkpoints at the same cadence, and ends with ``<run>/model.zip``.

    Returns:
        The trained agent, the run's settings and its folder.

    Raises:
        ValueError: If no ``train.json`` is found, or the checkpoint is not of that run.
    """
    checkpoint = Path(checkpoint)
    out_dir = run_folder(checkpoint, "--resume continues")
    record = json.loads((out_dir / RUN_RECORD).read_text())
    settings = TrainSettings(**record["settings"])
    agent = load_agent(checkpoint, device=device or settings.device)
    if agent._schedule_steps != settings.steps or agent.num_timesteps > settings.steps:
        raise ValueError(
            f"{str(checkpoint)!r} is at step {agent.num_timesteps} of a {agent._schedule_steps}"
            f"-step run, not of the {settings.steps}-step run recorded in {out_dir / RUN_RECORD}"
        )
    record["resumed_from"].append(str(checkpoint))
    _write_json(out_dir / RUN_RECORD, record)
    remaining = settings.steps - agent.num_timesteps
    agent = _train(agent, remaining, record["dataset"], out_dir, record, progress, callbacks)
    return agent, settings, out_dir


def run_folder(model: Path, purpose: str) -> Path:
    """The `train_agent` run folder that saved ``model``: its own folder or, for
    ``<run>/checkpoints/model_<step>_steps.zip``, the one above (whichever holds
    ``train.json``); ``purpose`` starts the error's explanation."""
    if not model.is_file():
        raise ValueError(f"model {str(model)!r} does not exist")
    folders = [model.parent, model.parent.parent]
    out_dir = next((f for f in folders if (f / RUN_RECORD).is_file()), None)
    if out_dir is None:
        raise ValueError(
            f"no {RUN_RECORD} in {[str(f) for f in folders]}: {purpose} a run of "
            "`cot-gym train`, whose folder holds the run's record"
        )
    return out_dir


def reflow_run(
    model: str | Path,
    out_dir: str | Path,
    steps: int,
    teacher_solver: str = "midpoint",
    teacher_nfe: int = 4,
    learning_rate: float | None = None,
    solver: str = "euler",
    nfe: int = 1,
    progress: bool = True,
) -> tuple[BaseAgent, dict[str, Any]]:
    """`agents.flow.reflow.reflow` of the `CotAgent` a `train_agent` run saved at ``model``.

    The student trains on the teacher run's recorded dataset and is saved as
    ``out_dir/model.zip`` sampling with ``solver`` / ``nfe``; ``out_dir/reflow.json``
    records the teacher, the settings and the CPU and wall seconds the stage took.

    Returns:
        The student and its record.

    Raises:
        ValueError: If ``model`` is not a flow agent of a `cot-gym train` run.
    """
    from agents import CotAgent
    from agents.config import check_solver
    from agents.flow.reflow import reflow

    check_solver(solver, nfe)
    check_solver(teacher_solver, teacher_nfe)
    model, out_dir = Path(model), Path(out_dir)
    teacher_folder = run_folder(model, "reflow retrains")
    if (out_dir / "model.zip").resolve() == model.resolve():
        raise ValueError(f"--out {str(out_dir)!r} would overwrite the teacher {str(model)!r}")
    teacher_run = json.loads((teacher_folder / RUN_RECORD).read_text())
    teacher = load_agent(model)
    if not isinstance(teacher, CotAgent):
        raise ValueError(
            f"{str(model)!r} holds a {type(teacher).__name__}; reflow retrains a flow agent "
            "(--method cot, ot or cfm)"
        )
    dataset = _as_dataset(teacher_run["dataset"], teacher_run.get("dataset_options"))
    cpu, wall = time.process_time(), time.perf_counter()
    student = reflow(teacher, dataset, steps, teacher_solver, teacher_nfe, learning_rate,
                     progress_bar=progress)  # fmt: skip
    record = {
        "teacher": str(model), "teacher_steps": teacher.num_timesteps,
        "task": teacher_run["settings"]["task"], "obs_mode": teacher_run["settings"]["obs_mode"],
        "teacher_solver": teacher_solver, "teacher_nfe": teacher_nfe, "steps": steps,
        "learning_rate": student.config.learning_rate, "dataset": teacher_run["dataset"],
        "solver": solver, "nfe": nfe, "cpu_s": time.process_time() - cpu,
        "wall_s": time.perf_counter() - wall, "model": str(out_dir / "model.zip"),
    }  # fmt: skip
    student.solver, student.nfe = solver, nfe
    out_dir.mkdir(parents=True, exist_ok=True)
    student.save(out_dir / "model.zip")
    _write_json(out_dir / REFLOW_RECORD, record)
    return student, record


def _train(
    agent: BaseAgent,
    n_steps: int,
    dataset: str | Path | Any,
    out_dir: Path,
    record: dict[str, Any],
    progress: bool,
    callbacks: list[Any] | None,
) -> BaseAgent:
    """Run (or continue) ``agent``'s training for ``n_steps``; save the model and record."""
    from stable_baselines3.common.callbacks import CheckpointCallback

    callbacks = list(callbacks or [])
    if record["checkpoint_every"] > 0:
        callbacks.append(
            CheckpointCallback(
                record["checkpoint_every"], str(out_dir / "checkpoints"), name_prefix="model"
            )
        )
    start, cpu = time.perf_counter(), time.process_time()
    if n_steps > 0:
        agent.learn(
            _as_dataset(dataset, record.get("dataset_options")), n_steps, callback=callbacks,
            progress_bar=progress,
            reset_num_timesteps=not record["resumed_from"],
        )  # fmt: skip
    record["train_wall_s"] = record.get("train_wall_s", 0.0) + time.perf_counter() - start
    # CPU seconds of this process (all its threads): a budget on a shared machine.
    record["train_cpu_s"] = record.get("train_cpu_s", 0.0) + time.process_time() - cpu
    model = out_dir / "model.zip"
    if _is_main_process():
        agent.save(model)  # atomic: temp file renamed into place
    record["model"] = str(model)
    _write_json(out_dir / RUN_RECORD, record)
    return agent


def load_agent(path: str | Path, device: str = "cpu", **overrides: Any) -> BaseAgent:
    """`agents.load` on ``device``, with a bad override reported as a ``ValueError``.

    ``overrides`` (e.g. ``nfe``, ``solver``) replace saved settings that leave the network
    as it is; ``solver`` is refused for a `DiffusionAgent` (it samples with DDIM).
    """
    import agents

    try:
        return agents.load(path, device=device, **overrides)
    except TypeError as err:  # a setting the saved agent's kind does not have
        raise ValueError(f"{str(path)!r}: {err}") from None


def evaluate_agent(
    agent: Any,
    task: str | TaskSpec,
    obs_mode: str | None = None,
    episodes: int = 50,
    n_envs: int = 2,
    seed: int = EVAL_SEED,
    gif: str | Path | None = None,
    n_gif_episodes: int = 3,
    deterministic: bool = False,
    vectorization: str = "async",
    delay: int | str | None = None,
    execution: Any = None,
    weak_policy: Any = None,
) -> EvalResult:
    """``cot_gym.evaluate.evaluate`` of ``task`` (a name or a `TaskSpec`) on seeds ``seed ..
    seed + episodes - 1``; ``delay``, ``execution`` (an `AsyncExecution`) and ``weak_policy``
    run it asynchronously, as `cot_gym.evaluate.evaluate` documents.

    The one place the CLI calls the evaluation harness. The initial noise is drawn afresh for
    every chunk (seeded by the agent, so a run repeats), as Diffusion Policy evaluates:
    ``deterministic=True`` reuses one fixed noise for every chunk, which biases a flow
    policy towards one fixed quantile of its chunk distribution (see
    ``docs/results/quickstart.md``). ``vectorization="sync"`` steps the envs in this
    process (one core), ``"async"`` in subprocesses.
    """
    from cot_gym.evaluate import evaluate

    return evaluate(
        agent,
        task,
        seeds=range(seed, seed + episodes),
        n_envs=n_envs,
        obs_mode=obs_mode,
        deterministic=deterministic,
        video_path=gif,
        n_video_episodes=n_gif_episodes if gif is not None else 0,
        vectorization=vectorization,
        delay=delay,
        execution=execution,
        weak_policy=weak_policy,
    )


def _as_dataset(dataset: str | Path | Any, options: dict[str, Any] | None = None) -> Any:
    """A dataset folder as a ``MinariDataset`` (ids and dataset objects pass through); a
    LeRobot / robomimic / zarr path opened with ``options`` (`agents.datasets.open_dataset`'s
    keys, as `train_agent` recorded them).

    Raises:
        ValueError: If the folder holds no Minari dataset.
    """
    if isinstance(dataset, (str, Path)):
        from agents.datasets import detect_format, open_dataset

        if detect_format(dataset) is not None:  # a path, or a Hub repo id on this machine
            return open_dataset(dataset, **(options or {}))
    if isinstance(dataset, (str, Path)) and Path(dataset).is_dir():
        import minari

        data = Path(dataset) / "data"
        folder = data if data.is_dir() else Path(dataset)
        try:
            return minari.MinariDataset(folder)
        # Minari asserts on metadata it cannot read; h5py raises OSError on a bad file.
        except (OSError, KeyError, ValueError, TypeError, AssertionError) as err:
            reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise ValueError(
                f"{str(dataset)!r} is not a Minari dataset (expected data/main_data.hdf5 and "
                f"data/metadata.json inside; {reason}); delete it to collect anew, or pass "
                "another --dataset"
            ) from None
    return dataset


def _is_main_process() -> bool:
    from agents.common.distributed import is_main_process  # torch loads with the agent

    return is_main_process()


def _write_json(path: Path, record: dict[str, Any]) -> None:
    """Write ``record`` atomically (a killed write leaves the previous file whole); under
    several ranks, from rank 0 only."""
    if not _is_main_process():
        return
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(record, indent=2) + "\n")
    os.replace(tmp, path)
