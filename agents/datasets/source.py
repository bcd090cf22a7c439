"""One entry point for every format: recognise it from the files, choose and rename keys.

>>> from agents.datasets import open_dataset
>>> source = open_dataset("pusht.zarr", obs_keys=["img=pixels", "state[:2]=agent_pos"])
>>> agent.learn(source, n_steps=1000)      # or agent.learn("lerobot/pusht") for the defaults

Recognised layouts: a LeRobot folder (``meta/info.json``), a Diffusion Policy replay buffer
(``data/`` and ``meta/episode_ends``, zarr v2 or v3, or ``*.zarr.zip``), a robomimic /
MimicGen HDF5 file (``data/demo_<i>``). Minari datasets are not handled here
(`agents.data` reads them). A name that is no path but a Hub repo id (``lerobot/pusht``) is
looked up where LeRobot and the Hugging Face hub cache keep downloads (`agents.datasets.hub`).

Every episode passes the same checks whatever its format: the keys exist (else the keys the
dataset has are listed), rows agree, values are finite (the episode and row are named), image
sizes agree across episodes, and episodes shorter than ``min_length`` steps are dropped with a
count (an error when none is left). Image observations come out ``(T, H, W, C)`` uint8 (float
images holding 0..255, as Diffusion Policy's push-T ``img``, are converted); low-dim ones
``(T, D)``: a per-step ``(9, 2)`` array becomes 18 values, after its slice.
"""

from __future__ import annotations

import warnings
from collections.abc import Collection, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from agents.common.observations import check_values
from agents.common.resize import ParsedImageSize, resize_frames, resized_shape
from agents.datasets import hub
from agents.datasets.keys import KeySpec, parse_key_spec, parse_key_specs
from agents.datasets.lerobot import LeRobotReader, is_lerobot
from agents.datasets.reader import FormatReader
from agents.datasets.robomimic import RobomimicReader, is_robomimic
from agents.datasets.selection import VAL_SEED, Selection
from agents.datasets.zarr_replay import ZarrReplayReader, is_zarr_replay

#: Format names `detect_format` returns.
FORMATS = ("lerobot", "zarr", "robomimic")


def resolve_path(dataset: str | Path) -> Path:
    """The file or folder ``dataset`` names: the path itself when it exists; else, for a
    string of the form of a Hub repo id, the first of `agents.datasets.hub.places` that holds
    a dataset in a layout read here; else the path as given (which does not exist)."""
    path = Path(dataset)
    if path.exists() or not (isinstance(dataset, str) and hub.is_repo_id(dataset)):
        return path
    return next((p for p in hub.places(dataset) if _layout(p) is not None), path)


def detect_format(path: str | Path) -> str | None:
    """The layout of ``path`` (a path or Hub repo id, see `resolve_path`): one of
    :data:`FORMATS`, or None (e.g. a Minari dataset, or nothing there)."""
    return _layout(resolve_path(path))


def _layout(path: Path) -> str | None:
    """The layout of the file or folder ``path`` (no lookup), or None."""
    if path.is_dir() and is_lerobot(path):
        return "lerobot"
    if is_zarr_replay(path):
        return "zarr"
    if is_robomimic(path):
        return "robomimic"
    return None


def open_reader(path: str | Path, filter_key: str | None = None) -> FormatReader:
    """The format reader of ``path`` (see `detect_format`).

    Raises:
        FileNotFoundError: If nothing is at ``path`` (for a Hub repo id: in none of the places
            looked, which the message lists).
        ValueError: If the layout is not recognised, or ``filter_key`` is given for a format
            without filters.
    """
    name, path = path, resolve_path(path)
    if not path.exists():
        if isinstance(name, str) and hub.is_repo_id(name):
            raise FileNotFoundError(
                f"dataset {name!r} is no file or folder here, {hub.not_found(name)}"
            )
        raise FileNotFoundError(f"dataset {str(path)!r} does not exist")
    kind = _layout(path)
    if kind is None:
        raise ValueError(
            f"{str(path)!r} is in no layout this library reads: expected a LeRobot folder "
            "(meta/info.json), a Diffusion Policy zarr (data/, meta/episode_ends), a robomimic "
            "HDF5 file (data/demo_<i>) or a Minari dataset"
        )
    if filter_key is not None and kind != "robomimic":
        raise ValueError(f"filter {filter_key!r}: only robomimic files have mask/<filter> lists")
    if kind == "lerobot":
        return LeRobotReader(path)
    if kind == "zarr":
        return ZarrReplayReader(path)
    return RobomimicReader(path, filter_key)


def open_dataset(
    path: str | Path,
    obs_keys: Sequence[str] | None = None,
    action_key: str | None = None,
    filter_key: str | None = None,
    episodes: str | Sequence[int] | None = None,
    split: str | None = None,
    val_ratio: float = 0.0,
    val_seed: int = VAL_SEED,
) -> DatasetSource:
    """Open a LeRobot, Diffusion Policy zarr or robomimic dataset for `learn`.

    Args:
        path: The dataset's folder or file, or a Hub repo id downloaded before
            (`resolve_path`).
        obs_keys: Key specs (`agents.datasets.keys`: ``"img=pixels"``, ``"state[:2]=agent_pos"``,
            ``"keypoint+state[:2]=obs"``); None takes the format's defaults: LeRobot's
            ``observation.*`` features (``observation.images.top`` -> ``images/top``),
            robomimic's ``obs/<key>`` (-> ``<key>``), every zarr ``data/<key>`` but ``action``.
        action_key: The actions' key spec (None: ``action``, or robomimic's ``actions``).
        filter_key: robomimic only: keep the demos listed in ``mask/<filter_key>``.
        episodes: Episode ids to read (``[0, 3]``, ``"0:40,45"``): LeRobot's
            ``episode_index``, robomimic's demo number, a zarr episode's position.
        split: A split the dataset names (LeRobot's ``info["splits"]``, robomimic's masks),
            or with ``val_ratio`` ``"train"`` / ``"val"`` of the hold-out.
        val_ratio: Hold out this fraction of the episodes chosen, as Diffusion Policy's
            ``get_val_mask`` picks them with ``val_seed``.

    See `agents.datasets.selection` for how these combine.
    """
    selection = Selection(episodes, split, val_ratio, val_seed)
    return DatasetSource(open_reader(path, filter_key), obs_keys, action_key, selection)


class DatasetSource:
    """Episodes of another ecosystem's dataset as `learn` takes them: ``{"observations":
    {name: (T, ...)}, "actions": (T, A)}``, read one episode at a time.

    Attributes:
        reader: The format reader.
        selection: The episodes read (`agents.datasets.selection`).
        obs_specs: The observation key specs applied.
        action_spec: The action key spec.
        info: What the agent records about its data: format, path, fps, keys, metadata.
    """

    def __init__(
        self,
        reader: FormatReader,
        obs_keys: Sequence[str] | None = None,
        action_key: str | None = None,
        selection: Selection | None = None,
    ) -> None:
        self.reader = reader
        self.selection = selection or Selection()
        #: Positions (into the reader's episodes) of those selected, in reading order.
        self._chosen = self.selection.positions(reader.episode_ids, reader.splits, self._where)
        if isinstance(obs_keys, str):
            obs_keys = [obs_keys]
        self.obs_specs = parse_key_specs(
            obs_keys if obs_keys is not None else reader.default_obs_keys()
        )
        if not self.obs_specs:
            raise ValueError(f"{self._where}: no observation keys chosen; {self.available_keys}")
        self.action_spec = parse_key_spec(action_key or reader.default_action_key)
        for spec in [*self.obs_specs, self.action_spec]:
            for key in spec.keys:
                if key not in reader.features:
                    raise KeyError(f"{self._where} has no key {key!r} (in {str(spec)!r}); "
                                   f"{self.available_keys}")  # fmt: skip
        for spec in self.obs_specs:
            if self._is_image(spec) and (len(spec.terms) > 1 or spec.terms[0].index is not None):
                raise ValueError(f"{str(spec)!r}: an image key cannot be sliced or joined")
        # Recorded as given (entry names, not their positions), then the names resolved.
        given = [str(s) for s in self.obs_specs], str(self.action_spec)
        self.obs_specs = [self._resolve(spec) for spec in self.obs_specs]
        self.action_spec = self._resolve(self.action_spec)
        self.info: dict[str, Any] = {
            "format": reader.format,
            "path": str(reader.path),
            "fps": reader.fps,
            "obs_keys": given[0],
            "action_key": given[1],
            "episodes": len(self._chosen),
            "selection": str(self.selection),
            "metadata": reader.metadata,
        }

    @property
    def options(self) -> dict[str, Any]:
        """`open_dataset`'s keyword arguments that reopen this source as it is."""
        return {
            "obs_keys": self.info["obs_keys"],
            "action_key": self.info["action_key"],
            "filter_key": self.reader.metadata.get("filter"),
            "episodes": self.selection.episodes,
            "split": self.selection.split,
            "val_ratio": self.selection.val_ratio,
            "val_seed": self.selection.val_seed,
        }

    def _resolve(self, spec: KeySpec) -> KeySpec:
        """``spec`` with entry names (``state[x,y]``) replaced by their positions."""
        features = self.reader.features
        terms = tuple(t.resolve(features[t.key].names, self._where) for t in spec.terms)
        return KeySpec(spec.name, terms)

    @property
    def _where(self) -> str:
        return f"{str(self.reader.path)!r} ({self.reader.format})"

    @property
    def available_keys(self) -> str:
        listed = ", ".join(
            f"{k} {list(f.shape)} {f.kind if f.kind != 'array' else f.dtype}"
            for k, f in self.reader.features.items()
        )
        return f"its keys: {listed}"

    def _is_image(self, spec: KeySpec) -> bool:
        feature = self.reader.features[spec.terms[0].key]
        return feature.kind in ("video", "image")

    def __len__(self) -> int:
        return len(self._chosen)

    @property
    def episode_ids(self) -> list[int]:
        """The ids of the episodes selected, in reading order (`agents.datasets.selection`)."""
        ids = self.reader.episode_ids
        return [ids[i] for i in self._chosen]

    def __repr__(self) -> str:
        return (f"DatasetSource({self._where}, {len(self)} episodes, obs "
                f"{self.info['obs_keys']}, action {self.info['action_key']!r})")  # fmt: skip

    def __str__(self) -> str:
        return str(self.reader.path)

    @property
    def obs_shapes(self) -> dict[str, tuple[int, ...]]:
        """Per-step shape of each observation (images ``(H, W, C)``), from the metadata."""
        shapes = {}
        for spec in self.obs_specs:
            if self._is_image(spec):
                shapes[spec.name] = self.reader.features[spec.terms[0].key].shape
            else:
                shapes[spec.name] = (self._width(spec),)
        return shapes

    @property
    def action_dim(self) -> int:
        return self._width(self.action_spec)

    def _width(self, spec: KeySpec) -> int:
        total = 0
        for term in spec.terms:
            shape = self.reader.features[term.key].shape
            probe = term.take(np.zeros((1, *shape)))
            total += int(np.prod(probe.shape[1:]))
        return total

    def total_steps(self, min_length: int = 1) -> int:
        """Steps of the episodes `iter_episodes` keeps, from the index (nothing decoded): so
        `agents.data.Demonstrations` allocates each key's array once."""
        lengths = self.reader.episode_lengths
        return sum(lengths[i] for i in self._chosen if lengths[i] >= min_length)

    @property
    def image_names(self) -> list[str]:
        """The observation names that are camera frames, in `obs_shapes`' order."""
        return [spec.name for spec in self.obs_specs if self._is_image(spec)]

    def episode(
        self, index: int, skip: Collection[str] = (), image_size: ParsedImageSize | None = None
    ) -> dict[str, Any]:
        """The ``index``-th episode selected: ``{"observations": {name: array}, "actions":
        (T, A) float32}``; the observations named in ``skip`` are not read, the cameras are
        resized to ``image_size`` (`agents.common.resize`; LeRobot's as they are decoded)."""
        position = self._chosen[index]
        name = self.reader.episode_names[position]
        obs_specs = [spec for spec in self.obs_specs if spec.name not in skip]
        specs = [*obs_specs, self.action_spec]
        shapes = self.obs_shapes
        sizes = {
            spec.terms[0].key: resized_shape(image_size, spec.name, shapes[spec.name])[:2]
            for spec in obs_specs
            if self._is_image(spec) and image_size is not None
        }
        raw = self.reader.read(position, sorted({k for s in specs for k in s.keys}), sizes)
        obs = {spec.name: self._build(spec, raw, name, sizes) for spec in obs_specs}
        actions = self._build(self.action_spec, raw, name).astype(np.float32)
        rows = {"actions": len(actions), **{k: len(v) for k, v in obs.items()}}
        if len(set(rows.values())) > 1:
            raise ValueError(f"{self._where} {name}: keys have different row counts {rows}")
        return {"observations": obs, "actions": actions}

    def _build(
        self,
        spec: KeySpec,
        raw: dict[str, np.ndarray],
        name: str,
        sizes: Mapping[str, tuple[int, int]] | None = None,
    ) -> np.ndarray:
        where = f"{self._where} {name}: {spec.name!r}"
        if spec is not self.action_spec and self._is_image(spec):
            key = spec.terms[0].key
            frames = _as_uint8_image(raw[key], where)
            size = (sizes or {}).get(key)
            return frames if size is None else resize_frames(frames, size)
        parts = []
        for term in spec.terms:
            value = term.take(np.asarray(raw[term.key]))
            parts.append(value.reshape(len(value), -1))
        value = np.concatenate(parts, axis=1) if len(parts) > 1 else parts[0]
        check_values(where, value)
        return value

    def iter_episodes(
        self,
        min_length: int = 1,
        skip: Collection[str] = (),
        image_size: ParsedImageSize | None = None,
    ) -> Iterator[dict[str, Any]]:
        """Episodes in order, one read at a time; those under ``min_length`` steps dropped;
        the observations named in ``skip`` not read (`agents.data` skips the cameras whose
        frames are in a frame store already); cameras resized to ``image_size``.

        Raises:
            ValueError: If every episode is shorter than ``min_length``, or images of one key
                differ in size between episodes (naming both).
        """
        first_shapes: dict[str, tuple[str, tuple[int, ...]]] = {}
        dropped = kept = 0
        names = [self.reader.episode_names[i] for i in self._chosen]
        for index, name in enumerate(names):
            episode = self.episode(index, skip, image_size)
            for key, value in episode["observations"].items():
                if value.dtype != np.uint8 or value.ndim != 4:
                    continue
                seen = first_shapes.setdefault(key, (name, value.shape[1:]))
                if seen[1] != value.shape[1:]:
                    raise ValueError(
                        f"{self._where}: mixed image sizes in {key!r}: {name} is "
                        f"{_size(value.shape[1:])}, {seen[0]} is {_size(seen[1])}; resize every "
                        "episode's images to one size"
                    )
            if len(episode["actions"]) < min_length:
                dropped += 1
                continue
            kept += 1
            yield episode
        if dropped and not kept:
            raise ValueError(
                f"{self._where}: all {dropped} episodes are shorter than {min_length} steps (the "
                "chunk horizon); lower horizon or use longer episodes"
            )
        if dropped:
            warnings.warn(
                f"{self._where}: dropped {dropped} of {len(names)} episodes shorter than "
                f"{min_length} steps (the chunk horizon)",
                stacklevel=2,
            )


def _size(shape: tuple[int, ...]) -> str:
    return "x".join(str(n) for n in shape)


def _as_uint8_image(value: np.ndarray, where: str) -> np.ndarray:
    """``(T, H, W, C)`` uint8; float images must hold whole numbers in 0..255."""
    value = np.asarray(value)
    if value.dtype == np.uint8:
        return value
    check_values(where, value)
    if value.size and (value.min() < 0 or value.max() > 255):
        raise ValueError(
            f"{where}: image values must lie in 0..255 to become uint8 pixels, got "
            f"{value.min():.3g} .. {value.max():.3g}"
        )
    return np.rint(value).astype(np.uint8)
