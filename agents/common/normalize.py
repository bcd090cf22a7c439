"""Per-dimension min-max normalisation to [-1, 1], fitted once on the training set."""

from __future__ import annotations

import numpy as np
import torch

#: Dimensions whose range is below this are constant in the data: they are only centred.
MIN_RANGE = 1e-4


class MinMaxNormalizer:
    """Affine map ``y = (x - offset) * scale`` sending each feature's [min, max] to [-1, 1].

    Features are the trailing dimensions of the fitted array (``x`` of shape ``(N, *shape)``
    gives per-element statistics of ``shape``). A feature whose range is below ``MIN_RANGE``
    is mapped to 0 at its mean (scale 1), so constant inputs neither blow up nor get lost.

    Args:
        offset: Per-feature centre, finite.
        scale: Per-feature factor, finite and non-zero (its inverse unnormalises).

    Raises:
        ValueError: If the shapes differ, an offset is not finite or a scale is 0 or not
            finite in float32 (e.g. an edited archive, or data spanning more than float32).
    """

    def __init__(self, offset: np.ndarray, scale: np.ndarray) -> None:
        with np.errstate(over="ignore"):
            self.offset = np.asarray(offset, dtype=np.float32)
            self.scale = np.asarray(scale, dtype=np.float32)
        if self.offset.shape != self.scale.shape:
            raise ValueError(f"offset {self.offset.shape} and scale {self.scale.shape} differ")
        _check_entries("normaliser offset must be finite", self.offset, np.isfinite(self.offset))
        _check_entries(
            "normaliser scale must be finite and non-zero",
            self.scale,
            np.isfinite(self.scale) & (self.scale != 0),
        )

    @classmethod
    def fit(cls, x: np.ndarray) -> MinMaxNormalizer:
        """Fit on ``x`` of shape ``(N, *shape)``, N >= 1, all values finite."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim < 1 or x.shape[0] == 0:
            raise ValueError(f"cannot fit a normaliser on an empty array of shape {x.shape}")
        lo, hi = x.min(axis=0), x.max(axis=0)
        span = hi - lo
        constant = span < MIN_RANGE
        scale = np.where(constant, 1.0, 2.0 / np.where(constant, 1.0, span))
        offset = np.where(constant, x.mean(axis=0), (hi + lo) / 2.0)
        return cls(offset, scale)

    @property
    def shape(self) -> tuple[int, ...]:
        return self.offset.shape

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return ((np.asarray(x, dtype=np.float32) - self.offset) * self.scale).astype(np.float32)

    def unnormalize(self, y: np.ndarray) -> np.ndarray:
        return (np.asarray(y, dtype=np.float32) / self.scale + self.offset).astype(np.float32)

    def unnormalize_torch(self, y: torch.Tensor) -> torch.Tensor:
        scale = torch.as_tensor(self.scale, device=y.device)
        offset = torch.as_tensor(self.offset, device=y.device)
        return y / scale + offset

    def state_dict(self) -> dict[str, list]:
        return {"offset": self.offset.tolist(), "scale": self.scale.tolist()}

    @classmethod
    def from_state_dict(cls, state: dict[str, list]) -> MinMaxNormalizer:
        return cls(np.asarray(state["offset"]), np.asarray(state["scale"]))


def _check_entries(requirement: str, values: np.ndarray, ok: np.ndarray) -> None:
    """Raise ``"<requirement> in float32, got <value> at index <i>"`` unless ``ok`` holds."""
    if not ok.all():
        index = tuple(int(i) for i in np.argwhere(~ok)[0])
        raise ValueError(f"{requirement} in float32, got {values[index].item()} at index {index}")


def normalize_image(images: np.ndarray) -> np.ndarray:
    """uint8 images ``(..., H, W, C)`` -> float32 ``(..., C, H, W)`` in [-1, 1]."""
    # order="C": a contiguous CHW copy (flattening it, or handing it to torch, copies nothing
    # more); then in place: one float copy of the batch, not three (it may be many frames).
    x = np.moveaxis(np.asarray(images), -1, -3).astype(np.float32, order="C")
    x *= 2.0 / 255.0
    x -= 1.0
    return x
