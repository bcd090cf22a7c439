"""Demonstrations -> normalised (observation window, action chunk) training samples.

Episodes are concatenated into flat per-key arrays once; a sample is a pair of index rows
into them, so a batch gathers only what it uses and images stay ``uint8`` until then
(a 25k-frame 96x96 RGB set is held once, as bytes, never as a float copy).

Windows follow Diffusion Policy's sequence sampler: a sample anchored at step ``t`` of an
episode of length ``L`` covers steps ``t - n_obs_steps + 1 .. t - n_obs_steps + horizon``;
indices before the episode repeat its first step and after it its last step (row
`agents.chunking.current_row` of the chunk is the action taken at ``t``). Anchors run from 0 to
``L - horizon + n_action_steps + n_obs_steps - 2`` (so every sample executes at least
one real action), clipped to ``L - 1``.
"""

from __future__ import annotations

import os
from collections.abc import Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from agents.chunking import current_row
from agents.common.normalize import MinMaxNormalizer, normalize_image
from agents.common.observations import check_values, flatten_obs, is_image
from agents.common.resize import (
    ImageSize,
    ParsedImageSize,
    check_image_keys,
    parse_image_size,
    resize_frames,
    resized_shape,
)

if TYPE_CHECKING:
    from agents.datasets.frame_store import FrameCache, FrameStore, FrameStoreWriter

#: What `learn` accepts: a MinariDataset, a Minari id or folder, a LeRobot / robomimic /
#: Diffusion Policy zarr path or `agents.datasets.DatasetSource`, or a list of episode dicts.
DatasetLike = Any


def _open_other_format(dataset: DatasetLike) -> DatasetLike:
    """A path in LeRobot, robomimic or zarr layout, or the Hub repo id of one downloaded
    before (`agents.datasets.source.resolve_path`) -> its `agents.datasets.DatasetSource`."""
    if isinstance(dataset, (str, os.PathLike)):
        from agents.datasets import detect_format, open_dataset

        if detect_format(dataset) is not None:
            return open_dataset(dataset)
    return dataset


def _episodes_from_minari(dataset: Any) -> list[dict[str, Any]]:
    return [
        {"observations": ep.observations, "actions": ep.actions}
        for ep in dataset.iterate_episodes()
    ]


def _resolve(dataset: DatasetLike) -> list[Mapping[str, Any]]:
    """Accept a MinariDataset, a Minari id, a Minari dataset folder, or a list of episodes."""
    if isinstance(dataset, (str, os.PathLike)):
        import minari

        path = Path(dataset)
        if path.is_dir():
            data_dir = path / "data" if (path / "data").is_dir() else path
            try:
                return _episodes_from_minari(minari.MinariDataset(data_dir))
            except (AssertionError, KeyError, OSError, ValueError) as err:  # Minari, h5py
                raise ValueError(
                    f"dataset folder {str(path)!r} is not a readable Minari dataset "
                    f"({type(err).__name__}: {err}); expected a folder written by Minari, "
                    "with data/main_data.hdf5 and data/metadata.json"
                ) from None
        try:
            return _episodes_from_minari(minari.load_dataset(str(dataset)))
        except FileNotFoundError as err:
            from agents.datasets import hub

            minari_home = os.environ.get("MINARI_DATASETS_PATH")
            message = (
                f"dataset {str(dataset)!r} is neither a folder nor a local Minari dataset id "
                f"(looked under MINARI_DATASETS_PATH={minari_home!r})"
            )
            if isinstance(dataset, str) and hub.is_repo_id(dataset):
                message = f"{message}, {hub.not_found(dataset)}"
            raise FileNotFoundError(message) from err
    if hasattr(dataset, "iterate_episodes"):
        return _episodes_from_minari(dataset)
    if isinstance(dataset, Mapping):
        return [dataset]
    if isinstance(dataset, Sequence):
        episodes = list(dataset)
        for i, episode in enumerate(episodes):
            if not isinstance(episode, Mapping):
                raise TypeError(
                    f"episode {i} must be a dict with 'observations' and 'actions', got a "
                    f"{type(episode).__name__}; e.g. {{'observations': obs, 'actions': actions}}"
                )
        return episodes
    raise TypeError(
        "dataset must be a minari.MinariDataset, a Minari dataset id or folder, or a list of "
        f"episode dicts with 'observations' and 'actions'; got {type(dataset).__name__}"
    )


def _as_array(value: Any, name: str) -> np.ndarray:
    """``np.asarray(value)``, with ragged rows reported as such (index = step of the episode)."""
    try:
        return np.asarray(value)
    except ValueError as err:  # numpy refuses ragged nested lists
        raise ValueError(
            f"{name} must be an array with one row per step (all rows of one length), got a "
            f"{type(value).__name__} numpy cannot stack ({err})"
        ) from None


class _Rows:
    """One key's rows, episode after episode. With ``capacity`` (the total a reader knows
    from its episode index) they are written into one array allocated once; without it they
    are gathered and concatenated at the end, when both copies are alive at once."""

    def __init__(self, capacity: int | None) -> None:
        self.capacity, self.filled = capacity, 0
        self.parts: list[np.ndarray] = []
        self.buffer: np.ndarray | None = None

    @property
    def row_shape(self) -> tuple[int, ...] | None:
        """The per-step shape of the rows so far (None before the first)."""
        first = self.buffer if self.buffer is not None else (self.parts or [None])[0]
        return None if first is None else first.shape[1:]

    def append(self, value: np.ndarray) -> None:
        if self.capacity is None:
            self.parts.append(value)
            return
        if self.buffer is None:
            self.buffer = np.empty((self.capacity, *value.shape[1:]), value.dtype)
        end = self.filled + len(value)
        if end > self.capacity:
            raise ValueError(
                f"the dataset's episode index counts {self.capacity} steps, its episodes hold more"
            )
        self.buffer[self.filled : end] = value
        self.filled = end

    def array(self) -> np.ndarray:
        if self.capacity is None:
            return np.concatenate(self.parts)
        return self.buffer[: self.filled]


@dataclass
class Demonstrations:
    """Episodes concatenated along time.

    Attributes:
        observations: key -> ``(N, *shape)`` array, one row per step (raw dtype); a camera
            read through a frame cache is an `agents.datasets.frame_store.FrameStore`, which
            gathers rows from disk as an array would.
        actions: ``(N, act_dim)`` float32.
        episode_ends: ``(E,)`` exclusive end row of each episode (cumulative lengths).
        info: What a LeRobot / robomimic / zarr source records (format, fps, keys).
        resized_from: The cameras resized on reading (``image_size``), by key: their
            per-step shape ``(H, W, C)`` in the dataset.
    """

    observations: dict[str, Any]
    actions: np.ndarray
    episode_ends: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)
    resized_from: dict[str, tuple[int, ...]] = field(default_factory=dict)

    @classmethod
    def from_dataset(
        cls,
        dataset: DatasetLike,
        min_length: int = 1,
        image_size: ImageSize | None = None,
        frame_cache: FrameCache | None = None,
    ) -> Demonstrations:
        """Read ``dataset``; a LeRobot / robomimic / zarr one drops episodes under
        ``min_length`` steps (`agents.datasets.DatasetSource.iter_episodes`) and gives
        ``info`` (its format, fps and keys), which a list or Minari dataset leaves empty.

        Args:
            dataset: See :data:`DatasetLike`.
            min_length: Episodes shorter than this are dropped (sources on disk).
            image_size: Resize camera frames as each episode is read
                (`agents.common.resize`); None keeps their size.
            frame_cache: Keep camera frames in this cache's frame stores instead of memory
                (`agents.datasets.frame_store`): built on the first read, reused after (the
                cameras not decoded at all). Needs a LeRobot / robomimic / zarr dataset.

        Raises:
            ValueError: If ``image_size`` names a key that is no camera, or ``frame_cache``
                is given for a dataset that is not on disk in one of those formats.
        """
        size = parse_image_size(image_size)
        dataset = _open_other_format(dataset)
        info = dict(getattr(dataset, "info", {}))
        capacity = None
        stored: dict[str, FrameStore] = {}
        writers: dict[str, FrameStoreWriter] = {}
        if frame_cache is not None and not hasattr(dataset, "iter_episodes"):
            raise ValueError(
                "a frame store is built from a LeRobot, robomimic or zarr dataset on disk (its "
                f"files key the cache); got a {type(dataset).__name__}, whose frames are in "
                "memory already"
            )
        try:
            if hasattr(dataset, "iter_episodes"):
                capacity = dataset.total_steps(min_length)
                check_image_keys(size, dataset.image_names)
                plans = frame_cache.stores_for(dataset, min_length, size) if frame_cache else {}
                for key, (path, shape) in plans.items():
                    store = frame_cache.open(path, capacity, shape)
                    if store is not None:
                        stored[key] = store
                    else:
                        writers[key] = frame_cache.writer(path, capacity, shape)
                episodes = dataset.iter_episodes(min_length, skip=set(stored), image_size=size)
            else:
                episodes = _resolve(dataset)
                if not episodes:
                    raise ValueError("the dataset holds no episodes")
            demos = cls._read(episodes, capacity, size, writers, info, str(dataset), set(stored))
        except BaseException:
            for writer in writers.values():
                writer.abort()
            raise
        order = list(getattr(dataset, "obs_shapes", demos.observations))
        observations = {**demos.observations, **stored}
        for key, writer in writers.items():
            observations[key] = writer.close()
        demos.observations = {k: observations[k] for k in order}
        if size is not None and hasattr(dataset, "obs_shapes"):
            shapes = dataset.obs_shapes
            demos.resized_from = {
                k: shapes[k] for k in dataset.image_names
                if resized_shape(size, k, shapes[k]) != shapes[k]
            }  # fmt: skip
        return demos

    @classmethod
    def _read(
        cls,
        episodes: Iterable[Mapping[str, Any]],
        capacity: int | None,
        size: ParsedImageSize | None,
        writers: Mapping[str, FrameStoreWriter],
        info: dict[str, Any],
        name: str,
        skipped: Collection[str] = (),
    ) -> Demonstrations:
        """Episodes -> concatenated arrays; the cameras of ``writers`` go to their frame
        stores (not in the result), every camera resized to ``size`` as it is read.
        ``name``: the dataset, for the message when no episode is left; ``skipped``: the
        cameras not read (their stores are complete)."""
        obs_parts: dict[str, _Rows] = {}
        act_parts: list[np.ndarray] = []
        lengths: list[int] = []
        resized_from: dict[str, tuple[int, ...]] = {}
        for i, episode in enumerate(episodes):
            missing = {"observations", "actions"} - set(episode)
            if missing:
                raise KeyError(f"episode {i} lacks {sorted(missing)}; it has {sorted(episode)}")
            actions = _as_array(episode["actions"], f"episode {i}: actions")
            check_values(f"episode {i}: actions", actions)
            actions = actions.astype(np.float32)
            if actions.ndim == 1:
                actions = actions[:, None]
            if actions.ndim != 2 or actions.shape[0] == 0:
                raise ValueError(
                    f"episode {i}: actions must be (T, act_dim) with T >= 1, got {actions.shape}"
                )
            steps = actions.shape[0]
            try:
                flat = flatten_obs(episode["observations"])
            except ValueError as err:
                raise ValueError(f"episode {i}: {err}") from None
            obs = {
                key: _as_array(value, f"episode {i}: observation {key!r}")
                for key, value in flat.items()
            }
            if i == 0:
                obs_parts = {key: _Rows(capacity) for key in obs if key not in writers}
                images = [k for k, v in obs.items() if is_image(v.shape[1:], v.dtype)]
                check_image_keys(size, [*images, *skipped])
            elif set(obs) != set(obs_parts) | set(writers):
                raise KeyError(
                    f"episode {i} has observation keys {sorted(obs)}, episode 0 has "
                    f"{sorted(set(obs_parts) | set(writers))}"
                )
            for key, value in obs.items():
                if value.ndim == 1:
                    value = value[:, None]
                if value.shape[0] not in (steps, steps + 1):
                    raise ValueError(
                        f"episode {i}: observation {key!r} has {value.shape[0]} rows for "
                        f"{steps} actions; expected {steps} or {steps + 1}"
                    )
                value = value[:steps]
                check_values(f"episode {i}: observation {key!r}", value)
                if size is not None and is_image(value.shape[1:], value.dtype):
                    target = resized_shape(size, key, value.shape[1:])
                    if target != value.shape[1:]:
                        resized_from.setdefault(key, value.shape[1:])
                        value = resize_frames(value, target[:2])
                if key in writers:
                    writers[key].append(value)
                    continue
                ref = obs_parts[key].row_shape
                if ref is not None and value.shape[1:] != ref:
                    raise ValueError(
                        f"episode {i}: observation {key!r} has per-step shape {value.shape[1:]},"
                        f" earlier episodes {ref}"
                    )
                obs_parts[key].append(value)
            if act_parts and actions.shape[1] != act_parts[0].shape[1]:
                raise ValueError(
                    f"episode {i}: action dim {actions.shape[1]}, earlier episodes "
                    f"{act_parts[0].shape[1]}"
                )
            act_parts.append(actions)
            lengths.append(steps)
        if not lengths:
            raise ValueError(f"the dataset holds no episodes: {name}")
        return cls(
            observations={k: v.array() for k, v in obs_parts.items()},
            actions=np.concatenate(act_parts),
            episode_ends=np.cumsum(lengths),
            info=info,
            resized_from=resized_from,
        )

    @property
    def obs_shapes(self) -> dict[str, tuple[int, ...]]:
        return {key: value.shape[1:] for key, value in self.observations.items()}

    @property
    def image_keys(self) -> list[str]:
        return [k for k, v in self.observations.items() if is_image(v.shape[1:], v.dtype)]

    @property
    def lowdim_keys(self) -> list[str]:
        images = set(self.image_keys)
        return [k for k in self.observations if k not in images]


def sequence_indices(
    episode_ends: np.ndarray, horizon: int, n_obs_steps: int, n_action_steps: int
) -> np.ndarray:
    """Row indices ``(n_samples, horizon)`` of every training window, padded at the edges."""
    starts = np.concatenate([[0], episode_ends[:-1]])
    rows = []
    offsets = np.arange(horizon) - current_row(n_obs_steps)
    for start, end in zip(starts, episode_ends, strict=True):
        length = end - start
        last_anchor = min(length - 1, length - horizon + n_action_steps + n_obs_steps - 2)
        anchors = np.arange(max(last_anchor, 0) + 1)
        rows.append(start + np.clip(anchors[:, None] + offsets[None, :], 0, length - 1))
    return np.concatenate(rows).astype(np.int64)


class WindowDataset:
    """Normalised (obs window, action chunk) samples over `Demonstrations`.

    ``batch(indices)`` returns ``obs``: key -> float32 ``(B, n_obs_steps, *shape)`` (images
    ``(B, n_obs_steps, C, H, W)`` in [-1, 1], low-dim min-max normalised) and ``actions``:
    float32 ``(B, horizon, act_dim)`` in [-1, 1].
    """

    def __init__(
        self,
        demos: Demonstrations,
        horizon: int,
        n_obs_steps: int,
        n_action_steps: int,
        obs_normalizers: dict[str, MinMaxNormalizer] | None = None,
        action_normalizer: MinMaxNormalizer | None = None,
    ) -> None:
        self.demos = demos
        self.horizon, self.n_obs_steps = horizon, n_obs_steps
        self.indices = sequence_indices(demos.episode_ends, horizon, n_obs_steps, n_action_steps)
        self.image_keys = demos.image_keys
        self.lowdim_keys = demos.lowdim_keys
        self.obs_normalizers = obs_normalizers or {
            k: MinMaxNormalizer.fit(demos.observations[k]) for k in self.lowdim_keys
        }
        self.action_normalizer = action_normalizer or MinMaxNormalizer.fit(demos.actions)
        self._lowdim = {
            k: self.obs_normalizers[k].normalize(demos.observations[k]) for k in self.lowdim_keys
        }
        self._actions = self.action_normalizer.normalize(demos.actions)

    def __len__(self) -> int:
        return len(self.indices)

    def obs_rows(self, samples: np.ndarray) -> np.ndarray:
        """``(B, n_obs_steps)`` buffer rows of the observation windows of ``samples``."""
        return self.indices[samples, : self.n_obs_steps]

    def batch(self, samples: np.ndarray) -> dict[str, Any]:
        rows = self.indices[samples]
        obs_rows = rows[:, : self.n_obs_steps]
        obs = {k: self._lowdim[k][obs_rows] for k in self.lowdim_keys}
        for key in self.image_keys:
            obs[key] = normalize_image(self.demos.observations[key][obs_rows])
        return {"obs": obs, "actions": self._actions[rows]}

    def lowdim_condition_features(self) -> np.ndarray:
        """Normalised low-dim observation windows, flattened: ``(n_samples, To * D)``."""
        obs_rows = self.indices[:, : self.n_obs_steps]
        parts = [self._lowdim[k][obs_rows].reshape(len(self), -1) for k in self.lowdim_keys]
        if not parts:
            return np.zeros((len(self), 0), dtype=np.float32)
        return np.concatenate(parts, axis=1)
