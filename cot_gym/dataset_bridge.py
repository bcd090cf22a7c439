"""Users' own demos (LeRobot, robomimic, Diffusion Policy zarr) for a task of this library.

`open_for_task` opens a dataset with `agents.datasets.open_dataset` and checks it against the
task's env before any training: the observation keys and per-step shapes the agent will
learn must be those the env gives at evaluation, and the action dimension its action space's.
When no ``--obs-keys`` are given it maps the keys as the ecosystem's push-T datasets name them:

- LeRobot (the Hub's ``lerobot/pusht`` and folders of ``cot-gym export-dataset``): the one
  image feature to the env's image key, ``observation.state`` to its low-dim key.
- Diffusion Policy's push-T zarr: ``img``, ``state`` (agent xy, block xy, angle) and
  ``keypoint`` to the obs modes, as Diffusion Policy's own configs read them
  (:data:`PUSHT_ZARR_KEYS`).
"""

from __future__ import annotations

import argparse
import warnings
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the CLI imports this module: torch loads only when a dataset is read
    from agents.datasets import DatasetSource

#: push-T obs mode -> the key specs of Diffusion Policy's push-T zarr that give it.
PUSHT_ZARR_KEYS = {
    "state": ["state=obs"],
    "keypoints": ["keypoint+state[:2]=obs"],  # DP's low-dim input: 9 keypoints, agent xy
    "pixels": ["img=obs"],
    "pixels_agent_pos": ["img=pixels", "state[:2]=agent_pos"],
}


def add_dataset_options(parser: argparse.ArgumentParser) -> None:
    """``--obs-keys``, ``--action-key``, ``--filter`` and the episode selection
    (``--dataset-episodes``, ``--split``, ``--val-ratio``, ``--val-seed``) of ``cot-gym train``."""
    parser.add_argument(
        "--obs-keys",
        nargs="+",
        default=None,
        metavar="SPEC",
        help="with a LeRobot / robomimic / zarr --dataset: which stored keys become which "
        "observation, SOURCE[=NAME] with slices and joins, e.g. img=pixels "
        "'state[:2]=agent_pos' or 'keypoint+state[:2]=obs' (default: the task's mapping for "
        "push-T datasets, else the format's own keys)",
    )
    parser.add_argument(
        "--action-key",
        default=None,
        metavar="SPEC",
        help="the actions' key spec (default: action, or actions for robomimic)",
    )
    parser.add_argument(
        "--filter",
        dest="filter_key",
        default=None,
        help="robomimic only: train on the demos of mask/<FILTER>, e.g. train",
    )
    # --episodes already counts the expert episodes to collect; these read a subset.
    parser.add_argument(
        "--dataset-episodes",
        dest="dataset_episodes",
        default=None,
        metavar="IDS",
        help="with a LeRobot / robomimic / zarr --dataset: the episode ids to train on, ids "
        "and start:stop ranges, e.g. 0:40 or 0,3,7 (LeRobot's episode_index, robomimic's "
        "demo number, a zarr episode's position)",
    )
    parser.add_argument(
        "--split",
        default=None,
        help="a split the dataset names (LeRobot's info.json splits, robomimic's masks), or "
        "train / val of --val-ratio's hold-out",
    )
    parser.add_argument(
        "--val-ratio",
        type=float,
        default=0.0,
        help="hold out this fraction of the episodes as Diffusion Policy's val_ratio does; "
        "--split train trains on the rest (default: 0, none held out)",
    )
    parser.add_argument(
        "--val-seed",
        type=int,
        default=42,
        help="seed of --val-ratio's choice (default: 42, Diffusion Policy's)",
    )


class _ImageSize(argparse.Action):
    """``--image-size H W``, ``HxW`` or ``N`` (square) -> ``(H, W)``."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: Any, option_string: str | None = None) -> None:  # fmt: skip
        parts = [p for value in values for p in value.lower().split("x")]
        try:
            numbers = [int(p) for p in parts]
        except ValueError:
            numbers = []
        if len(numbers) == 1:
            numbers *= 2
        if len(numbers) != 2 or min(numbers) < 1:
            parser.error(f"{option_string}: expected H W, HxW or one size N (ints >= 1), got "
                         f"{' '.join(values)!r}")  # fmt: skip
        setattr(namespace, self.dest, tuple(numbers))


def add_frame_options(parser: argparse.ArgumentParser) -> None:
    """``--image-size`` and ``--frame-store`` of ``cot-gym train`` (`agents.config.TrainConfig`'s
    ``image_size`` and ``frame_store``)."""
    parser.add_argument(
        "--image-size",
        nargs="+",
        action=_ImageSize,
        default=None,
        metavar="SIZE",
        help="resize every camera's frames to H W (or HxW, or N for NxN) as they are read, "
        "with Pillow's antialiased bilinear filter; evaluation resizes the env's frames of the "
        "dataset's size the same way (default: as stored)",
    )
    parser.add_argument(
        "--frame-store",
        nargs="?",
        const=True,
        default=False,
        metavar="DIR",
        help="with a LeRobot / robomimic / zarr --dataset: keep the camera frames in a uint8 "
        "cache file (.npy) on disk, written once per dataset, camera and size, and read per "
        "batch; DIR is its folder (default folder: $COT_GYM_CACHE/frames, else "
        "~/.cache/cot-gym/frames; default: frames in memory)",
    )


def dataset_options_given(args: argparse.Namespace) -> bool:
    """Whether any of `add_dataset_options`' options differs from its default."""
    chosen = (args.obs_keys, args.action_key, args.filter_key, args.dataset_episodes, args.split)
    return any(value is not None for value in chosen) or args.val_ratio != 0.0


def selection_options(args: argparse.Namespace) -> dict[str, Any]:
    """`open_dataset`'s episode-selection keywords from `add_dataset_options`' arguments."""
    return {"episodes": args.dataset_episodes, "split": args.split,
            "val_ratio": args.val_ratio, "val_seed": args.val_seed}  # fmt: skip


def is_other_format(dataset: Any) -> bool:
    """Whether ``dataset`` is a path to a LeRobot, robomimic or zarr dataset."""
    from agents.datasets import detect_format

    return isinstance(dataset, str) and detect_format(dataset) is not None


def _env_keys(space: Any) -> tuple[dict[str, tuple[int, ...]], list[str], list[str]]:
    """The env's per-step shapes by flat key, its image keys and its low-dim keys."""
    from agents.common.observations import flatten_space, is_image

    boxes = flatten_space(space)
    shapes = {k: tuple(b.shape) for k, b in boxes.items()}
    images = [k for k, b in boxes.items() if is_image(b.shape, b.dtype)]
    return shapes, images, [k for k in boxes if k not in images]


def default_obs_keys(
    path: str, task: str, obs_mode: str, observation_space: Any
) -> list[str] | None:
    """The key specs mapping ``path``'s push-T-style keys onto the env's; None: none known."""
    from agents.datasets import detect_format, open_dataset

    kind = detect_format(path)
    if kind == "zarr" and task == "pusht":
        return PUSHT_ZARR_KEYS.get(obs_mode)
    if kind != "lerobot":
        return None
    source = open_dataset(path)
    features = source.reader.features
    stored_images = [k for k, f in features.items()
                     if k.startswith("observation.") and f.kind in ("video", "image")]  # fmt: skip
    _, images, lowdim = _env_keys(observation_space)
    specs = []
    if images:
        if len(images) != 1 or len(stored_images) != 1:
            return None
        specs.append(f"{stored_images[0]}={images[0]}")
    if lowdim:
        if len(lowdim) != 1 or "observation.state" not in features:
            return None
        specs.append(f"observation.state={lowdim[0]}")
    return specs


def open_for_task(
    path: str,
    task: str,
    obs_mode: str,
    observation_space: Any,
    action_space: Any,
    obs_keys: Sequence[str] | None = None,
    action_key: str | None = None,
    filter_key: str | None = None,
    env_fps: float | None = None,
    selection: dict[str, Any] | None = None,
    image_size: tuple[int, int] | None = None,
) -> DatasetSource:
    """``path`` opened with the keys the task's env needs, checked against its spaces;
    ``selection``: `open_dataset`'s episode-selection keywords; ``image_size``: the size
    cameras are resized to (the env must give that size or the dataset's).

    Raises:
        ValueError: If the mapped observations' keys or shapes differ from the env's, or
            the action dimension from its action space's (each naming both sides).
    """
    from agents.common.resize import resized_shape
    from agents.datasets import open_dataset

    chosen = obs_keys or default_obs_keys(path, task, obs_mode, observation_space)
    source = open_dataset(path, obs_keys=chosen, action_key=action_key, filter_key=filter_key,
                          **(selection or {}))  # fmt: skip
    env_shapes, _, _ = _env_keys(observation_space)
    shapes = dict(source.obs_shapes)
    for key in source.image_names:
        trained = resized_shape(image_size, key, shapes[key])
        shapes[key] = shapes[key] if env_shapes.get(key) == shapes[key] else trained
    if shapes != env_shapes:
        raise ValueError(
            f"{path}: the observations {shapes} (keys {source.info['obs_keys']}"
            f"{', resized' if image_size else ''}) are "
            f"not those {task} ({obs_mode}) observes, {env_shapes}; map the dataset's keys onto "
            f"them with --obs-keys SOURCE=NAME ({source.available_keys})"
        )
    if source.action_dim != action_space.shape[-1]:
        raise ValueError(
            f"{path}: actions ({source.info['action_key']}) have dim {source.action_dim}, the "
            f"action space of {task} has dim {action_space.shape[-1]}; pick or slice the action "
            "key with --action-key"
        )
    fps = source.info["fps"]
    if fps is not None and env_fps is not None and abs(fps - env_fps) > 1e-6:
        warnings.warn(
            f"{path} was recorded at {fps:g} fps, {task} steps at {env_fps:g} Hz: a policy "
            "trained on it acts at the wrong rate",
            stacklevel=2,
        )
    return source
