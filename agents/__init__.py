"""cot-gym agents: fast flow-matching chunk policies with conditional OT couplings.

The agent classes load torch; they are imported on first use, so `agents.config` (the
settings and their defaults) is cheap to import on its own.
"""

from __future__ import annotations

import importlib
import os
import sys
from typing import TYPE_CHECKING, Any

from agents.config import CotConfig, DiffusionConfig, TrainConfig

# Idle OpenMP threads sleep instead of spinning, so threads on shared cores do not starve the
# ones they wait for (`agents.common.threads`). OpenMP reads this once, when torch loads.
if "torch" not in sys.modules:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

if TYPE_CHECKING:
    from agents.common.persistence import load
    from agents.cot_agent import CotAgent
    from agents.diffusion_agent import DiffusionAgent

__all__ = ["CotAgent", "CotConfig", "DiffusionAgent", "DiffusionConfig", "TrainConfig", "load"]

_LAZY = {
    "CotAgent": "agents.cot_agent",
    "DiffusionAgent": "agents.diffusion_agent",
    "load": "agents.common.persistence",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'agents' has no attribute {name!r}")
