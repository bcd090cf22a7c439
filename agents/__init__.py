"""cot-gym agents: fast flow-matching chunk policies with conditional OT couplings."""

from agents.cot_agent import CotAgent
from agents.diffusion_agent import DiffusionAgent

__all__ = ["CotAgent", "DiffusionAgent"]
