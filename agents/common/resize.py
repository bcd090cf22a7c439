"""Camera frames resized as they are read (``image_size``), the same way at training and predict.

``image_size`` is one int (square frames), one ``(H, W)`` for every camera, or a dict of
camera key -> int or ``(H, W)`` (cameras it leaves out keep their size). Frames are resized
with Pillow's antialiased bilinear filter (``Image.resize(..., Image.BILINEAR)``: for a
downscale its kernel widens by the scale, so it averages every source pixel, as an area
filter does, instead of sampling a few).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

#: What ``image_size`` accepts, as described in the module docstring.
ImageSize = int | tuple[int, int] | Mapping[str, int | tuple[int, int]]
#: ``image_size`` after `parse_image_size`: one ``(H, W)``, or one per camera key.
ParsedImageSize = tuple[int, int] | dict[str, tuple[int, int]]

#: Channel counts Pillow holds as uint8 images (L, RGB, RGBA).
_CHANNELS = (1, 3, 4)


def _pair(value: Any, name: str) -> tuple[int, int]:
    """An int or an ``(H, W)`` pair of ints >= 1 -> ``(H, W)``."""
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        value = (value, value)
    if (
        isinstance(value, (tuple, list))
        and len(value) == 2
        and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in value)
        and min(value) >= 1
    ):
        return int(value[0]), int(value[1])
    raise ValueError(f"{name} must be an int >= 1 or a pair (H, W) of ints >= 1, got {value!r}")


def parse_image_size(value: ImageSize | None) -> ParsedImageSize | None:
    """``image_size`` as `resized_shape` reads it; None stays None (no resizing).

    Raises:
        ValueError: If it is none of the forms above (naming what was given).
    """
    if value is None:
        return None
    if isinstance(value, Mapping):
        if not value:
            raise ValueError("image_size must name at least one camera key, got {}")
        return {str(key): _pair(size, f"image_size[{key!r}]") for key, size in value.items()}
    return _pair(value, "image_size")


def resized_shape(
    image_size: ParsedImageSize | None, key: str, shape: tuple[int, ...]
) -> tuple[int, ...]:
    """Camera ``key``'s per-step shape ``(H, W, C)`` after resizing (``shape`` if it is not
    resized)."""
    size = image_size.get(key) if isinstance(image_size, dict) else image_size
    return shape if size is None else (*size, shape[-1])


def check_image_keys(image_size: ParsedImageSize | None, image_keys: list[str]) -> None:
    """Raise unless every camera a per-camera ``image_size`` names is one of ``image_keys``."""
    if not isinstance(image_size, dict):
        return
    unknown = sorted(set(image_size) - set(image_keys))
    if unknown:
        raise ValueError(
            f"image_size names {unknown}, which are not camera keys of the data; its camera "
            f"keys: {sorted(image_keys)}"
        )


def resize_frames(frames: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """uint8 frames ``(..., H, W, C)`` -> ``(..., h, w, C)`` at ``size = (h, w)``.

    Pillow's antialiased bilinear filter, frame by frame; frames already at ``size`` are
    returned as they are (no copy).

    Raises:
        ValueError: If ``frames`` are not uint8 ``(..., H, W, C)`` with C in 1, 3, 4.
    """
    from PIL import Image

    frames = np.asarray(frames)
    if frames.dtype != np.uint8 or frames.ndim < 3 or frames.shape[-1] not in _CHANNELS:
        raise ValueError(
            f"frames to resize must be uint8 (..., H, W, C) with C in 1, 3, 4; got "
            f"{frames.dtype} {frames.shape}"
        )
    height, width, channels = frames.shape[-3:]
    if (height, width) == tuple(size):
        return frames
    flat = frames.reshape(-1, height, width, channels)
    out = np.empty((len(flat), *size, channels), np.uint8)
    for i, frame in enumerate(flat):
        image = Image.fromarray(frame[..., 0] if channels == 1 else frame)
        resized = np.asarray(image.resize((size[1], size[0]), Image.Resampling.BILINEAR))
        out[i] = resized.reshape(*size, channels)
    return out.reshape(*frames.shape[:-3], *size, channels)


def resize_observation(
    obs: dict[str, np.ndarray],
    trained: Mapping[str, tuple[int, ...]],
    source: Mapping[str, tuple[int, ...]],
) -> dict[str, np.ndarray]:
    """Predict-time frames at the dataset's size resized to the size the agent trained on.

    Args:
        obs: Flat observation (``key -> (..., H, W, C)``); other keys pass untouched.
        trained: The per-step shapes the agent trained on (``agent.obs_shapes``).
        source: The cameras that were resized, by key: their shape in the dataset.

    Raises:
        ValueError: If a resized camera's frames are neither of the two sizes, naming both.
    """
    out = dict(obs)
    for key, original in source.items():
        value = obs.get(key)
        if value is None:
            continue  # check_obs reports the missing key
        target = tuple(trained[key])
        if value.shape[-3:] == target:
            continue
        if value.shape[-3:] != tuple(original):
            raise ValueError(
                f"observation {key!r} has frames of shape {value.shape[-3:]}; the agent was "
                f"trained on {target} frames resized from the dataset's {tuple(original)}: "
                "give frames of either shape"
            )
        out[key] = resize_frames(value, target[:2])
    return out
