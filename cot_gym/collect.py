"""Roll a scripted expert out in an environment and store the episodes as a Minari dataset.

Works for any env and any expert that follows :class:`cot_gym.experts.base.Expert`, with
Box or Dict observations. Episodes are written with ``minari.create_dataset_from_buffers``
(no ``DataCollector``, so no jax), and atomically: the dataset is built in a scratch folder
next to the datasets folder and renamed into place only once complete, so an interrupted
collection leaves nothing under the final name.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import multiprocessing
import os
import shutil
import tempfile
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import minari
import numpy as np
from minari.data_collector import EpisodeBuffer
from minari.storage import get_dataset_path
from tqdm.auto import tqdm

from cot_gym.experts.base import ExpertFactory
from cot_gym.tasks import default_is_success

__all__ = ["CollectionResult", "collect_dataset", "default_is_success"]

logger = logging.getLogger(__name__)

_NAMESPACE_METADATA = "namespace_metadata.json"

#: Steps after which an episode of an env with no time limit (and no ``max_steps``) is an
#: error: an expert that never finishes would otherwise collect forever.
MAX_STEPS_WITHOUT_TIME_LIMIT = 10_000


@dataclass
class CollectionResult:
    """What :func:`collect_dataset` did."""

    dataset: minari.MinariDataset
    #: Where the dataset lives (``<root>/<dataset_id>``).
    path: Path
    #: Reset seeds of the stored episodes, in storage order (episode i has seed kept_seeds[i]).
    kept_seeds: list[int] = field(default_factory=list)
    #: Reset seeds of the failed episodes left out (empty with ``keep_failed=True``).
    dropped_seeds: list[int] = field(default_factory=list)
    #: Reset seeds whose episode succeeded, stored or not.
    success_seeds: list[int] = field(default_factory=list)

    @property
    def n_dropped(self) -> int:
        return len(self.dropped_seeds)


def collect_dataset(
    env_factory: Callable[[], gym.Env],
    expert_factory: ExpertFactory,
    n_episodes: int,
    dataset_id: str,
    seeds: Sequence[int] | None = None,
    keep_failed: bool = False,
    *,
    is_success: Callable[[Mapping[str, Any]], bool] = default_is_success,
    info_keys: Sequence[str] = (),
    max_steps: int | None = None,
    root: str | os.PathLike[str] | None = None,
    overwrite: bool = False,
    progress: bool = True,
    jpeg_encoding: bool = False,
    algorithm_name: str | None = None,
    author: str | None = None,
    description: str | None = None,
    jobs: int = 1,
) -> CollectionResult:
    """Collect ``n_episodes`` expert episodes and write them as Minari dataset ``dataset_id``.

    Episode i resets the env with ``seeds[i]`` (default: ``0 .. n_episodes - 1``) and runs
    a fresh expert ``expert_factory(env, seeds[i])`` until the env terminates or truncates,
    so the same seeds always give the same data, in any order or subset. Stored per step:
    observations (T + 1 rows, Box or Dict), actions (T rows, cast to the action space's
    dtype), rewards, terminations, truncations and the ``info_keys`` entries of the reset
    and step infos (T + 1 rows); the reset seed is stored per episode.

    Args:
        env_factory: Builds the env, once; it should carry a time limit (or pass
            ``max_steps``): without either, an episode still running after
            :data:`MAX_STEPS_WITHOUT_TIME_LIMIT` steps raises a ``RuntimeError``.
        expert_factory: ``(env, seed) -> Expert``.
        n_episodes: Episodes to run (attempts: failures are dropped unless ``keep_failed``).
        dataset_id: Minari id, ``[namespace/]name-v<version>``.
        seeds: Reset seeds, one per episode.
        keep_failed: Store episodes that never succeeded too.
        is_success: Whether a step's ``info`` marks success; an episode succeeds if any
            step does.
        info_keys: ``info`` entries to store (they must be in the reset info as well).
        max_steps: Cut episodes after this many steps (the last step is then truncated).
        root: Datasets folder; default ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``.
            It must be a folder or not exist yet (a file there is an error, raised before
            collecting).
        overwrite: Replace an existing dataset of the same id (only once the new one is
            complete); otherwise an existing one is an error, raised before collecting.
        progress: Show a tqdm progress bar.
        jpeg_encoding: Let Minari JPEG-encode image observations (smaller, lossy). Off by
            default, so the stored arrays are exactly the observed ones.
        algorithm_name, author, description: Dataset metadata; the algorithm name defaults
            to the expert's class name.
        jobs: Processes that run the episodes (spawned, each with its own env). An episode
            depends only on its seed, so the dataset is the same for any ``jobs``; above 1
            ``env_factory``, ``expert_factory`` and ``is_success`` must pickle (a
            ``functools.partial`` of module-level functions does).

    Returns:
        A :class:`CollectionResult` with the loaded dataset, its path, and which seeds were
        kept and dropped. Raises ``RuntimeError`` if no episode is kept.
    """
    if not (isinstance(n_episodes, (int, np.integer)) and n_episodes > 0):
        raise ValueError(f"n_episodes must be a positive int, got {n_episodes!r}")
    if max_steps is not None and not (isinstance(max_steps, (int, np.integer)) and max_steps > 0):
        raise ValueError(f"max_steps must be a positive int or None, got {max_steps!r}")
    if not (isinstance(jobs, (int, np.integer)) and jobs > 0):
        raise ValueError(f"jobs must be a positive int, got {jobs!r}")
    seeds = list(range(n_episodes)) if seeds is None else [int(s) for s in seeds]
    if len(seeds) != n_episodes:
        raise ValueError(f"need one seed per episode: {n_episodes} episodes, {len(seeds)} seeds")
    if len(set(seeds)) != len(seeds):
        raise ValueError("seeds must be distinct (a repeated seed repeats its episode)")
    # Absolute: Minari joins a relative datasets path onto itself when sizing the files.
    root = (Path(root) if root is not None else Path(get_dataset_path())).resolve()
    for folder in (root, *root.parents):
        if folder.exists() and not folder.is_dir():
            raise NotADirectoryError(
                f"the datasets folder must be a folder, but {str(folder)!r} is a file; pass a "
                "folder (it is created if missing)"
            )
    final = root / dataset_id
    if final.exists() and not overwrite:
        raise FileExistsError(f"dataset {dataset_id!r} already exists at {final}")

    env = env_factory()
    limit_is_ours = max_steps is None and not _has_time_limit(env)
    if limit_is_ours:
        max_steps = MAX_STEPS_WITHOUT_TIME_LIMIT
    expert_name = None
    result = CollectionResult(dataset=None, path=final)  # type: ignore[arg-type]
    buffers: list[EpisodeBuffer] = []
    bar = tqdm(total=len(seeds), desc=f"collect {dataset_id}", unit="ep", disable=not progress)
    episode = (expert_factory, is_success, info_keys, max_steps)
    try:
        with _episode_runner(env, env_factory, episode, min(jobs, len(seeds))) as run_all:
            for seed, outcome in zip(seeds, run_all(seeds), strict=True):
                buffer, success, expert_name = outcome
                bar.update()
                cut_by_us = limit_is_ours and len(buffer.actions) >= max_steps
                if cut_by_us and not buffer.terminations[-1]:
                    raise RuntimeError(
                        f"episode of seed {seed} ran {max_steps} steps without terminating: the "
                        "env has no time limit and the expert did not finish; wrap the env in "
                        "gymnasium.wrappers.TimeLimit or pass max_steps"
                    )
                if success:
                    result.success_seeds.append(seed)
                if success or keep_failed:
                    buffers.append(dataclasses.replace(buffer, id=len(buffers)))
                    result.kept_seeds.append(seed)
                else:
                    result.dropped_seeds.append(seed)
                bar.set_postfix(kept=len(result.kept_seeds), dropped=result.n_dropped)
        observation_space, action_space, spec = env.observation_space, env.action_space, env.spec
    finally:
        bar.close()
        env.close()
    if not buffers:
        raise RuntimeError(f"no episode succeeded out of {n_episodes}; nothing to store")
    logger.info(
        "%s: kept %d of %d episodes (%d failed and dropped)",
        dataset_id, len(buffers), n_episodes, result.n_dropped,
    )  # fmt: skip

    _write_atomically(
        root, dataset_id, overwrite, buffers,
        env=_storable_spec(spec), observation_space=observation_space,
        action_space=action_space, algorithm_name=algorithm_name or expert_name, author=author,
        description=description, jpeg_encoding=jpeg_encoding,
    )  # fmt: skip
    with _datasets_path(root):
        result.dataset = minari.load_dataset(dataset_id)
    return result


@contextlib.contextmanager
def _episode_runner(
    env: gym.Env, env_factory: Callable[[], gym.Env], episode: tuple, jobs: int
) -> Iterator[Callable[[Sequence[int]], Iterator[tuple[EpisodeBuffer, bool, str]]]]:
    """``run_all(seeds)``: each seed's episode, in seed order; in this process on ``env``
    with one job, else in ``jobs`` spawned processes that each build an env once."""
    if jobs == 1:
        yield lambda seeds: (_run_episode(env, *episode, seed) for seed in seeds)
        return
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(
        jobs, mp_context=context, initializer=_start_worker, initargs=(env_factory, episode)
    ) as pool:
        yield lambda seeds: pool.map(_worker_episode, seeds, chunksize=4)


#: A collection worker's env and episode settings (set once per process by _start_worker).
_WORKER: dict[str, Any] = {}


def _start_worker(env_factory: Callable[[], gym.Env], episode: tuple) -> None:
    _WORKER["env"], _WORKER["episode"] = env_factory(), episode


def _worker_episode(seed: int) -> tuple[EpisodeBuffer, bool, str]:
    return _run_episode(_WORKER["env"], *_WORKER["episode"], seed)


def _run_episode(
    env: gym.Env,
    expert_factory: ExpertFactory,
    is_success: Callable[[Mapping[str, Any]], bool],
    info_keys: Sequence[str],
    max_steps: int | None,
    seed: int,
) -> tuple[EpisodeBuffer, bool, str]:
    """One expert episode from ``env.reset(seed=seed)`` (its buffer's id is 0: the caller
    numbers the kept ones)."""
    obs, info = env.reset(seed=seed)
    expert = expert_factory(env, seed)
    expert.reset(obs, info)
    observations, actions, rewards, terminations, truncations = [obs], [], [], [], []
    infos = [_pick(info, info_keys, "reset")]
    success, done = False, False
    while not done:
        action = np.asarray(expert.act(obs), dtype=env.action_space.dtype)
        obs, reward, terminated, truncated, info = env.step(action)
        truncated = bool(truncated) or (max_steps is not None and len(actions) + 1 >= max_steps)
        observations.append(obs)
        actions.append(action)
        rewards.append(float(reward))
        terminations.append(bool(terminated))
        truncations.append(truncated)
        infos.append(_pick(info, info_keys, "step"))
        success = success or is_success(info)
        done = bool(terminated) or truncated
    buffer = EpisodeBuffer(
        id=0,
        seed=seed,
        observations=_stack_tree(observations),
        actions=np.stack(actions),
        rewards=rewards,
        terminations=terminations,
        truncations=truncations,
        infos=_stack_tree(infos) if info_keys else {},
    )
    return buffer, success, type(expert).__name__


def _has_time_limit(env: gym.Env) -> bool:
    """Whether ``env`` truncates on its own: a ``TimeLimit`` wrapper or a spec's step limit."""
    spec = getattr(env, "spec", None)
    if spec is not None and spec.max_episode_steps is not None:
        return True
    while isinstance(env, gym.Wrapper):
        if isinstance(env, gym.wrappers.TimeLimit):
            return True
        env = env.env
    return False


def _pick(info: Mapping[str, Any], keys: Sequence[str], where: str) -> dict[str, Any]:
    missing = [k for k in keys if k not in info]
    if missing:
        raise KeyError(f"info_keys {missing} missing from the {where} info (has {sorted(info)})")
    return {k: np.asarray(info[k]) for k in keys}


def _stack_tree(items: list[Any]) -> Any:
    """A list of arrays (or of dicts of them) -> one array (or a dict of them)."""
    if isinstance(items[0], Mapping):
        return {key: _stack_tree([item[key] for item in items]) for key in items[0]}
    return np.stack([np.asarray(item) for item in items])


def _storable_spec(spec: gym.envs.registration.EnvSpec | None) -> Any:
    """The env spec when Minari can store it (JSON-serialisable), else None."""
    if spec is None:
        return None
    try:
        spec.to_json()
    except (TypeError, ValueError, gym.error.Error) as err:
        logger.warning("env spec %s is not serialisable (%s); storing spaces only", spec.id, err)
        return None
    return spec


@contextlib.contextmanager
def _datasets_path(path: Path) -> Iterator[None]:
    """Point Minari at another datasets folder for the duration of the block."""
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    try:
        yield
    finally:
        if previous is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous


def _write_atomically(
    root: Path, dataset_id: str, overwrite: bool, buffers: list[EpisodeBuffer], **kwargs: Any
) -> None:
    """Build the dataset in a scratch folder beside ``root`` and rename it into place."""
    root.mkdir(parents=True, exist_ok=True)
    # Beside the datasets folder (same filesystem, so the rename is atomic) rather than in
    # it, so Minari never lists a half-written dataset.
    scratch = Path(tempfile.mkdtemp(prefix=f".{root.name}-partial-", dir=root.parent))
    try:
        with _datasets_path(scratch), warnings.catch_warnings():
            # Minari advises on every metadata field left empty; the caller chose them.
            warnings.filterwarnings("ignore", r".* is set to None", UserWarning, "minari")
            warnings.filterwarnings("ignore", r"env_spec is None", UserWarning, "minari")
            minari.create_dataset_from_buffers(dataset_id, buffers, **kwargs)
        final = root / dataset_id
        _copy_namespace_metadata(scratch, root, dataset_id)
        if final.exists():
            if not overwrite:
                raise FileExistsError(f"dataset {dataset_id!r} appeared at {final} meanwhile")
            os.rename(final, scratch / ".replaced")
        os.rename(scratch / dataset_id, final)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _copy_namespace_metadata(scratch: Path, root: Path, dataset_id: str) -> None:
    """Create the dataset's namespace folders under ``root`` as Minari made them."""
    parts = dataset_id.split("/")[:-1]
    for depth in range(1, len(parts) + 1):
        relative = Path(*parts[:depth])
        target = root / relative
        target.mkdir(exist_ok=True)
        source = scratch / relative / _NAMESPACE_METADATA
        if not (target / _NAMESPACE_METADATA).exists():
            metadata = json.loads(source.read_text()) if source.exists() else {}
            (target / _NAMESPACE_METADATA).write_text(json.dumps(metadata))
