"""Exponential moving average of the network weights, with Diffusion Policy's warm-up."""

from __future__ import annotations

import copy

import torch
from torch import nn


class EMA:
    """Keeps ``averaged = decay * averaged + (1 - decay) * model`` after every update.

    ``decay = min(max_decay, 1 - (1 + step / inv_gamma) ** -power)``: near 0 at first, so the
    average tracks the early, fast-changing weights, then approaching ``max_decay``
    (power 0.75, max 0.9999 as in Diffusion Policy). Buffers (e.g. norm statistics) are
    copied, not averaged.
    """

    def __init__(
        self,
        model: nn.Module,
        power: float = 0.75,
        max_decay: float = 0.9999,
        inv_gamma: float = 1.0,
    ) -> None:
        self.averaged = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.max_decay, self.inv_gamma = power, max_decay, inv_gamma
        self.step = 0

    def decay(self) -> float:
        value = 1.0 - (1.0 + self.step / self.inv_gamma) ** -self.power
        return min(self.max_decay, max(0.0, value))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        decay = self.decay()
        averaged, new = list(self.averaged.parameters()), list(model.parameters())
        if len(averaged) != len(new):
            raise ValueError(f"EMA holds {len(averaged)} parameters, the model {len(new)}")
        # One multi-tensor kernel, not a Python loop of per-tensor lerps (the same values).
        torch._foreach_lerp_(averaged, new, 1.0 - decay)
        for avg, new in zip(self.averaged.buffers(), model.buffers(), strict=True):
            avg.copy_(new)
        self.step += 1

    def state_dict(self) -> dict:
        return {"model": self.averaged.state_dict(), "step": self.step}

    def load_state_dict(self, state: dict) -> None:
        self.averaged.load_state_dict(state["model"])
        self.step = int(state["step"])
