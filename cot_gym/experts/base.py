"""The protocol every scripted expert follows, so collection and evaluation treat them alike."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np


@runtime_checkable
class Expert(Protocol):
    """A scripted demonstrator bound to one environment instance.

    Built as ``Expert(env, seed=...)`` where ``env`` is the (possibly wrapped) environment it
    acts in; experts that plan over the simulator reach it through ``env.unwrapped``.
    ``reset`` is called after every ``env.reset`` with its return values, ``act`` once per
    ``env.step`` with the latest observation, and returns an action in ``env.action_space``.
    """

    def reset(self, observation: Any, info: dict[str, Any]) -> None: ...

    def act(self, observation: Any) -> np.ndarray: ...


#: ``factory(env, seed) -> Expert``: how collection builds an expert for an env it made.
ExpertFactory = Callable[[gym.Env, "int | None"], Expert]
