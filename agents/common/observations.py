"""Observation handling, the one place for it: flattening, space checks, windows, normalising.

An observation (a Box array or nested dicts of them) is handled as a flat dict ``key ->
array``, nested keys joined with ``/`` and a plain array stored under :data:`DEFAULT_OBS_KEY`.
Like SB3's ``preprocess_obs``/``obs_as_tensor``, `check_obs` validates and batches what
``predict`` receives and `normalize_obs` turns it into the network's tensors.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from agents.common.normalize import MinMaxNormalizer, normalize_image

#: The key a plain (non-dict) observation is stored under.
DEFAULT_OBS_KEY = "obs"

ObsShapes = dict[str, tuple[int, ...]]

#: The largest magnitude the float32 networks and normalisers can hold.
FLOAT32_MAX = float(np.finfo(np.float32).max)


def is_image(shape: tuple[int, ...], dtype: np.dtype) -> bool:
    """An observation is an image when it is uint8 and shaped (H, W, C) with C in {1, 3, 4}."""
    return np.dtype(dtype) == np.uint8 and len(shape) == 3 and shape[-1] in (1, 3, 4)


def flatten_obs(obs: Any, prefix: str = "") -> dict[str, np.ndarray]:
    """Nested dicts of arrays -> one flat dict, keys joined with '/'.

    Raises:
        ValueError: For a list (or tuple) of dicts, e.g. one per step or per env: they must
            be stacked into one dict of arrays first.
    """
    if isinstance(obs, (list, tuple)) and obs and isinstance(obs[0], Mapping):
        raise ValueError(
            f"observations must be an array or a dict of arrays, got a {type(obs).__name__} of "
            f"{len(obs)} dicts; stack them into one dict, e.g. "
            "{key: np.stack([o[key] for o in observations])}"
        )
    if isinstance(obs, Mapping):
        flat: dict[str, np.ndarray] = {}
        for key, value in obs.items():
            flat.update(flatten_obs(value, f"{prefix}{key}/"))
        return flat
    return {prefix.rstrip("/") or DEFAULT_OBS_KEY: np.asarray(obs)}


def flatten_space(space: gym.Space, prefix: str = "") -> dict[str, gym.spaces.Box]:
    """A Box or nested Dict of Boxes -> flat ``key -> Box``, keys as in `flatten_obs`."""
    if isinstance(space, gym.spaces.Dict):
        flat: dict[str, gym.spaces.Box] = {}
        for key, sub in space.spaces.items():
            flat.update(flatten_space(sub, f"{prefix}{key}/"))
        return flat
    if not isinstance(space, gym.spaces.Box):
        raise TypeError(f"observation spaces must be Box or Dict of Box, got {space}")
    return {prefix.rstrip("/") or DEFAULT_OBS_KEY: space}


def step_obs_spaces(space: gym.Space, n_obs_steps: int | None) -> dict[str, gym.spaces.Box]:
    """Per-step spaces by flat key; with ``n_obs_steps``, ``space`` holds windows of that many
    frames (a chunk env's), whose leading axis is dropped."""
    spaces = flatten_space(space)
    if n_obs_steps is None:
        return spaces
    out = {}
    for key, box in spaces.items():
        if box.shape[:1] != (n_obs_steps,):
            raise ValueError(
                f"a chunk env's observation {key!r} must be a window of n_obs_steps="
                f"{n_obs_steps} frames, got shape {box.shape}"
            )
        out[key] = gym.spaces.Box(box.low[0], box.high[0], dtype=box.dtype)
    return out


def check_values(name: str, value: np.ndarray, rows: str = "row") -> None:
    """Raise unless ``value`` is a numeric array whose entries fit float32 (uint8 passes).

    Args:
        name: What ``value`` is, for the message (e.g. ``"observation 'obs'"``).
        value: The array; the message names the first bad entry along its leading axis.
        rows: What that axis counts, for the message (``"row"`` of an episode, ``"env"``).
    """
    if value.dtype == np.uint8:
        return
    if value.dtype.kind not in "biuf":
        if value.dtype.kind in "US":
            given = f"strings (dtype {value.dtype})"
        elif value.size and isinstance(value.flat[0], Mapping):
            given = "a list of per-step dicts (give one dict of per-key arrays instead)"
        else:
            given = f"dtype {value.dtype} (rows of unequal length?)"
        raise ValueError(f"{name} must be a numeric array, got {given}")
    if value.dtype.kind == "f" and value.size:
        bad = ~np.isfinite(value)
        if value.dtype.itemsize > 4:
            # Finite float64 beyond float32's range becomes inf in the float32 normalisers.
            bad |= np.abs(value) > FLOAT32_MAX
        if bad.any():
            index = tuple(int(i) for i in np.argwhere(bad)[0])
            where = f" at {rows} {index[0]}" if index else ""
            where += f" (index {index})" if len(index) > 1 else ""
            raise ValueError(
                f"{name} must be finite (no NaN or inf) and within float32's range "
                f"(|x| <= {FLOAT32_MAX:.3g}), got {value[index].item()}{where}"
            )


def check_obs(
    observation: Any, obs_shapes: ObsShapes, window: int | None
) -> tuple[dict[str, np.ndarray], bool]:
    """Flatten to ``key -> array`` with a batch axis; raise on unknown keys, shapes or NaN.

    Args:
        observation: One observation or a batch (``(n_envs, ...)``), array or dict of arrays.
        obs_shapes: The per-step shape of every key the agent was trained on.
        window: ``n_obs_steps`` when the input holds observation windows (a chunk env's),
            None for single steps.

    Returns:
        The flat batched observation and whether the input was batched.
    """
    obs = flatten_obs(observation)
    if set(obs) != set(obs_shapes):
        raise KeyError(f"observation has keys {sorted(obs)}, expected {sorted(obs_shapes)}")
    lead = () if window is None else (window,)
    batched = None
    for key, value in obs.items():
        expected = lead + tuple(obs_shapes[key])
        if value.shape == expected:
            is_batched = False
        elif value.shape[1:] == expected:
            is_batched = True
        else:
            hint = " (if the env is wrapped in ActionChunk, call agent.set_env(env) first)"
            raise ValueError(
                f"observation {key!r} has shape {value.shape}; expected {expected} or "
                f"(n_envs, {', '.join(map(str, expected))}){hint if window is None else ''}"
            )
        if batched is not None and batched != is_batched:
            raise ValueError("observation keys disagree on whether the input is batched")
        batched = is_batched
        if batched and value.shape[0] == 0:
            raise ValueError(
                f"observation {key!r} is a batch of 0 observations, shape {value.shape}; "
                "expected at least one"
            )
    if not batched:
        obs = {k: v[None] for k, v in obs.items()}
    for key, value in obs.items():
        check_values(f"observation {key!r}", value, rows="env")
    return obs, bool(batched)


def normalize_obs(
    obs: Mapping[str, np.ndarray],
    normalizers: Mapping[str, MinMaxNormalizer],
    image_keys: list[str],
    device: torch.device,
) -> dict[str, torch.Tensor]:
    """Images to [-1, 1] ``(..., C, H, W)``, low-dim keys min-max normalised, as tensors."""
    return {
        key: torch.as_tensor(
            normalize_image(value) if key in image_keys else normalizers[key].normalize(value),
            device=device,
        )
        for key, value in obs.items()
    }


def stack_frames(frames: list[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """A window of flat observations -> ``key -> (len(frames), *shape)``."""
    return {key: np.stack([frame[key] for frame in frames]) for key in frames[0]}
